"""MAVLink link to a flight controller (PX4 or ArduPilot offboard), and a simulated autopilot for HIL.

``run_mavlink`` is the companion-computer node: it takes the shaper's setpoints from zenoh and streams them to
the autopilot as ``SET_POSITION_TARGET_LOCAL_NED`` (position, velocity, acceleration, yaw and yaw rate, all
used: ``type_mask`` 0) at the shaper's rate, sends its own ``HEARTBEAT`` at 1 Hz, and publishes the autopilot's
``LOCAL_POSITION_NED`` + ``ATTITUDE`` as the odometry the policy and shaper nodes take. Safety:

- it never arms or changes the flight mode unless asked (``arm`` / ``offboard``);
- it stops streaming when the shaper is in failsafe (or idle, or between flights) or has been silent for
  ``deploy.command_timeout_s`` (0.3 s), so the autopilot's own offboard-loss failsafe engages;
- it refuses to start without a heartbeat and a position estimate from the autopilot;
- every received MAVLink message is checked (finite, within bounds) like the zenoh messages; bad ones are
  counted in the node's status, never used.

``MavlinkAutopilot`` plays the autopilot for ``cmrl deploy hil --mavlink``: it takes offboard setpoints, reports
``LOCAL_POSITION_NED`` and ``ATTITUDE`` for the simulated vehicle, acknowledges commands and records every
arming or mode command it receives. Frames are converted in :mod:`cmrl_ti.deploy.ned`.
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import Config
from . import messages, ned
from .transport import Node, run_loop

TYPE_MASK_ALL_FIELDS = 0
"""``SET_POSITION_TARGET_LOCAL_NED.type_mask``: no ``*_IGNORE`` bit set, so position, velocity, acceleration
(not force: bit 9 clear), yaw and yaw rate are all used."""
FRAME_LOCAL_NED = 1
"""``MAV_FRAME_LOCAL_NED``."""
COMP_ONBOARD_COMPUTER = 191
"""``MAV_COMP_ID_ONBOARD_COMPUTER``: this node's component id."""
PX4_CUSTOM_MAIN_MODE_OFFBOARD = 6
CMD_ARM_DISARM = 400
"""``MAV_CMD_COMPONENT_ARM_DISARM``."""
CMD_DO_SET_MODE = 176
"""``MAV_CMD_DO_SET_MODE``."""
MAX_POS_M, MAX_VEL_MPS, MAX_ACC_MPS2, MAX_RATE_RADPS = 1e4, 100.0, 100.0, 50.0
"""Bounds of accepted MAVLink values (beyond them a message is rejected, as a corrupt one)."""

_ENDPOINT = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):([^:]+):(\d+)$")


def check_endpoint(text: str, flag: str = "--mavlink") -> str:
    """A pymavlink connection string: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` or a serial
    device (``/dev/ttyACM0`` or ``/dev/ttyACM0,921600``). Raises ``ValueError`` naming ``flag``.
    """
    if text.startswith("/dev/") or text.upper().startswith("COM"):
        dev, _, baud = text.partition(",")
        if baud and not baud.isdigit():
            raise ValueError(f"{flag} {text!r}: the baud rate must be an integer, e.g. {dev},921600")
        if not os.path.exists(dev):
            raise ValueError(f"{flag} {text!r}: no such serial device")
        return text
    m = _ENDPOINT.match(text)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise ValueError(f"{flag} {text!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial "
                         "device such as /dev/ttyACM0,921600 (PX4 SITL: udpout:127.0.0.1:14540)")
    return text


def _connect(endpoint: str, *, system: int, component: int):
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    check_endpoint(endpoint)
    dev, _, baud = endpoint.partition(",")
    kwargs = {"baud": int(baud)} if baud else {}
    return mavutil.mavlink_connection(dev, source_system=system, source_component=component, autoreconnect=True,
                                      **kwargs)


def _finite(values, bound: float) -> bool:
    return all(math.isfinite(v) and abs(v) <= bound for v in values)


