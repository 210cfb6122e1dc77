"""Wire format of the deployment nodes: versioned msgspec structs encoded as MessagePack.

Every message starts with a :class:`Header` (protocol version, per-publisher sequence number, publisher clock
in nanoseconds). Units are SI and named in every field; vectors are world frame (x right, y forward along the
garage, z up) unless the name says otherwise. ``docs/protocol.md`` documents every field.

:func:`decode` is the only way a node reads a message: it decodes with the expected type, then
:func:`validate` checks version, sizes, finiteness and ranges. Anything wrong raises :class:`MessageError`
with a short ``reason`` (the key under which nodes count rejections); no other exception escapes.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np

from ..sim.frames import depth_to_mm

PROTOCOL_VERSION = 1
MAX_IMAGE_SIDE_PX = 4096
MAX_POSITION_M = 1e4
MAX_SPEED_MPS = 100.0
MAX_ACCEL_MPS2 = 100.0
MAX_RATE_RADPS = 50.0


class MessageError(ValueError):
    """A message that must not be used; ``reason`` is a short counter key (``version``, ``size``, ...)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Header(msgspec.Struct, array_like=True, frozen=True):
    """Every message's first field: protocol version, sequence number and publisher time."""

    version: int
    """Protocol version (:data:`PROTOCOL_VERSION`)."""
    seq: int
    """Sequence number, per publisher, from 0."""
    stamp_ns: int
    """Publisher time (``time.time_ns()``), ns."""


class DepthFrame(msgspec.Struct, frozen=True, tag="depth"):
    """One depth image (vehicle -> policy node, 10 Hz)."""

    header: Header
    width_px: int
    height_px: int
    depth_mm: bytes
    """Row-major uint16 little-endian millimetres, ``width_px * height_px`` values; 0 = no reading."""


class Odometry(msgspec.Struct, frozen=True, tag="odom"):
    """Vehicle state, world frame (vehicle -> policy node and shaper, 100 Hz)."""

    header: Header
    pos_m: tuple[float, float, float]
    vel_mps: tuple[float, float, float]
    euler_rad: tuple[float, float, float]
    """Roll, pitch, yaw of body-to-world."""
    omega_radps: tuple[float, float, float]
    """Body angular velocity (body frame)."""


class Goal(msgspec.Struct, frozen=True, tag="goal"):
    """Where to fly (vehicle or operator -> policy node)."""

    header: Header
    goal_id: int
    """A new id starts a new flight (the policy node resets its memory)."""
    pos_m: tuple[float, float, float]


class Command(msgspec.Struct, frozen=True, tag="cmd"):
    """The policy's acceleration command (policy node -> shaper, one per depth frame)."""

    header: Header
    goal_id: int
    acc_mps2: tuple[float, float, float]
    """Acceleration in the yaw-aligned frame (x forward, y left, z up)."""
    yaw_rate_radps: float
    depth_stamp_ns: int
    """``stamp_ns`` of the depth frame this command answers (latency measurement)."""


class Setpoint(msgspec.Struct, frozen=True, tag="setpoint"):
    """The shaped full-state setpoint (shaper -> vehicle, 100 Hz)."""

    header: Header
    goal_id: int
    """The flight the shaper is synchronised to (-1 before the first goal); a vehicle ignores other flights'."""
    mode: str
    """``track`` (following commands), ``failsafe`` (braking / holding) or ``idle`` (no command yet)."""
    pos_m: tuple[float, float, float]
    vel_mps: tuple[float, float, float]
    acc_mps2: tuple[float, float, float]
    """World frame."""
    yaw_rad: float
    yaw_rate_radps: float
    quat_wxyz: tuple[float, float, float, float]
    """Attitude (body-to-world) from differential flatness of the point-mass model."""
    thrust_n: float
    """Collective thrust, N."""


class Status(msgspec.Struct, frozen=True, tag="status"):
    """A node's heartbeat (every node, 1 Hz)."""

    header: Header
    node: str
    mode: str
    rate_hz: float
    """Rate of the node's main loop over the last second."""
    latency_ms: float
    """Node-specific latency (policy: depth stamp -> command published, p50 of the last second)."""
    rejected: dict[str, int]
    """Rejected input messages since start, by reason."""
    detail: str = ""


class FlightReport(msgspec.Struct, frozen=True, tag="report"):
    """How a flight ended (vehicle, once per flight)."""

    header: Header
    goal_id: int
    outcome: str
    """``arrive``, ``collision``, ``exceed``, ``timeout`` or ``aborted``."""
    time_s: float
    path_m: float


