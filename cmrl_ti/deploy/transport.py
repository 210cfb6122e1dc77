"""zenoh sessions and key expressions for the deployment nodes.

Defaults are loopback only: peer mode, multicast scouting off, listening (if at all) on 127.0.0.1. Pass
``listen`` / ``connect`` endpoints (``tcp/HOST:PORT``) for a real link, or a zenoh JSON5 configuration file
(TLS, access control: see the README) which then replaces these defaults entirely.

Keys live under one vehicle name: ``cmrl/<vehicle>/{depth,odom,goal,cmd,setpoint,report,status/<node>}``.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from . import messages

DEFAULT_PORT = 7447
TOPICS = ("depth", "odom", "goal", "cmd", "setpoint", "report")


def key(vehicle: str, topic: str) -> str:
    """Key expression of ``topic`` for ``vehicle`` (``status/<node>`` for status)."""
    if not vehicle or any(c in vehicle for c in "/*$#?"):
        raise ValueError(f"vehicle name must be a plain word, got {vehicle!r}")
    return f"cmrl/{vehicle}/{topic}"


_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_PATH_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")


def check_endpoint(text: str, flag: str = "--connect") -> str:
    """Validate a zenoh endpoint (``tcp/HOST:PORT``, ``udp/...``, ``tls/...``, ``quic/...``, ``ws/...`` or a
    path protocol such as ``unixsock-stream/PATH``) before any session opens: zenoh retries a malformed or
    unresolvable ``connect`` endpoint forever, silently. Raises ``ValueError`` naming ``flag``.
    """
    import socket

    proto, sep, rest = text.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    example = "e.g. tcp/127.0.0.1:7447"
    if not sep or not proto or not address:
        raise ValueError(f"{flag} {text!r}: expected PROTOCOL/ADDRESS, {example}")
    if proto in _PATH_PROTOCOLS:
        return text
    if proto not in _HOST_PORT_PROTOCOLS:
        raise ValueError(f"{flag} {text!r}: unknown protocol {proto!r}; one of "
                         f"{', '.join(_HOST_PORT_PROTOCOLS + _PATH_PROTOCOLS)}")
    host, colon, port = address.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    low = 0 if flag == "--listen" else 1  # listening on port 0 takes any free port
    if not colon or not host or not port.isdigit() or not low <= int(port) <= 65535:
        raise ValueError(f"{flag} {text!r}: expected {proto}/HOST:PORT with a port {low}-65535, {example}")
    try:
        socket.getaddrinfo(host, int(port))
    except socket.gaierror as exc:
        raise ValueError(f"{flag} {text!r}: cannot resolve host {host!r} ({exc.strerror})") from None
    return text


def loopback_config(listen: Sequence[str] = (), connect: Sequence[str] = (), config_file: str | Path | None = None):
    """A zenoh ``Config``: from ``config_file`` if given, else peer mode on the given endpoints, no multicast.
    Every endpoint is checked first (:func:`check_endpoint`); a missing or broken file raises ``ValueError``.
    """
    import zenoh

    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ValueError(f"--zenoh-config {path}: no such file")
        try:
            return zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            detail = " ".join(str(exc).split())  # zenoh's parser message spans lines and may quote the file
            detail = detail if len(detail) <= 300 else detail[:300] + " ..."
            raise ValueError(f"--zenoh-config {path}: not a valid zenoh configuration ({detail})") from None
    for e in listen:
        check_endpoint(e, "--listen")
    for e in connect:
        check_endpoint(e, "--connect")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


class Node:
    """A zenoh session with typed, validated subscriptions, counters and a status heartbeat.

    Args:
        name: Node name (``policy``, ``shaper``, ``hil``); its status goes to ``cmrl/<vehicle>/status/<name>``.
        vehicle: Vehicle name of the key expressions.
        listen, connect, config_file: See :func:`loopback_config`.
    """

    def __init__(self, name: str, vehicle: str, *, listen: Sequence[str] = (), connect: Sequence[str] = (),
                 config_file: str | Path | None = None) -> None:
        import zenoh

        self.name, self.vehicle = name, vehicle
        conf = loopback_config(listen, connect, config_file)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as exc:
            where = (f"--zenoh-config {config_file}" if config_file
                     else f"listen {list(listen)}, connect {list(connect)}")
            raise ValueError(f"zenoh: cannot open a session with {where} ({' '.join(str(exc).split())})") from None
        self.rejected: Counter[str] = Counter()
        self.lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._seq: Counter[str] = Counter()
        self.mode, self.detail = "starting", ""
        self._ticks: list[float] = []
        self.latency_ms = 0.0
        self._next_status_s = 0.0

    def subscribe(self, topic: str, handler: Callable[[Any, int], None], kind: str | None = None) -> None:
        """Call ``handler(message, receive_time_ns)`` for every valid ``kind`` message on ``topic``; count the rest."""
        kind = kind or topic

        def on_sample(sample) -> None:
            t = time.time_ns()
            try:
                msg = messages.decode(kind, sample.payload.to_bytes())
            except messages.MessageError as exc:
                with self.lock:
                    self.rejected[exc.reason] += 1
                return
            try:
                handler(msg, t)
            except Exception as exc:
                with self.lock:
                    self.rejected["handler"] += 1
                    self.detail = f"handler error: {exc}"[:200]

        self._subs.append(self.session.declare_subscriber(key(self.vehicle, topic), on_sample))

    def publish(self, topic: str, msg: messages.Message) -> None:
        """Publish an encoded message on ``topic``."""
        if topic not in self._pubs:
            self._pubs[topic] = self.session.declare_publisher(key(self.vehicle, topic), express=True)
        self._pubs[topic].put(messages.encode(msg))

    def publish_bytes(self, topic: str, payload: bytes) -> None:
        """Publish raw bytes on ``topic`` (the scene file on ``scene``)."""
        if topic not in self._pubs:
            self._pubs[topic] = self.session.declare_publisher(key(self.vehicle, topic), express=True)
        self._pubs[topic].put(payload)

    def subscribe_bytes(self, topic: str, handler: Callable[[bytes, int], None]) -> None:
        """Call ``handler(payload, receive_time_ns)`` for every sample on ``topic`` (no decoding)."""
        self._subs.append(self.session.declare_subscriber(
            key(self.vehicle, topic), lambda sample: handler(sample.payload.to_bytes(), time.time_ns())))

    def next_seq(self, topic: str) -> int:
        """The next sequence number of ``topic`` (counted per topic)."""
        seq = self._seq[topic]
        self._seq[topic] += 1
        return seq

    def header(self, topic: str) -> messages.Header:
        """The next header of ``topic`` (sequence numbers per topic)."""
        return messages.header(self.next_seq(topic), time.time_ns())

    def tick(self) -> None:
        """Mark one main-loop iteration (for the status rate)."""
        now = time.monotonic()
        self._ticks.append(now)
        while self._ticks and self._ticks[0] < now - 1.0:
            self._ticks.pop(0)

    def set_mode(self, mode: str, log: Callable[[str], None] | None = None) -> None:
        """Set the status mode, logging ``<node>: <mode>`` when it changes."""
        if mode != self.mode and log is not None:
            log(f"{self.name}: {mode}")
        self.mode = mode

    def heartbeat(self, now_s: float) -> None:
        """Publish the status if a second has passed since the last one (monotonic ``now_s``)."""
        if now_s >= self._next_status_s:
            self.publish_status()
            self._next_status_s = now_s + 1.0

    def publish_status(self) -> None:
        """Publish the heartbeat: mode, loop rate over the last second, latency, rejected counts."""
        with self.lock:
            rejected = dict(self.rejected)
        msg = messages.Status(self.header("status"), self.name, self.mode, float(len(self._ticks)),
                              float(self.latency_ms), rejected, self.detail)
        self.publish(f"status/{self.name}", msg)

    def close(self) -> None:
        """Undeclare everything and close the session."""
        for s in self._subs:
            s.undeclare()
        self.session.close()


def run_loop(rate_hz: float, body: Callable[[float], bool], stop: threading.Event | None = None) -> None:
    """Call ``body(now_s)`` at ``rate_hz`` (monotonic clock, no drift) until it returns False or ``stop`` is set."""
    period = 1.0 / rate_hz
    nxt = time.monotonic()
    while stop is None or not stop.is_set():
        now = time.monotonic()
        if not body(now):
            return
        nxt += period
        delay = nxt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            nxt = time.monotonic()
