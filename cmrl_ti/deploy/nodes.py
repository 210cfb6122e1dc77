"""The three deployment processes: policy node, shaper node, hardware-in-the-loop vehicle.

Each ``run_*`` function opens a :class:`~cmrl_ti.deploy.transport.Node`, wires validated subscriptions to
its core (``controller.PolicyCore``, ``shaping.Shaper``, ``vehicle.SimVehicle``), runs its loop at its rate,
publishes a status heartbeat once a second, and returns on ``stop`` (Ctrl-C in the CLI).

Topics (under ``cmrl/<vehicle>/``): the vehicle publishes ``depth`` (10 Hz), ``odom`` (100 Hz), ``goal`` (1 Hz
and on every new flight) ``report`` (end of each flight) and ``scene`` (the scene file's JSON, with the goal);
the policy node publishes ``cmd`` (one per depth frame); the shaper publishes ``setpoint`` (100 Hz). Every node
publishes ``status/<node>``.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..task import rollout
from . import messages
from .launch import NODE_WAIT_S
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


class HilFlight:
    """One hardware-in-the-loop flight: the 100 Hz vehicle loop, its state as attributes.

    Each :meth:`step` publishes the goal and scene (after 0.3 s of settling, then once a second), takes the
    newest setpoint of this flight (or the autopilot's offboard setpoint; none fresh: hold), steps the simulated
    vehicle, publishes odometry (or feeds the autopilot) and depth at the control rate, and ends the flight on an
    event or at the episode time limit.

    Args:
        link: The running :class:`HilLink` (node, vehicle, latest setpoint).
        goal_id: Flight number, carried by the goal and the setpoints that answer it.
        start, goal: Endpoints (3,) metres.
        scene_index: Scene of the flight.
    """

    def __init__(self, link: HilLink, goal_id: int, start, goal, scene_index: int = 0) -> None:
        self.link, self.goal_id, self.scene_index = link, goal_id, scene_index
        self.start, self.goal = start, goal
        hz = link.cfg.deploy.setpoint_hz
        self.settle_steps = int(0.3 * hz)
        self.max_steps = round(link.cfg.episode.max_episode_s * hz)
        self.render_every = max(1, round(hz / link.cfg.dynamics.control_hz))
        self.k = 0
        self.outcome: str | None = None
        self.path_m = 0.0
        self.streamed = False
        link.sim.reset(start, goal, scene_index)
        if link.autopilot is not None:
            link.autopilot.clear()
        self.positions = [link.sim.pos_m]

    def _setpoint(self):
        link, flying = self.link, self.k > self.settle_steps
        if link.autopilot is not None:
            sp = link.autopilot.setpoint() if flying else None
            if sp is None and self.streamed:  # offboard lost: the autopilot brakes and holds
                link.sim.brake_in_place()
            self.streamed = sp is not None
            return sp
        sp = link.latest_setpoint()
        return sp if (flying and sp is not None and sp.goal_id == self.goal_id and sp.mode != "idle") else None

    def step(self, now: float) -> bool:
        """One vehicle step; False once the flight has ended (``outcome`` set)."""
        link, node, sim, k = self.link, self.link.node, self.link.sim, self.k
        hz = int(link.cfg.deploy.setpoint_hz)
        if k == self.settle_steps or (k > self.settle_steps and k % hz == 0):
            node.publish("goal", messages.Goal(node.header("goal"), self.goal_id, tuple(float(g) for g in self.goal)))
            node.publish_bytes("scene", link.scene_json[self.scene_index])
        sp = self._setpoint()
        event = sim.step(sp) if k > self.settle_steps else None
        p = sim.pos_m
        self.path_m += float(np.linalg.norm(p - self.positions[-1]))
        self.positions.append(p)
        if link.autopilot is not None:
            link.autopilot.poll(p, sim.vel_mps, sim.euler_rad, sim.omega_radps)
        else:
            node.publish("odom", messages.Odometry(node.header("odom"), tuple(p), tuple(sim.vel_mps),
                                                   tuple(sim.euler_rad), tuple(sim.omega_radps)))
        if k % self.render_every == 0:
            node.publish("depth", messages.depth_frame(sim.render(), node.next_seq("depth"), time.time_ns()))
        node.tick()
        if k % hz == 0:
            node.mode = f"flight {self.goal_id}"
            node.publish_status()
        self.k = k + 1
        if event is not None:
            self.outcome = event
        elif k - self.settle_steps >= self.max_steps:
            self.outcome = rollout.OUTCOMES[rollout.TIMEOUT]
        return self.outcome is None

    @property
    def time_s(self) -> float:
        """Flight time after settling."""
        return max(0, self.k - self.settle_steps) / self.link.cfg.deploy.setpoint_hz


class HilLink:
    """The HIL vehicle's side of the network: its node, the simulated vehicle and what arrives for it.

    ``autopilot`` (a :class:`~cmrl_ti.deploy.mavlink.MavlinkAutopilot`): the vehicle plays a MAVLink
    autopilot: setpoints come from its offboard stream and the state goes out as ``LOCAL_POSITION_NED`` /
    ``ATTITUDE`` rather than zenoh odometry; depth, goal and reports stay on zenoh.
    """

    def __init__(self, cfg: Config, scenes, *, vehicle: str, wait_for: Sequence[str], autopilot=None,
                 **net: Any) -> None:
        from .vehicle import SimVehicle

        self.cfg, self.autopilot, self.wait_for = cfg, autopilot, tuple(wait_for)
        self.sim = SimVehicle(cfg, scenes)
        self.scene_json = [sc.to_json_text().encode()
                           for sc in (scenes if isinstance(scenes, (list, tuple)) else [scenes])]
        self.node = Node("hil", vehicle, **net)
        self._lock = threading.Lock()
        self._setpoint: messages.Setpoint | None = None
        self._seen: set[str] = set()
        self._latencies: list[float] = []
        self.node.subscribe("setpoint", self._on_setpoint)
        self.node.subscribe("cmd", self._on_cmd)
        for other in self.wait_for:
            self.node.subscribe(f"status/{other}", self._on_status, kind="status")

    def _on_setpoint(self, sp: messages.Setpoint, t_ns: int) -> None:
        with self._lock:
            self._setpoint = sp

    def _on_status(self, st: messages.Status, t_ns: int) -> None:
        with self._lock:
            self._seen.add(st.node)

    def _on_cmd(self, cmd: messages.Command, t_ns: int) -> None:
        with self._lock:
            self._latencies.append((t_ns - cmd.depth_stamp_ns) * 1e-6)

    def latest_setpoint(self) -> messages.Setpoint | None:
        """The newest setpoint received (any flight)."""
        with self._lock:
            return self._setpoint

    def take_latencies(self) -> list[float]:
        """Depth-stamp -> command-arrival latencies (ms) since the last call."""
        with self._lock:
            out, self._latencies = self._latencies, []
        return out

    def wait_for_nodes(self, first_flight: tuple | None, timeout_s: float, stop: threading.Event | None) -> None:
        """Publish status until every ``wait_for`` node has published one (raises ``TimeoutError``)."""
        t0 = time.monotonic()
        if self.autopilot is not None and first_flight is not None:  # the bridge starts once the autopilot has a pose
            self.sim.reset(first_flight[0], first_flight[1], int(first_flight[2]) if len(first_flight) > 2 else 0)
        while True:
            with self._lock:
                missing = set(self.wait_for) - self._seen
            if not missing:
                return
            if (stop is not None and stop.is_set()) or time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"nodes {sorted(missing)} did not come up in {timeout_s:.0f} s")
            self.node.publish_status()
            for _ in range(5):
                if self.autopilot is not None:
                    self.autopilot.poll(self.sim.pos_m, self.sim.vel_mps, self.sim.euler_rad, self.sim.omega_radps)
                time.sleep(0.02)

    def report(self, flight: HilFlight) -> dict[str, Any]:
        """Publish the flight's end and return its report."""
        node, ap = self.node, self.autopilot
        outcome = flight.outcome or "aborted"
        if outcome == rollout.OUTCOMES[rollout.ARRIVE]:  # hold a moment so the other nodes see the end
            time.sleep(0.2)
        node.publish("report", messages.FlightReport(node.header("report"), flight.goal_id, outcome, flight.time_s,
                                                     flight.path_m))
        lat = self.take_latencies()
        return {"flight": flight.goal_id, "scene": flight.scene_index, "outcome": outcome, "time_s": flight.time_s,
                "path_m": flight.path_m, "start_m": list(map(float, flight.start)),
                "goal_m": list(map(float, flight.goal)), "depth_to_command_ms_p50": _percentile(lat, 50),
                "depth_to_command_ms_p99": _percentile(lat, 99), "commands": len(lat),
                "positions_m": np.array(flight.positions).round(3).tolist(),
                **({} if ap is None else {"mavlink_setpoints": ap.setpoints,
                                          "mavlink_commands": [c for c, _ in ap.commands],
                                          "mavlink_mode_requests": len(ap.mode_requests)})}


def run_hil(cfg: Config, scenes, flights: list[tuple], *, vehicle: str = "uav0",
            out_dir: str | Path | None = None, wait_for: Sequence[str] = ("policy", "shaper"),
            wait_timeout_s: float = NODE_WAIT_S, stop: threading.Event | None = None,
            log: Callable[[str], None] = print, autopilot=None, **net: Any) -> list[dict[str, Any]]:
    """Fly ``flights`` with the simulator as the vehicle; returns one report a flight.

    ``scenes`` is a scene or a list of them; each flight is ``(start, goal)`` (first scene) or
    ``(start, goal, scene_index)``. Waits until the ``wait_for`` nodes publish a status, then flies each flight
    as a :class:`HilFlight` at the setpoint rate. ``autopilot``: see :class:`HilLink`.
    """
    link = HilLink(cfg, scenes, vehicle=vehicle, wait_for=wait_for, autopilot=autopilot, **net)
    reports: list[dict[str, Any]] = []
    try:
        link.wait_for_nodes(flights[0] if flights else None, wait_timeout_s, stop)
        for goal_id, flight in enumerate(flights):
            if stop is not None and stop.is_set():
                break
            run = HilFlight(link, goal_id, flight[0], flight[1], int(flight[2]) if len(flight) > 2 else 0)
            link.take_latencies()
            run_loop(cfg.deploy.setpoint_hz, run.step, stop)
            reports.append(link.report(run))
            log(f"hil: flight {goal_id}: {reports[-1]['outcome']} after {run.time_s:.1f} s, {run.path_m:.1f} m flown")
    finally:
        link.node.close()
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
            episodes = [frames[a:b] for a, b in itertools.pairwise(bounds)]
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
            node.heartbeat(time.monotonic())
    except KeyboardInterrupt:
        pass
    finally:
        node.close()
    flush_episodes(final=True)
    return writer.close()