Message = DepthFrame | Odometry | Goal | Command | Setpoint | Status | FlightReport
TYPES: dict[str, type] = {"depth": DepthFrame, "odom": Odometry, "goal": Goal, "cmd": Command,
                          "setpoint": Setpoint, "status": Status, "report": FlightReport}
def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.generic):  # numpy scalars in tuples: plain Python numbers on the wire
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_DECODERS = {k: msgspec.msgpack.Decoder(t) for k, t in TYPES.items()}


def header(seq: int, stamp_ns: int) -> Header:
    """A header of this protocol version."""
    return Header(PROTOCOL_VERSION, seq, stamp_ns)


def encode(msg: Message) -> bytes:
    """MessagePack bytes of ``msg``."""
    return _ENCODER.encode(msg)


def _finite(values, name: str, bound: float) -> None:
    for v in values:
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MessageError("nonfinite", f"{name} has a non-finite value")
        if abs(v) > bound:
            raise MessageError("range", f"{name} value {v:g} beyond +-{bound:g}")


def validate(msg: Any) -> Any:
    """Check a decoded message (version, sizes, finite values in range); returns it or raises MessageError."""
    h = msg.header
    if h.version != PROTOCOL_VERSION:
        raise MessageError("version", f"protocol version {h.version}, expected {PROTOCOL_VERSION}")
    if h.seq < 0 or h.stamp_ns < 0:
        raise MessageError("range", "negative sequence number or stamp")
    if isinstance(msg, DepthFrame):
        if not (1 <= msg.width_px <= MAX_IMAGE_SIDE_PX and 1 <= msg.height_px <= MAX_IMAGE_SIDE_PX):
            raise MessageError("size", f"image {msg.width_px}x{msg.height_px} out of range")
        if len(msg.depth_mm) != 2 * msg.width_px * msg.height_px:
            raise MessageError("size", f"{len(msg.depth_mm)} bytes for a {msg.width_px}x{msg.height_px} image")
    elif isinstance(msg, Odometry):
        _finite(msg.pos_m, "pos_m", MAX_POSITION_M)
        _finite(msg.vel_mps, "vel_mps", MAX_SPEED_MPS)
        _finite(msg.euler_rad, "euler_rad", 4 * math.pi)
        _finite(msg.omega_radps, "omega_radps", MAX_RATE_RADPS)
    elif isinstance(msg, Goal):
        _finite(msg.pos_m, "pos_m", MAX_POSITION_M)
    elif isinstance(msg, Command):
        _finite(msg.acc_mps2, "acc_mps2", MAX_ACCEL_MPS2)
        _finite((msg.yaw_rate_radps,), "yaw_rate_radps", MAX_RATE_RADPS)
    elif isinstance(msg, Setpoint):
        _finite(msg.pos_m + msg.vel_mps + msg.acc_mps2 + (msg.yaw_rad, msg.yaw_rate_radps, msg.thrust_n),
                "setpoint", MAX_POSITION_M)
        _finite(msg.quat_wxyz, "quat_wxyz", 1.0 + 1e-3)
    elif isinstance(msg, (Status, FlightReport)):
        pass
    return msg


def decode(kind: str, payload: bytes) -> Any:
    """Decode and validate a ``kind`` message (a key of :data:`TYPES`); raises only :class:`MessageError`."""
    try:
        msg = _DECODERS[kind].decode(payload)
    except KeyError:
        raise MessageError("kind", f"unknown message kind {kind!r}") from None
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError, OverflowError) as exc:
        raise MessageError("decode", str(exc)[:200]) from None
    return validate(msg)


def depth_frame(depth_m: np.ndarray, seq: int, stamp_ns: int) -> DepthFrame:
    """A depth frame message from metres (H, W); NaN / non-positive -> 0 (no reading), clipped to 65.535 m."""
    mm = depth_to_mm(depth_m).astype("<u2")
    return DepthFrame(header(seq, stamp_ns), int(mm.shape[1]), int(mm.shape[0]), mm.tobytes())


def depth_mm_array(msg: DepthFrame) -> np.ndarray:
    """The frame's millimetres as a (H, W) uint16 array (a copy)."""
    return np.frombuffer(msg.depth_mm, dtype="<u2").reshape(msg.height_px, msg.width_px).copy()
