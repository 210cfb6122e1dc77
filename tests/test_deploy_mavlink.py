"""The MAVLink link: setpoint streaming and its safety rules, odometry conversion, and a loopback HIL flight."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cmrl_ti.config import Config
from cmrl_ti.deploy import messages
from cmrl_ti.deploy.launch import free_port
from cmrl_ti.deploy.mavlink import MavlinkAutopilot, check_endpoint, run_mavlink
from cmrl_ti.deploy.transport import Node

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "cmrl"


class _Rig:
    """A simulated autopilot (polled at 50 Hz from a thread, fixed state), the bridge node in a thread, and a
    zenoh node playing the shaper."""

    def __init__(self, **bridge_kwargs) -> None:
        port = free_port()
        self.autopilot = MavlinkAutopilot(f"udpin:127.0.0.1:{port}")
        self.stop = threading.Event()
        self.state = [np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.zeros(3)]
        threading.Thread(target=self._autopilot_loop, daemon=True).start()
        ep = f"tcp/127.0.0.1:{free_port()}"
        self.shaper = Node("shaper", "uav0", listen=[ep])
        self.odom: list[messages.Odometry] = []
        self.shaper.subscribe("odom", lambda m, t: self.odom.append(m))
        self.result: dict = {}
        self.bridge = threading.Thread(target=self._bridge, args=(f"udpout:127.0.0.1:{port}", ep, bridge_kwargs),
                                       daemon=True)
        self.bridge.start()

    def _autopilot_loop(self) -> None:
        while not self.stop.is_set():
            self.autopilot.poll(*self.state)
            time.sleep(0.02)

    def _bridge(self, endpoint, ep, kwargs) -> None:
        self.result = run_mavlink(Config(), endpoint, connect=[ep], stop=self.stop, log=lambda s: None, wait_s=10,
                                  **kwargs)

    def publish(self, mode: str, seconds: float, goal_id: int = 0) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.shaper.publish("setpoint", messages.Setpoint(
                self.shaper.header("setpoint"), goal_id, mode, (1.0, 2.5, 3.0), (0.0, 1.0, 0.0), (0.5, 0.0, 0.0),
                float(np.pi / 2), 0.1, (1.0, 0.0, 0.0, 0.0), 9.81))
            time.sleep(0.01)

    def close(self) -> None:
        self.stop.set()
        self.bridge.join(5)
        self.shaper.close()
        self.autopilot.close()


def test_setpoints_stream_only_while_the_shaper_tracks():
    rig = _Rig()
    try:
        deadline = time.monotonic() + 15
        while not rig.odom and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rig.odom, "the bridge published no odometry"
        o = rig.odom[-1]
        assert np.allclose(o.pos_m, (1.0, 2.0, 3.0), atol=1e-5) and np.allclose(o.vel_mps, (0.0, 1.0, 0.0), atol=1e-5)
        rig.publish("track", 1.0)
        sp = rig.autopilot.setpoint()
        assert sp is not None and rig.autopilot.setpoints > 40  # about 100 Hz
        # ENU (1, 2.5, 3) east/north/up went out as NED (2.5, 1, -3) and came back; yaw pi/2 (north) as NED 0.
        assert np.allclose(sp.pos_m, (1.0, 2.5, 3.0), atol=1e-5) and np.allclose(sp.acc_mps2, (0.5, 0.0, 0.0))
        assert sp.yaw_rad == pytest.approx(np.pi / 2, abs=1e-5) and sp.yaw_rate_radps == pytest.approx(0.1, abs=1e-6)
        # The shaper goes silent (killed): the stream stops within the 0.3 s timeout, the autopilot holds.
        time.sleep(0.5)
        count = rig.autopilot.setpoints
        time.sleep(0.5)
        assert rig.autopilot.setpoints == count and rig.autopilot.setpoint() is None
        # A failsafe (or idle, or between-flights) shaper is not forwarded either.
        rig.publish("failsafe", 0.5)
        rig.publish("track", 0.5, goal_id=-1)
        assert rig.autopilot.setpoints == count
        assert rig.autopilot.commands == [] and rig.autopilot.mode_requests == []  # never arms by itself
    finally:
        rig.close()


def test_arming_and_offboard_only_when_asked():
    rig = _Rig(arm=True, offboard=True)
    try:
        time.sleep(1.0)
        rig.publish("track", 2.0)
        time.sleep(0.3)
        commands = [c for c, _ in rig.autopilot.commands]
        assert 400 in commands and 176 in commands  # MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE
        assert rig.autopilot.setpoints >= 100  # both only after a second of streaming, as PX4 requires
    finally:
        rig.close()


def test_no_position_estimate_refuses_to_start():
    port = free_port()  # nobody listens: no heartbeat, no position
    with pytest.raises(ValueError, match="no heartbeat from the autopilot in 0.5 s; refusing to start"):
        run_mavlink(Config(), f"udpout:127.0.0.1:{port}", wait_s=0.5, log=lambda s: None)


def test_bad_mavlink_values_are_counted_not_used():
    from collections import Counter

    from cmrl_ti.deploy.mavlink import _connect, _drain

    port = free_port()
    rx = _connect(f"udpin:127.0.0.1:{port}", system=1, component=1)
    tx = _connect(f"udpout:127.0.0.1:{port}", system=1, component=191)
    try:
        tx.mav.local_position_ned_send(0, float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0)
        tx.mav.local_position_ned_send(0, 1.0, 2.0, 3.0, 1e6, 0.0, 0.0)  # 1,000 km/s
        tx.mav.local_position_ned_send(0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
        time.sleep(0.2)
        good, rejected = [], Counter()
        _drain(rx, good.append, rejected)
        assert rejected["mavlink_local_position_ned"] == 2 and len(good) == 1 and good[0].x == 1.0
    finally:
        rx.close()
        tx.close()


@pytest.mark.parametrize("text, ok", [("udpout:127.0.0.1:14540", True), ("udpin:0.0.0.0:14540", True),
                                      ("tcp:localhost:5760", True), ("udp:127.0.0.1", False), ("bogus", False),
                                      ("udpout:127.0.0.1:99999", False), ("/dev/nosuch-tty", False)])
def test_mavlink_endpoints(text, ok):
    if ok:
        assert check_endpoint(text) == text
    else:
        with pytest.raises(ValueError, match="--mavlink"):
            check_endpoint(text)


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped policy")
@pytest.mark.slow
def test_loopback_flight_over_mavlink_reaches_the_goal(tmp_path):
    """policy -> shaper -> mavlink bridge -> HIL autopilot (simulator), all on loopback, in real processes."""
    from conftest import make_scene

    from cmrl_ti.deploy.launch import launch

    scene = make_scene([[2.5, 6.0, 0.3], [-3.0, 9.0, 1.0]], start=(0.0, 1.0, 3.0), goal=(0.0, 8.0, 3.0), path=7.0)
    scene.save(tmp_path / "short.json")
    reports = launch(str(SHIPPED), str(tmp_path / "short.json"), tmp_path / "run", flights=1, timeout_s=300,
                     config_args=["--set", "episode.max_episode_s=30"], link="mavlink")
    assert [r["outcome"] for r in reports] == ["arrive"], (tmp_path / "run" / "mavlink.log").read_text()
    assert reports[0]["mavlink_setpoints"] > 50
    assert reports[0]["mavlink_commands"] == [] and reports[0]["mavlink_mode_requests"] == 0


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped policy")
def test_killing_the_shaper_stops_the_stream_and_the_autopilot_holds(tmp_path, rt):
    """Real shaper, bridge and policy processes; the simulated autopilot flies in this process. SIGKILL the shaper
    mid-flight: the bridge stops streaming within its 0.3 s timeout and the vehicle holds its position."""
    import os
    import signal
    import subprocess
    import sys

    from conftest import make_scene

    from cmrl_ti.deploy import nodes
    from cmrl_ti.deploy.launch import stop_process

    scene = make_scene([[2.5, 6.0, 0.3]], start=(0.0, 1.0, 3.0), goal=(0.0, 25.0, 3.0), path=24.0)
    cfg = Config()
    ep = [f"tcp/127.0.0.1:{free_port()}" for _ in range(4)]
    mav = f"127.0.0.1:{free_port()}"
    autopilot = MavlinkAutopilot(f"udpin:{mav}")
    stop = threading.Event()
    base = [sys.executable, "-m", "cmrl_ti.cli.main", "deploy"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs: dict = {}
    trace: list = []  # (time, position, setpoints received so far)
    seen: dict = {}

    def watch() -> None:
        time.sleep(1.0)
        procs["shaper"] = subprocess.Popen([*base, "shaper", "--listen", ep[1], "--connect", ep[0]], env=env,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs["mavlink"] = subprocess.Popen([*base, "mavlink", "--mavlink", f"udpout:{mav}", "--listen", ep[2],
                                             "--connect", ep[0], "--connect", ep[1]], env=env,
                                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs["policy"] = subprocess.Popen([*base, "policy", "--policy", str(SHIPPED), "--listen", ep[3],
                                            *[a for e in ep[:3] for a in ("--connect", e)]], env=env,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (trace and trace[-1][1][1] > 4.0):
            time.sleep(0.05)
        seen["flying"] = bool(trace and trace[-1][1][1] > 4.0)
        procs["shaper"].send_signal(signal.SIGKILL)
        seen["killed"] = time.monotonic()
        time.sleep(6.0)
        stop.set()

    real_poll = autopilot.poll

    def poll(pos, vel, euler, omega):  # record what the vehicle does, step by step
        real_poll(pos, vel, euler, omega)
        trace.append((time.monotonic(), np.array(pos), autopilot.setpoints, float(np.linalg.norm(vel))))

    autopilot.poll = poll
    thread = threading.Thread(target=watch)
    thread.start()
    try:
        reports = nodes.run_hil(cfg, scene, [((0.0, 1.0, 3.0), (0.0, 25.0, 3.0))], listen=[ep[0]], stop=stop,
                                log=lambda s: None, autopilot=autopilot, wait_for=("policy", "shaper", "mavlink"))
    finally:
        stop.set()
        thread.join(150)
        for p in procs.values():
            stop_process(p)
        autopilot.close()
    assert seen.get("flying"), "the vehicle never started flying"
    after = [row for row in trace if row[0] > seen["killed"] + 1.0]
    assert after and after[-1][2] == after[0][2], "setpoints kept arriving after the shaper died"
    settled = [row for row in trace if row[0] > seen["killed"] + 4.5]
    assert settled and max(r[3] for r in settled) < 0.1  # braked by the autopilot's hold
    assert np.ptp(np.array([r[1] for r in settled]), axis=0).max() < 0.05  # and holds
    assert [r["outcome"] for r in reports] == ["aborted"]
    assert reports[0]["mavlink_commands"] == []
