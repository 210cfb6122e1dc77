"""The three deployment processes: policy node, shaper node, hardware-in-the-loop vehicle.

Each ``run_*`` function opens a :class:`~cmrl_ti.deploy.transport.Node`, wires validated subscriptions to
its core (``controller.PolicyCore``, ``shaping.Shaper``, ``vehicle.SimVehicle``), runs its loop at its rate,
publishes a status heartbeat once a second, and returns on ``stop`` (Ctrl-C in the CLI).

Topics (under ``cmrl/<vehicle>/``): the vehicle publishes ``depth`` (10 Hz), ``odom`` (100 Hz), ``goal`` (1 Hz
and on every new flight) ``report`` (end of each flight) and ``scene`` (the scene file's JSON, with the goal); the policy node publishes ``cmd`` (one per depth
frame); the shaper publishes ``setpoint`` (100 Hz). Every node publishes ``status/<node>``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from . import messages
from .transport import Node, run_loop


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else 0.0


# ----------------------------------------------------------------------------------------------------------------------
# Policy node
# ----------------------------------------------------------------------------------------------------------------------


def run_policy(policy_spec: str, cfg: Config, *, vehicle: str = "uav0", runtime: str = "onnx",
               stop: threading.Event | None = None, log: Callable[[str], None] = print, **net: Any) -> None:
    """Subscribe depth / odometry / goal, command once per depth frame, stop commanding when inputs go stale."""
    from .controller import PolicyCore, load_controller

    core = PolicyCore(load_controller(policy_spec, cfg, runtime), cfg)
    node = Node("policy", vehicle, **net)
    lock = threading.Lock()
    latencies: list[float] = []
    inbox: dict[str, Any] = {"frame": None}  # the newest decoded depth frame, not yet answered
    wake = threading.Condition()
    halt = stop or threading.Event()

    def on_depth(frame: messages.DepthFrame, t_ns: int) -> None:
        # Receive callbacks only hand over decoded messages; inference runs on the worker below, so zenoh's
        # threads never wait for the network. A frame that arrives before the previous one was answered
        # replaces it (the older one is counted as dropped).
        with wake:
            if inbox["frame"] is not None:
                node.rejected["superseded"] += 1
            inbox["frame"] = (frame, t_ns)
            wake.notify()

    def worker() -> None:
        while not halt.is_set():
            with wake:
                if inbox["frame"] is None:
                    wake.wait(0.1)
                item, inbox["frame"] = inbox["frame"], None
            if item is None:
                continue
            frame, t_ns = item
            with lock:
                out = core.on_depth(frame, t_ns)
                if out is None:
                    continue
                cmd = messages.Command(node.header("cmd"), core.goal.goal_id, out[:3], out[3], frame.header.stamp_ns)
            node.publish("cmd", cmd)
            latencies.append((time.time_ns() - frame.header.stamp_ns) * 1e-6)
            del latencies[:-100]

    def on_odom(msg, t_ns):
        with lock:
            core.on_odom(msg, t_ns)

    def on_goal(msg, t_ns):
        with lock:
            core.on_goal(msg)

    node.subscribe("depth", on_depth)
    node.subscribe("odom", on_odom)
    node.subscribe("goal", on_goal)
    inference = threading.Thread(target=worker, name="policy-inference", daemon=True)
    inference.start()

    def body(now: float) -> bool:
        node.tick()
        with lock:
            reason = core.stale(time.time_ns()) or core.reason
        if reason != node.detail:
            log(f"policy: {reason}")
        node.mode = "commanding" if reason == "commanding" else "holding"
        node.detail = reason
        node.latency_ms = _percentile(latencies, 50)
        node.heartbeat(now)
        return True

    try:
        run_loop(cfg.dynamics.control_hz, body, halt)
    finally:
        halt.set()
        inference.join(2.0)
        node.close()


# ----------------------------------------------------------------------------------------------------------------------
# Shaper node
# ----------------------------------------------------------------------------------------------------------------------


def run_shaper(cfg: Config, *, vehicle: str = "uav0", stop: threading.Event | None = None,
               log: Callable[[str], None] = print, **net: Any) -> None:
    """Commands in, 100 Hz setpoints out; watchdog to failsafe; re-synchronised to odometry on a new goal."""
    from .shaping import Shaper

    shaper = Shaper(cfg)
    node = Node("shaper", vehicle, **net)
    lock = threading.Lock()
    state: dict[str, Any] = {"odom": None, "goal_id": -1, "pending_sync": False}

    def on_cmd(cmd: messages.Command, t_ns: int) -> None:
        with lock:
            if cmd.goal_id == state["goal_id"] and not state["pending_sync"]:
                shaper.command(cmd.acc_mps2, cmd.yaw_rate_radps, time.monotonic())
            else:
                node.rejected["stale_goal"] += 1

    def on_odom(msg: messages.Odometry, t_ns: int) -> None:
        with lock:
            state["odom"] = msg

    def on_goal(msg: messages.Goal, t_ns: int) -> None:
        with lock:
            if msg.goal_id != state["goal_id"]:
                state["goal_id"], state["pending_sync"] = msg.goal_id, True

    node.subscribe("cmd", on_cmd)
    node.subscribe("odom", on_odom)
    node.subscribe("goal", on_goal)

    def body(now: float) -> bool:
        node.tick()
        with lock:
            if state["pending_sync"] and state["odom"] is not None:
                o = state["odom"]
                shaper.sync(o.pos_m, o.euler_rad[2])
                state["pending_sync"] = False
            sp = shaper.step(now)
            goal_id = state["goal_id"] if not state["pending_sync"] else -1
            node.rejected["clamped"] = shaper.clamped
        node.publish("setpoint", messages.Setpoint(
            node.header("setpoint"), goal_id, sp.mode, tuple(sp.pos_m), tuple(sp.vel_mps), tuple(sp.acc_mps2),
            sp.yaw_rad, sp.yaw_rate_radps, tuple(sp.quat_wxyz), sp.thrust_n))
        node.set_mode(sp.mode, log)
        node.heartbeat(now)
        return True

    try:
        run_loop(cfg.deploy.setpoint_hz, body, stop)
    finally:
        node.close()


# ----------------------------------------------------------------------------------------------------------------------
# Hardware-in-the-loop vehicle
# ----------------------------------------------------------------------------------------------------------------------


def run_hil(cfg: Config, scenes, flights: list[tuple], *, vehicle: str = "uav0",
            out_dir: str | Path | None = None, wait_for: Sequence[str] = ("policy", "shaper"),
            wait_timeout_s: float = 60.0, stop: threading.Event | None = None,
            log: Callable[[str], None] = print, autopilot=None, **net: Any) -> list[dict[str, Any]]:
    """Fly ``flights`` with the simulator as the vehicle; returns one report a flight.

    ``scenes`` is a scene or a list of them; each flight is ``(start, goal)`` (first scene) or
    ``(start, goal, scene_index)``.

    Waits until the ``wait_for`` nodes publish a status, then for each flight: reset, publish odometry for
    0.3 s, publish the goal, then step at 100 Hz on the newest setpoint of this flight (hold without one),
    render and publish depth at 10 Hz, until an event or the episode time limit.

    ``autopilot`` (a :class:`~cmrl_ti.deploy.mavlink.MavlinkAutopilot`): the vehicle plays a MAVLink
    autopilot instead: setpoints come from its offboard stream (none fresh: hold) and the state goes out as
    ``LOCAL_POSITION_NED`` / ``ATTITUDE`` rather than zenoh odometry; depth, goal and reports stay on zenoh.
    """
    from .vehicle import SimVehicle

    sim = SimVehicle(cfg, scenes)
    node = Node("hil", vehicle, **net)
    lock = threading.Lock()
    latest: dict[str, Any] = {"setpoint": None}
    seen: set[str] = set()
    latencies: list[float] = []

    def on_setpoint(sp: messages.Setpoint, t_ns: int) -> None:
        with lock:
            latest["setpoint"] = sp

    def on_status(st: messages.Status, t_ns: int) -> None:
        with lock:
            seen.add(st.node)

    def on_cmd(cmd: messages.Command, t_ns: int) -> None:
        with lock:
            latencies.append((t_ns - cmd.depth_stamp_ns) * 1e-6)

    node.subscribe("setpoint", on_setpoint)
    node.subscribe("cmd", on_cmd)
    for other in wait_for:
        node.subscribe(f"status/{other}", on_status, kind="status")
    t0 = time.monotonic()
    if autopilot is not None and flights:  # the bridge starts only once the autopilot knows where it is
        sim.reset(flights[0][0], flights[0][1], int(flights[0][2]) if len(flights[0]) > 2 else 0)
    while not set(wait_for) <= seen:
        if (stop is not None and stop.is_set()) or time.monotonic() - t0 > wait_timeout_s:
            node.close()
            raise TimeoutError(f"nodes {sorted(set(wait_for) - seen)} did not come up in {wait_timeout_s:.0f} s")
        node.publish_status()
        for _ in range(5):
            if autopilot is not None:
                autopilot.poll(sim.pos_m, sim.vel_mps, sim.euler_rad, sim.omega_radps)
            time.sleep(0.02)
    scene_json = [sc.to_json_text().encode() for sc in (scenes if isinstance(scenes, (list, tuple)) else [scenes])]
    render_every = max(1, int(round(cfg.deploy.setpoint_hz / cfg.dynamics.control_hz)))
    max_steps = int(round(cfg.episode.max_episode_s * cfg.deploy.setpoint_hz))
    reports: list[dict[str, Any]] = []
    try:
        for goal_id, flight in enumerate(flights):
            if stop is not None and stop.is_set():
                break
            start, goal = flight[0], flight[1]
            scene_index = int(flight[2]) if len(flight) > 2 else 0
            sim.reset(start, goal, scene_index)
            if autopilot is not None:
                autopilot.clear()
            with lock:
                latencies.clear()
            goal_msg = lambda: messages.Goal(node.header("goal"), goal_id, tuple(float(g) for g in goal))  # noqa: E731
            positions = [sim.pos_m]
            state = {"k": 0, "outcome": None, "path": 0.0}
            settle = int(0.3 * cfg.deploy.setpoint_hz)

            def body(now: float) -> bool:
                k = state["k"]
                if k == settle or (k > settle and k % int(cfg.deploy.setpoint_hz) == 0):
                    node.publish("goal", goal_msg())
                    node.publish_bytes("scene", scene_json[scene_index])
                if autopilot is not None:
                    sp = autopilot.setpoint() if k > settle else None
                    if sp is None and state.get("streamed"):  # offboard lost: the autopilot brakes and holds
                        sim.brake_in_place()
                    state["streamed"] = sp is not None
                else:
                    with lock:
                        sp = latest["setpoint"]
                    sp = sp if (k > settle and sp is not None and sp.goal_id == goal_id and sp.mode != "idle") else None
                event = sim.step(sp) if k > settle else None
                p = sim.pos_m
                state["path"] += float(np.linalg.norm(p - positions[-1]))
                positions.append(p)
                if autopilot is not None:
                    autopilot.poll(p, sim.vel_mps, sim.euler_rad, sim.omega_radps)
                else:
                    node.publish("odom", messages.Odometry(node.header("odom"), tuple(p), tuple(sim.vel_mps),
                                                           tuple(sim.euler_rad), tuple(sim.omega_radps)))
                if k % render_every == 0:
                    node.publish("depth", messages.depth_frame(sim.render(), node._seq["depth"], time.time_ns()))
                    node._seq["depth"] += 1
                node.tick()
                if k % int(cfg.deploy.setpoint_hz) == 0:
                    node.mode = f"flight {goal_id}"
                    node.publish_status()
                state["k"] = k + 1
                if event is not None:
                    state["outcome"] = event
                    return False
                if k - settle >= max_steps:
                    state["outcome"] = "timeout"
                    return False
                return True

            run_loop(cfg.deploy.setpoint_hz, body, stop)
            outcome = state["outcome"] or "aborted"
            if outcome == "arrive":  # hold a moment so the other nodes see the end of the flight
                time.sleep(0.2)
            time_s = max(0, state["k"] - settle) / cfg.deploy.setpoint_hz
            node.publish("report", messages.FlightReport(node.header("report"), goal_id, outcome, time_s,
                                                         state["path"]))
            with lock:
                lat = list(latencies)
            reports.append({"flight": goal_id, "scene": scene_index, "outcome": outcome, "time_s": time_s, "path_m": state["path"],
                            "start_m": list(map(float, start)), "goal_m": list(map(float, goal)),
                            "depth_to_command_ms_p50": _percentile(lat, 50),
                            "depth_to_command_ms_p99": _percentile(lat, 99), "commands": len(lat),
                            "positions_m": np.array(positions).round(3).tolist(),
                            **({} if autopilot is None else {"mavlink_setpoints": autopilot.setpoints,
                                                             "mavlink_commands": [c for c, _ in autopilot.commands],
                                                             "mavlink_mode_requests": len(autopilot.mode_requests)})})
            log(f"hil: flight {goal_id}: {outcome} after {time_s:.1f} s, {state['path']:.1f} m flown")
    finally:
        node.close()
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "flights.json").write_text(json.dumps(reports, indent=1) + "\n")
    return reports


# ----------------------------------------------------------------------------------------------------------------------
# Recorder
# ----------------------------------------------------------------------------------------------------------------------


def run_record(cfg: Config, out_dir: str | Path, *, vehicle: str = "uav0", duration_s: float | None = None,
               max_gap_s: float = 1.0, stop: threading.Event | None = None, log: Callable[[str], None] = print,
               **net: Any) -> dict[str, Any]:
    """Record received depth + odometry (+ goal, commands) as a representation dataset (``represent/dataset.py``).

    Each depth frame becomes one sample: depth adapted to the profile (the policy's preprocessing), its CA
    image, ``s_t`` from the newest odometry and goal, and the newest command (normalised to [-1, 1]). A new
    goal id, or a gap of more than ``max_gap_s`` between frames, ends the episode. Frames before the first
    goal or odometry are skipped. Stops after ``duration_s`` or on ``stop`` / Ctrl-C; returns the manifest.
    """
    import torch

    from ..agent.manifest import camera_signature
    from ..represent.collision_aware import CollisionAwareProcessor
    from ..represent.dataset import DatasetWriter
    from .controller import odom_state
    from .depth import adapt_depth_mm

    ca = CollisionAwareProcessor(cfg.camera, cfg.represent.ca, "cpu")
    writer = DatasetWriter(out_dir, manifest_extra={"camera": camera_signature(cfg.camera), "policy": "recorded",
                                                    "collect": {"source": f"zenoh cmrl/{vehicle}"}})
    node = Node("record", vehicle, **net)
    lock = threading.Lock()
    latest: dict[str, Any] = {"odom": None, "goal": None, "cmd": None}
    frames: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = []
    scale = np.array(cfg.dynamics.action_scale)

    def on_depth(frame: messages.DepthFrame, t_ns: int) -> None:
        with lock:
            o, g, c = latest["odom"], latest["goal"], latest["cmd"]
            if o is None or g is None:
                return
            s = odom_state(o, g, cfg.reward)
            a = np.zeros(4) if c is None else np.array([*c.acc_mps2, c.yaw_rate_radps]) / scale
            frames.append((g.goal_id, t_ns, frame, s[0].numpy(), a.astype(np.float32)))  # adapted when written

    for topic in ("odom", "goal", "cmd"):
        node.subscribe(topic, lambda msg, t, topic=topic: latest.__setitem__(topic, msg))
    node.subscribe("depth", on_depth)

    def flush_episodes(final: bool) -> None:
        with lock:
            if not frames:
                return
            cut = [i for i in range(1, len(frames)) if frames[i][0] != frames[i - 1][0]
                   or (frames[i][1] - frames[i - 1][1]) * 1e-9 > max_gap_s]
            bounds = [0, *cut] + ([len(frames)] if final else [])
            episodes = [frames[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
            del frames[:bounds[-1]]
        for ep in episodes:
            raw = np.stack([adapt_depth_mm(messages.depth_mm_array(f[2]), cfg.camera) for f in ep])
            writer.add_episode(raw, ca(torch.from_numpy(raw)).numpy(), np.stack([f[3] for f in ep]),
                               np.stack([f[4] for f in ep]), scene_seed=0)
            log(f"record: episode of {len(ep)} frames (goal {ep[0][0]})")

    t0 = time.monotonic()
    try:
        while (stop is None or not stop.is_set()) and (duration_s is None or time.monotonic() - t0 < duration_s):
            time.sleep(0.5)
            flush_episodes(final=False)
            node.tick()
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
    flush_episodes(final=True)
    return writer.close()