def valid(msg: Any) -> bool:
    """Whether a received message's numbers are finite and within bounds (unknown types: True)."""
    kind = msg.get_type()
    if kind == "LOCAL_POSITION_NED":
        return _finite((msg.x, msg.y, msg.z), MAX_POS_M) and _finite((msg.vx, msg.vy, msg.vz), MAX_VEL_MPS)
    if kind == "ATTITUDE":
        return (_finite((msg.roll, msg.pitch, msg.yaw), 2 * math.pi)
                and _finite((msg.rollspeed, msg.pitchspeed, msg.yawspeed), MAX_RATE_RADPS))
    if kind == "SET_POSITION_TARGET_LOCAL_NED":
        return (msg.coordinate_frame == FRAME_LOCAL_NED and _finite((msg.x, msg.y, msg.z), MAX_POS_M)
                and _finite((msg.vx, msg.vy, msg.vz), MAX_VEL_MPS)
                and _finite((msg.afx, msg.afy, msg.afz), MAX_ACC_MPS2)
                and _finite((msg.yaw,), 4 * math.pi) and _finite((msg.yaw_rate,), MAX_RATE_RADPS))
    return True


def _drain(conn, handle: Callable[[Any], None], rejected: Counter) -> None:
    """Hand every message waiting on ``conn`` to ``handle`` (non-blocking); bad ones are counted, not handled."""
    while True:
        msg = conn.recv_match(blocking=False)
        if msg is None:
            return
        kind = msg.get_type()
        if kind == "BAD_DATA":
            rejected["mavlink_bad_data"] += 1
        elif not valid(msg):
            rejected[f"mavlink_{kind.lower()}"] += 1
        else:
            handle(msg)


# ----------------------------------------------------------------------------------------------------------------------
# Companion side: setpoints to the autopilot, odometry back
# ----------------------------------------------------------------------------------------------------------------------


def setpoint_fields(sp: messages.Setpoint) -> tuple:
    """The NED fields ``(x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate)`` of a project setpoint."""
    return (*ned.enu_to_ned(sp.pos_m), *ned.enu_to_ned(sp.vel_mps), *ned.enu_to_ned(sp.acc_mps2),
            float(ned.yaw_enu_to_ned(sp.yaw_rad)), float(ned.yaw_rate_enu_to_ned(sp.yaw_rate_radps)))


def odometry_from(pos: Any, att: Any, header: messages.Header) -> messages.Odometry:
    """Project odometry from ``LOCAL_POSITION_NED`` and ``ATTITUDE``."""
    euler = ned.attitude_ned_to_enu([att.roll, att.pitch, att.yaw])
    omega = ned.body_rates_frd_to_flu([att.rollspeed, att.pitchspeed, att.yawspeed])
    return messages.Odometry(header, tuple(ned.ned_to_enu([pos.x, pos.y, pos.z]).tolist()),
                             tuple(ned.ned_to_enu([pos.vx, pos.vy, pos.vz]).tolist()), tuple(euler.tolist()),
                             tuple(omega.tolist()))


