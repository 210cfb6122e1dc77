"""deploy/transport.py: the shipped secure-link config, and TLS with access control between real sessions."""

from __future__ import annotations

import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "cmrl"


def test_shipped_secure_link_config_parses_and_defaults_stay_on_loopback():
    from cmrl_ti.deploy.transport import loopback_config

    conf = loopback_config(config_file=ROOT / "assets" / "zenoh" / "secure-link.json5")
    assert conf.get_json("access_control/default_permission") == '"deny"'
    default = loopback_config(listen=["tcp/127.0.0.1:7447"])
    assert default.get_json("scouting/multicast/enabled") == "false"
    assert default.get_json("listen/endpoints") == '["tcp/127.0.0.1:7447"]'


def _issue_certificates(folder: Path, names: tuple[str, ...]) -> None:
    """A throw-away CA and one certificate per common name (SAN localhost / 127.0.0.1) under ``folder``."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    valid = dict(not_valid_before=now - datetime.timedelta(hours=1), not_valid_after=now + datetime.timedelta(days=1))

    def build(subject, issuer, public_key, sign_key, ca: bool, extra=()):
        b = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(public_key)
             .serial_number(x509.random_serial_number()).not_valid_before(valid["not_valid_before"])
             .not_valid_after(valid["not_valid_after"])
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        for ext in extra:
            b = b.add_extension(ext, critical=False)
        return b.sign(sign_key, hashes.SHA256())

    def pem(obj) -> bytes:
        if hasattr(obj, "private_bytes"):
            return obj.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                     serialization.NoEncryption())
        return obj.public_bytes(serialization.Encoding.PEM)

    folder.mkdir(parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "cmrl test CA")])
    (folder / "ca.pem").write_bytes(pem(build(ca_name, ca_name, ca_key.public_key(), ca_key, True)))
    for cn in names:
        key = ec.generate_private_key(ec.SECP256R1())
        san = x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
        eku = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
        cert = build(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]), ca_name, key.public_key(), ca_key,
                     False, (san, eku))
        (folder / f"{cn}.pem").write_bytes(pem(cert))
        (folder / f"{cn}-key.pem").write_bytes(pem(key))


def test_secure_link_config_encrypts_and_lets_only_the_companion_publish_commands(tmp_path):
    """The shipped TLS + access-control file, live on loopback with throw-away certificates."""
    import zenoh

    from cmrl_ti.deploy.launch import free_port
    from cmrl_ti.deploy.transport import loopback_config

    certs = tmp_path / "certs"
    _issue_certificates(certs, ("companion.cmrl", "vehicle.cmrl", "ground.cmrl"))
    port = free_port()

    def session(cn: str, listen: bool):
        conf = loopback_config(config_file=ROOT / "assets" / "zenoh" / "secure-link.json5")
        conf.insert_json5("listen/endpoints", json.dumps([f"tls/localhost:{port}"] if listen else []))
        conf.insert_json5("connect/endpoints", "[]" if listen else json.dumps([f"tls/localhost:{port}"]))
        tls = {"root_ca_certificate": certs / "ca.pem", "listen_certificate": certs / f"{cn}.pem",
               "listen_private_key": certs / f"{cn}-key.pem", "connect_certificate": certs / f"{cn}.pem",
               "connect_private_key": certs / f"{cn}-key.pem"}
        for k, v in tls.items():
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(str(v)))
        return zenoh.open(conf)

    vehicle = session("vehicle.cmrl", listen=True)
    got: dict[str, list[bytes]] = {"cmd": [], "odom": []}
    subs = [vehicle.declare_subscriber(f"cmrl/uav0/{t}", lambda s, t=t: got[t].append(s.payload.to_bytes()))
            for t in got]
    companion, ground = session("companion.cmrl", listen=False), session("ground.cmrl", listen=False)
    try:
        deadline = time.time() + 20
        while time.time() < deadline and not (got["cmd"] and got["odom"]):
            companion.put("cmrl/uav0/cmd", b"companion")
            ground.put("cmrl/uav0/cmd", b"ground")
            ground.put("cmrl/uav0/odom", b"ground-odom")
            time.sleep(0.1)
        for _ in range(10):  # and a while longer: the ground station's commands must never arrive
            ground.put("cmrl/uav0/cmd", b"ground")
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        for s in subs:
            s.undeclare()
        for s in (companion, ground, vehicle):
            s.close()
    assert got["cmd"] and set(got["cmd"]) == {b"companion"}
    assert set(got["odom"]) == {b"ground-odom"}  # telemetry from the fleet is allowed
