"""Deployment: wire format (round trip, fuzzing), shaper limits and watchdog, depth adapter, policy node logic,
and loopback runs of the real processes (HIL flight; the policy process killed mid-flight)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cmrl_ti.config import Config
from cmrl_ti.deploy import messages as m
from cmrl_ti.deploy.shaping import Shaper, flat_attitude

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "cmrl"


def h(seq=0):
    return m.header(seq, 123)


SAMPLES = [
    m.depth_frame(np.full((4, 6), 2.5), 3, 99),
    m.Odometry(h(), (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.0, 0.1, 1.5), (0.0, 0.0, 0.2)),
    m.Goal(h(), 7, (0.0, 29.0, 3.0)),
    m.Command(h(), 7, (1.0, -0.5, 0.2), 0.3, 42),
    m.Setpoint(h(), 7, "track", (0.0, 1.0, 3.0), (0.0, 1.0, 0.0), (0.0, 0.5, 0.0), 1.57, 0.0, (1.0, 0.0, 0.0, 0.0), 7.1),
    m.Status(h(), "shaper", "track", 100.0, 1.2, {"decode": 2}, "ok"),
    m.FlightReport(h(), 7, "arrive", 12.5, 28.3),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda x: type(x).__name__)
def test_encode_decode_round_trip(msg):
    kind = next(k for k, t in m.TYPES.items() if isinstance(msg, t))
    assert m.decode(kind, m.encode(msg)) == msg


def test_depth_frame_millimetres_round_trip():
    d = np.array([[0.0, 1.2345, np.nan], [11.0, -1.0, 65.6]])
    mm = m.depth_mm_array(m.depth_frame(d, 0, 0))
    assert mm.tolist() == [[0, 1234, 0], [11000, 0, 65535]]


@pytest.mark.parametrize("bad, reason", [
    (m.Goal(m.Header(2, 0, 0), 1, (0.0, 0.0, 0.0)), "version"),
    (m.Goal(h(), 1, (float("nan"), 0.0, 0.0)), "nonfinite"),
    (m.Command(h(), 1, (1e9, 0.0, 0.0), 0.0, 0), "range"),
    (m.DepthFrame(h(), 4, 4, b"\x00" * 30), "size"),
    (m.DepthFrame(h(), 0, 4, b""), "size"),
    (m.Odometry(h(), (0.0, 0.0, 0.0), (0.0, float("inf"), 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), "nonfinite"),
])
def test_invalid_messages_are_rejected_with_a_reason(bad, reason):
    kind = next(k for k, t in m.TYPES.items() if isinstance(bad, t))
    with pytest.raises(m.MessageError) as err:
        m.decode(kind, m.encode(bad))
    assert err.value.reason == reason


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(sorted(m.TYPES)), payload=st.binary(max_size=300))
def test_decoders_never_raise_anything_but_message_error_on_random_bytes(kind, payload):
    try:
        m.decode(kind, payload)
    except m.MessageError:
        pass


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(sorted(m.TYPES)), index=st.integers(0, len(SAMPLES) - 1),
       flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=4))
def test_decoders_survive_corrupted_valid_messages(kind, index, flips):
    data = bytearray(m.encode(SAMPLES[index]))
    for pos, x in flips:
        data[pos % len(data)] ^= x
    try:
        msg = m.decode(kind, bytes(data))
    except m.MessageError:
        return
    assert isinstance(msg, m.TYPES[kind])  # what gets through is typed and validated


@settings(max_examples=200, deadline=None)
@given(vals=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=4, max_size=4))
def test_commands_with_any_floats_are_valid_or_rejected(vals):
    cmd = m.Command(h(), 0, tuple(vals[:3]), vals[3], 0)
    try:
        out = m.decode("cmd", m.encode(cmd))
    except m.MessageError:
        assert not all(math.isfinite(v) and abs(v) <= m.MAX_ACCEL_MPS2 for v in vals[:3]) or not (
            math.isfinite(vals[3]) and abs(vals[3]) <= m.MAX_RATE_RADPS)
        return
    assert all(math.isfinite(v) for v in out.acc_mps2)


# ----------------------------------------------------------------------------------------------------------------------
# Shaper
# ----------------------------------------------------------------------------------------------------------------------


def _fly_shaper(commands_until_s: float, total_s: float, acc=(4.0, 0.0, 0.0), rate=0.0, seed=None):
    cfg = Config()
    s = Shaper(cfg)
    s.sync([0.0, 1.0, 3.0], math.pi / 2)
    rng = np.random.default_rng(seed) if seed is not None else None
    out = []
    t = 0.0
    for k in range(round(total_s * 100)):
        if k % 10 == 0 and t < commands_until_s:
            a = rng.uniform(-6, 6, 3) if rng is not None else acc
            s.command(a, rng.uniform(-1, 1) if rng is not None else rate, t)
        out.append((t, s.step(t)))
        t += 0.01
    return cfg, s, out


def test_watchdog_engages_within_three_periods_and_brakes_to_a_hold():
    _cfg, _, out = _fly_shaper(commands_until_s=1.0, total_s=4.0)
    last_cmd = 0.9
    modes = [(t, sp.mode) for t, sp in out]
    first_fs = next(t for t, mode in modes if mode == "failsafe")
    assert last_cmd + 0.3 - 1e-9 <= first_fs <= last_cmd + 0.3 + 0.011
    assert all(mode == "track" for t, mode in modes if t < first_fs)
    end = out[-1][1]
    assert np.abs(end.vel_mps).max() < 1e-6 and np.abs(end.acc_mps2).max() < 1e-6
    held = [sp.pos_m for t, sp in out if t > 3.5]
    assert np.ptp(np.array(held), axis=0).max() < 1e-6


def test_fresh_commands_release_the_failsafe():
    cfg = Config()
    s = Shaper(cfg)
    s.sync([0.0, 0.0, 3.0], 0.0)
    s.command([1.0, 0.0, 0.0], 0.0, 0.0)
    assert s.step(0.5).mode == "failsafe"
    s.command([1.0, 0.0, 0.0], 0.0, 0.6)
    assert s.step(0.61).mode == "track"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shaper_respects_jerk_and_acceleration_limits(seed):
    cfg, s, out = _fly_shaper(commands_until_s=3.0, total_s=5.0, seed=seed)
    acc = np.array([sp.acc_mps2 for _, sp in out])
    vel = np.array([sp.vel_mps for _, sp in out])
    lim = s.acc_limit
    assert (np.abs(acc) <= lim + 1e-6).all()
    jerk = np.abs(np.diff(acc, axis=0)) / 0.01
    assert jerk.max() <= cfg.deploy.max_jerk_mps3 * (1 + 1e-6)
    assert np.abs(vel).max() <= cfg.deploy.max_speed_mps + 1e-6
    assert s.clamped > 0  # the random commands went beyond the limits and were clamped


def test_flat_attitude_hover_and_tilt():
    q, thrust = flat_attitude(np.zeros(3), 0.0, 0.72, 9.81)
    assert np.allclose(q, [1, 0, 0, 0]) and thrust == pytest.approx(0.72 * 9.81)
    q, thrust = flat_attitude(np.array([9.81, 0.0, 0.0]), 0.0, 1.0, 9.81)
    assert thrust == pytest.approx(9.81 * math.sqrt(2))
    from scipy.spatial.transform import Rotation

    pitch = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX")[1]
    assert pitch == pytest.approx(math.pi / 4)  # nose down to accelerate forward (+x)


# ----------------------------------------------------------------------------------------------------------------------
# Depth adapter and policy node logic
# ----------------------------------------------------------------------------------------------------------------------


def test_depth_adapter_crops_resizes_and_keeps_invalid_pixels_invalid():
    from cmrl_ti.deploy.depth import adapt_depth_mm

    cam = Config().camera
    mm = np.full((480, 640), 3000, np.uint16)
    mm[:, :80] = 0          # cropped away
    mm[:120, 80:200] = 0    # an invalid block inside the crop: stays invalid
    mm[300:, 400:] = 20000  # beyond range: clipped
    out = adapt_depth_mm(mm, cam)
    assert out.shape == (cam.height_px, cam.width_px) and out.dtype == np.float32
    assert (out[:15, :15] == 0).all()
    assert out.max() == pytest.approx(cam.max_range_m)
    assert np.allclose(out[30, 20], 3.0)
    sim = np.random.default_rng(0).uniform(0.5, 9.0, (cam.height_px, cam.width_px))
    same = adapt_depth_mm((sim * 1000).astype(np.uint16), cam)
    assert np.abs(same - sim).max() < 1e-3  # at the profile's resolution: metres back, nothing else


class _CountingPolicy:
    name = "stub"

    def __init__(self):
        self.resets = 0
        self.calls = []

    def reset(self, mask):
        self.resets += 1

    def __call__(self, depth, state):
        self.calls.append((depth.shape, state.clone()))
        return torch.tensor([[0.5, -2.0, 0.0, 1.0]])


def test_policy_core_commands_only_with_fresh_inputs_and_stops_at_the_goal():
    from cmrl_ti.deploy.controller import PolicyCore

    cfg = Config()
    pol = _CountingPolicy()
    core = PolicyCore(pol, cfg)
    frame = m.depth_frame(np.full((64, 64), 5.0), 0, 0)
    t = 10 ** 12
    assert core.on_depth(frame, t) is None and core.reason == "no goal"
    core.on_goal(m.Goal(h(), 1, (0.0, 29.0, 3.0)))
    assert pol.resets == 1
    assert core.on_depth(frame, t) is None and core.reason == "no odometry"
    odom = m.Odometry(h(), (0.0, 1.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2), (0.0, 0.0, 0.0))
    core.on_odom(odom, t)
    cmd = core.on_depth(frame, t + 1)
    assert cmd == pytest.approx((2.0, -4.0, 0.0, 0.6))  # scaled by the training limits, clipped to [-1, 1] first
    assert pol.calls[0][0] == (1, 64, 64)
    assert core.on_depth(frame, t + int(0.5e9)) is None and core.reason == "stale odometry"
    core.on_goal(m.Goal(h(), 1, (0.0, 29.0, 3.0)))
    assert pol.resets == 1  # same goal: memory kept
    core.on_odom(m.Odometry(h(), (0.0, 28.8, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), t + 2)
    assert core.on_depth(frame, t + 3) is None and core.reason == "at goal"
    core.on_goal(m.Goal(h(), 2, (0.0, 1.0, 3.0)))
    assert pol.resets == 2 and not core.arrived


def test_onnx_runtime_matches_torch_policy():
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.onnx import OnnxPolicy

    if not SHIPPED.is_dir():
        pytest.skip("no shipped policy")
    cfg = Config()
    torch_pol, onnx_pol = load_policy(str(SHIPPED), cfg), OnnxPolicy.from_folder(SHIPPED)
    gen = torch.Generator().manual_seed(0)
    for p in (torch_pol, onnx_pol):
        p.reset(torch.ones(2, dtype=torch.bool))
    for _ in range(5):
        depth = torch.rand(2, 64, 64, generator=gen) * 10
        state = torch.randn(2, 14, generator=gen)
        assert torch.allclose(torch_pol(depth, state), onnx_pol(depth, state), atol=1e-4)


# ----------------------------------------------------------------------------------------------------------------------
# Real processes on loopback
# ----------------------------------------------------------------------------------------------------------------------


def _short_scene(tmp_path):
    from conftest import make_scene

    scene = make_scene([[2.5, 6.0, 0.3], [-3.0, 9.0, 1.0]], start=(0.0, 1.0, 3.0), goal=(0.0, 8.0, 3.0), path=7.0)
    path = tmp_path / "short.json"
    scene.save(path)
    return scene, path


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped policy")
@pytest.mark.slow
def test_loopback_hil_flight_reaches_the_goal(tmp_path):
    from cmrl_ti.deploy.launch import launch

    _, path = _short_scene(tmp_path)
    reports = launch(str(SHIPPED), str(path), tmp_path / "run", flights=1, timeout_s=300,
                     config_args=["--set", "episode.max_episode_s=30"])
    assert [r["outcome"] for r in reports] == ["arrive"], (tmp_path / "run" / "hil.log").read_text()
    assert reports[0]["commands"] > 10


@pytest.mark.slow
def test_latency_bench_echo_node_answers_every_depth_frame():
    from cmrl_ti.bench.deploy import bench_loopback

    out = bench_loopback(str(SHIPPED), Config(), frames=12, echo=True)
    assert out["runtime"] == "echo" and out["commands"] >= 12  # 12 + 5 warm-up frames sent
    assert 0.0 < out["p50_ms"] <= out["p99_ms"] <= out["max_ms"]


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped policy")
@pytest.mark.slow
def test_killing_the_policy_process_makes_the_vehicle_brake_and_hold(tmp_path, rt):
    from cmrl_ti.deploy import nodes
    from cmrl_ti.deploy.launch import free_port, stop_process
    from cmrl_ti.deploy.transport import Node

    scene, _ = _short_scene(tmp_path)
    cfg = Config()
    ep = [f"tcp/127.0.0.1:{free_port()}" for _ in range(3)]
    stop = threading.Event()
    base = [sys.executable, "-m", "cmrl_ti.cli.main", "deploy"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    shaper = policy = watcher = None
    odom: list = []
    seen: dict = {}

    def watch() -> None:  # the vehicle (Taichi) runs on the main thread; this thread kills the policy
        nonlocal shaper, policy, watcher
        time.sleep(1.0)  # the vehicle node is listening by now
        shaper = subprocess.Popen([*base, "shaper", "--listen", ep[1], "--connect", ep[0]], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        policy = subprocess.Popen([*base, "policy", "--policy", str(SHIPPED), "--listen", ep[2], "--connect", ep[0],
                                   "--connect", ep[1]], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        watcher = Node("test", "uav0", connect=[ep[0]])
        watcher.subscribe("odom", lambda msg, t: odom.append((time.monotonic(), msg)))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (odom and odom[-1][1].pos_m[1] > 3.0):
            time.sleep(0.1)
        seen["flying"] = bool(odom and odom[-1][1].pos_m[1] > 3.0)
        policy.send_signal(signal.SIGKILL)
        seen["killed"] = time.monotonic()
        time.sleep(6.0)
        stop.set()

    thread = threading.Thread(target=watch)
    thread.start()
    try:
        reports = nodes.run_hil(cfg, scene, [((0.0, 1.0, 3.0), (0.0, 25.0, 3.0))], listen=[ep[0]], stop=stop,
                                log=lambda s: None)
    finally:
        stop.set()
        thread.join(150)
        for p in (policy, shaper):
            if p is not None:
                stop_process(p)
        if watcher is not None:
            watcher.close()
    assert seen.get("flying"), "the vehicle never started flying"
    # watchdog 0.3 s + braking (< 1 s from flight speed) + the tracking controller settling (~1 s time constant)
    after = [(t, o) for t, o in odom if t > seen["killed"] + 4.5]
    assert after, "no odometry after the kill"
    assert max(float(np.linalg.norm(o.vel_mps)) for _, o in after) < 0.1  # braked
    assert np.ptp(np.array([o.pos_m for _, o in after]), axis=0).max() < 0.05  # and holds
    assert [r["outcome"] for r in reports] == ["aborted"]  # no collision: the flight was stopped by the test


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped policy")
def test_record_then_finetune_exports_a_working_policy(tmp_path, rt):
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.manifest import read_manifest
    from cmrl_ti.deploy.launch import free_port
    from cmrl_ti.deploy.nodes import run_record
    from cmrl_ti.deploy.transport import Node
    from cmrl_ti.represent.dataset import load_dataset
    from cmrl_ti.train.finetune import finetune

    cfg = Config()
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()

    def publish() -> None:  # a "real" vehicle: two short flights of noisy 640 x 480 frames
        time.sleep(1.0)
        pub = Node("cam", "uav0", connect=[ep])
        time.sleep(0.5)
        rng = np.random.default_rng(0)
        for goal_id in (0, 1):
            pub.publish("goal", m.Goal(pub.header("goal"), goal_id, (0.0, 29.0, 3.0)))
            for k in range(25):
                pub.publish("odom", m.Odometry(pub.header("odom"), (0.0, 1.0 + 0.1 * k, 3.0), (0.0, 1.0, 0.0),
                                               (0.0, 0.0, math.pi / 2), (0.0, 0.0, 0.0)))
                mm = rng.integers(500, 9000, (480, 640)).astype(np.uint16)
                mm[rng.random((480, 640)) < 0.05] = 0
                pub.publish("depth", m.DepthFrame(pub.header("depth"), 640, 480, mm.tobytes()))
                time.sleep(0.03)
            time.sleep(1.2)  # a gap between flights
        time.sleep(1.0)
        pub.close()
        stop.set()

    thread = threading.Thread(target=publish)
    thread.start()
    manifest = run_record(cfg, tmp_path / "real", listen=[ep], stop=stop, log=lambda s: None)
    thread.join(30)
    assert manifest["episodes"] == 2 and 40 <= manifest["frames"] <= 50
    ds = load_dataset(tmp_path / "real")
    assert ds.raw_m.shape[1:] == (64, 64) and (ds.raw_m == 0).mean() < 0.05
    out = finetune(tmp_path / "real", SHIPPED, tmp_path / "cmrl-ft", cfg, epochs=1, progress=False)
    assert out["onnx_max_abs_diff"] <= 1e-4
    ft = read_manifest(tmp_path / "cmrl-ft")
    assert ft["training"]["finetuned_from"] == str(SHIPPED)
    assert (tmp_path / "cmrl-ft" / "actor.pt").read_bytes() == (SHIPPED / "actor.pt").read_bytes()  # actor frozen
    assert (tmp_path / "cmrl-ft" / "encoder" / "encoder.pt").read_bytes() != (SHIPPED / "encoder" / "encoder.pt").read_bytes()
    pol = load_policy(str(tmp_path / "cmrl-ft"), cfg)
    assert pol(torch.full((1, 64, 64), 5.0), torch.zeros(1, 14)).shape == (1, 4)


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