def run_mavlink(cfg: Config, endpoint: str, *, vehicle: str = "uav0", arm: bool = False, offboard: bool = False,
                wait_s: float = 10.0, stop: threading.Event | None = None, log: Callable[[str], None] = print,
                **net: Any) -> dict[str, Any]:
    """Bridge the shaper's setpoints to a MAVLink autopilot at ``endpoint`` until ``stop``; returns counters."""
    conn = _connect(endpoint, system=1, component=COMP_ONBOARD_COMPUTER)
    from pymavlink import mavutil

    mav = mavutil.mavlink
    t_boot = time.monotonic()
    boot_ms = lambda: int((time.monotonic() - t_boot) * 1e3) & 0xFFFFFFFF
    heartbeat = lambda: conn.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                mav.MAV_STATE_ACTIVE)
    state: dict[str, Any] = {"pos": None, "att": None, "target": None}
    rejected: Counter[str] = Counter()

    def on_mavlink(msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() != COMP_ONBOARD_COMPUTER and state["target"] is None:
            state["target"] = (msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "LOCAL_POSITION_NED":
            state["pos"] = msg
        elif kind == "ATTITUDE":
            state["att"] = msg

    t0 = time.monotonic()  # the autopilot must answer, and know where it is, before anything streams
    while state["target"] is None or state["pos"] is None or state["att"] is None:
        if time.monotonic() - t0 > wait_s or (stop is not None and stop.is_set()):
            conn.close()
            missing = "heartbeat" if state["target"] is None else "position estimate (LOCAL_POSITION_NED)" \
                if state["pos"] is None else "attitude (ATTITUDE)"
            raise ValueError(f"mavlink {endpoint}: no {missing} from the autopilot in {wait_s:g} s; refusing to "
                             "start (is it running, and does it have a local position estimate?)")
        heartbeat()
        time.sleep(0.05)
        _drain(conn, on_mavlink, rejected)
    log(f"mavlink: autopilot {state['target'][0]}/{state['target'][1]} at {endpoint} has a position estimate")
    node = Node("mavlink", vehicle, **net)
    lock = threading.Lock()
    latest: dict[str, Any] = {"sp": None, "t": 0.0}
    counts = Counter()
    timeout_s = cfg.deploy.command_timeout_s

    def on_setpoint(sp: messages.Setpoint, t_ns: int) -> None:
        with lock:
            latest["sp"], latest["t"] = sp, time.monotonic()

    node.subscribe("setpoint", on_setpoint)
    sysid, compid = state["target"]
    last_pos = {"msg": None}
    next_hb = [0.0]

    def command(cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        conn.mav.command_long_send(sysid, compid, cmd, 0, *p)
        counts["commands_sent"] += 1

    def body(now: float) -> bool:
        _drain(conn, on_mavlink, node.rejected)
        pos, att = state["pos"], state["att"]
        if pos is not None and att is not None and pos is not last_pos["msg"]:
            node.publish("odom", odometry_from(pos, att, node.header("odom")))
            last_pos["msg"] = pos
        with lock:
            sp, age = latest["sp"], now - latest["t"]
        streaming = sp is not None and age <= timeout_s and sp.mode == "track" and sp.goal_id >= 0
        if streaming:
            conn.mav.set_position_target_local_ned_send(boot_ms(), sysid, compid, FRAME_LOCAL_NED,
                                                        TYPE_MASK_ALL_FIELDS, *setpoint_fields(sp))
            counts["setpoints_sent"] += 1
            if counts["setpoints_sent"] == int(cfg.deploy.setpoint_hz):  # PX4 wants a stream before OFFBOARD
                if offboard:
                    command(CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_CUSTOM_MAIN_MODE_OFFBOARD)
                    log("mavlink: OFFBOARD requested")
                if arm:
                    command(CMD_ARM_DISARM, 1.0)
                    log("mavlink: arming requested")
        reason = "streaming" if streaming else ("no setpoint" if sp is None else "shaper silent" if age > timeout_s
                                                else f"shaper {sp.mode}" if sp.mode != "track" else "between flights")
        if reason != node.detail:
            log(f"mavlink: {reason}")
        node.mode, node.detail = ("streaming" if streaming else "holding"), reason
        if now >= next_hb[0]:
            heartbeat()
            next_hb[0] = now + 1.0
        node.tick()
        node.heartbeat(now)
        return True

    try:
        run_loop(cfg.deploy.setpoint_hz, body, stop)
    finally:
        node.close()
        conn.close()
    return {**counts, "rejected": dict(node.rejected)}


# ----------------------------------------------------------------------------------------------------------------------
# Vehicle side: a simulated autopilot for HIL
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OffboardSetpoint:
    """A received ``SET_POSITION_TARGET_LOCAL_NED`` in project (ENU) terms, as ``SimVehicle.step`` takes it."""

    pos_m: tuple[float, float, float]
    vel_mps: tuple[float, float, float]
    acc_mps2: tuple[float, float, float]
    yaw_rad: float
    yaw_rate_radps: float


def offboard_setpoint(msg: Any) -> OffboardSetpoint:
    """ENU setpoint from the NED message; fields whose ``*_IGNORE`` bit is set read as 0."""
    mask = int(msg.type_mask)
    on = lambda bit, v: 0.0 if mask & bit else float(v)
    pos = ned.ned_to_enu([on(1, msg.x), on(2, msg.y), on(4, msg.z)])
    vel = ned.ned_to_enu([on(8, msg.vx), on(16, msg.vy), on(32, msg.vz)])
    acc = ned.ned_to_enu([on(64, msg.afx), on(128, msg.afy), on(256, msg.afz)])
    return OffboardSetpoint(tuple(pos.tolist()), tuple(vel.tolist()), tuple(acc.tolist()),
                            float(ned.yaw_ned_to_enu(on(1024, msg.yaw))),
                            float(ned.yaw_rate_enu_to_ned(on(2048, msg.yaw_rate))))


class MavlinkAutopilot:
    """The simulated vehicle's autopilot end of a MAVLink link (listening at ``endpoint``, e.g.
    ``udpin:127.0.0.1:14540``). Call :meth:`poll` once a vehicle step: it reads what arrived and reports the
    vehicle's state; :meth:`setpoint` is the newest offboard setpoint not older than ``max_age_s``.
    """

    def __init__(self, endpoint: str, max_age_s: float = 0.3) -> None:
        self.conn = _connect(endpoint, system=1, component=1)
        from pymavlink import mavutil

        self.mav = mavutil.mavlink
        self.max_age_s = max_age_s
        self.t_boot = time.monotonic()
        self._sp: tuple[OffboardSetpoint, float] | None = None
        self.commands: list[tuple[int, tuple[float, ...]]] = []
        """Every ``COMMAND_LONG`` received: (command id, params); arming and mode changes show up here."""
        self.mode_requests: list[tuple[int, int]] = []
        """Every ``SET_MODE`` received: (base_mode, custom_mode)."""
        self.rejected: Counter[str] = Counter()
        self.setpoints = 0
        self._next_hb = 0.0

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._sp = (offboard_setpoint(msg), time.monotonic())
            self.setpoints += 1
        elif kind == "COMMAND_LONG":
            self.commands.append((int(msg.command), (msg.param1, msg.param2, msg.param3)))
            self.conn.mav.command_ack_send(msg.command, self.mav.MAV_RESULT_ACCEPTED)
        elif kind == "SET_MODE":
            self.mode_requests.append((int(msg.base_mode), int(msg.custom_mode)))

    def clear(self) -> None:
        """Forget the current setpoint (a new flight starts from a hold)."""
        self._sp = None

    def setpoint(self) -> OffboardSetpoint | None:
        """The newest offboard setpoint, or None when none arrived within ``max_age_s``."""
        if self._sp is None or time.monotonic() - self._sp[1] > self.max_age_s:
            return None
        return self._sp[0]

    def poll(self, pos_m: np.ndarray, vel_mps: np.ndarray, euler_rad: np.ndarray, omega_radps: np.ndarray) -> None:
        """Read incoming messages, then report the vehicle state (project frames in, NED out) and, each second, a
        heartbeat.
        """
        _drain(self.conn, self._handle, self.rejected)
        ms = int((time.monotonic() - self.t_boot) * 1e3) & 0xFFFFFFFF  # (udpin sends nothing before a peer writes)
        now = time.monotonic()
        if now >= self._next_hb:
            self.conn.mav.heartbeat_send(self.mav.MAV_TYPE_QUADROTOR, self.mav.MAV_AUTOPILOT_PX4, 0, 0,
                                         self.mav.MAV_STATE_ACTIVE)
            self._next_hb = now + 1.0
        p, v = ned.enu_to_ned(pos_m), ned.enu_to_ned(vel_mps)
        att = ned.attitude_enu_to_ned(euler_rad)
        rates = ned.body_rates_flu_to_frd(omega_radps)
        self.conn.mav.local_position_ned_send(ms, *map(float, p), *map(float, v))
        self.conn.mav.attitude_send(ms, *map(float, att), *map(float, rates))

    def close(self) -> None:
        """Close the MAVLink connection."""
        self.conn.close()
