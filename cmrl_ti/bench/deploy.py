"""``cmrl bench deploy``: inference time per frame, and depth -> command latency over loopback.

- ``inference``: encoder + LSTM + actor for one frame (batch 1) on one CPU thread, torch and onnxruntime,
  over recorded-looking inputs (random depth and state; the time does not depend on the values).
  ``onnx_paced``: the same onnxruntime step with 100 ms of idle time before each frame, as the policy node
  sees frames at 10 Hz (a CPU that idles between frames is slower to wake than one in a tight loop).
- ``loopback``: a policy node in its own process; this process publishes odometry (100 Hz), a goal and depth
  frames (10 Hz) over zenoh on loopback and receives the commands; latency is the command's arrival time minus
  the stamp of the depth frame it answers (same clock), inference included.
- ``transport_floor``: the same exchange with an echo node in place of the policy node (it decodes each depth
  frame and answers with a zero command, no inference): what zenoh and the two Python processes cost alone.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import torch

from ..config import Config
from .timing import latency_stats


def bench_inference(policy_dir: str, cfg: Config, frames: int = 500, warmup: int = 20,
                    paced_frames: int = 100) -> dict[str, Any]:
    """Per-frame inference time (ms) of the torch and onnxruntime paths on one thread (and onnx at 10 Hz)."""
    from ..agent.loading import load_policy
    from ..agent.onnx import OnnxPolicy

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        h, w = cfg.camera.height_px, cfg.camera.width_px
        depth = torch.rand(frames + warmup, 1, h, w, generator=gen) * cfg.camera.max_range_m
        state = torch.randn(frames + warmup, 1, 14, generator=gen)
        out: dict[str, Any] = {"threads": 1, "frames": frames}
        engines = (("torch", load_policy(policy_dir, cfg)), ("onnx", OnnxPolicy.from_folder(policy_dir, threads=1)))
        for name, pol in engines:
            pol.reset(torch.ones(1, dtype=torch.bool))
            times = []
            for i in range(frames + warmup):
                t0 = time.perf_counter()
                pol(depth[i], state[i])
                if i >= warmup:
                    times.append(1e3 * (time.perf_counter() - t0))
            out[name] = latency_stats(times)
        if paced_frames > 0:
            pol = OnnxPolicy.from_folder(policy_dir, threads=1)
            times = []
            for i in range(paced_frames):
                time.sleep(0.1)
                t0 = time.perf_counter()
                pol(depth[i % len(depth)], state[i % len(state)])
                times.append(1e3 * (time.perf_counter() - t0))
            out["onnx_paced"] = {"rate_hz": 10.0, **latency_stats(times)}
        return out
    finally:
        torch.set_num_threads(before)


LOADS = ("none", "eval", "busy")
"""Competing loads of ``cmrl bench deploy --load``."""


class CompetingLoad:
    """A stated load running beside a measurement (context manager), as on a companion computer that is never
    idle: ``eval`` keeps a ``cmrl eval`` (quick protocol, every core) running, restarted when it ends; ``busy``
    runs one busy-loop process per core. ``description`` goes into the benchmark's JSON.
    """

    def __init__(self, kind: str, policy_dir: str, work_dir) -> None:
        import os

        if kind not in LOADS:
            raise ValueError(f"--load must be one of {', '.join(LOADS)}, got {kind!r}")
        self.kind, self.policy_dir, self.work_dir = kind, policy_dir, work_dir
        self.cores = os.cpu_count() or 1
        self.procs: list[subprocess.Popen] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.description = {"none": "idle (nothing else started by the benchmark)",
                            "eval": f"cmrl eval --protocol quick --policy {policy_dir} on all {self.cores} cores",
                            "busy": f"{self.cores} busy-loop processes (one per core)"}[kind]

    def _eval_forever(self) -> None:
        cmd = [sys.executable, "-m", "cmrl_ti.cli.main", "eval", "--policy", self.policy_dir, "--protocol", "quick",
               "--envs", "mixed", "--plan-cache", "off", "--out", str(self.work_dir)]
        while not self._stop.is_set():
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            self.procs = [proc]
            while proc.poll() is None and not self._stop.wait(0.2):
                pass

    def __enter__(self) -> CompetingLoad:
        if self.kind == "busy":
            self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.cores)]
        elif self.kind == "eval":
            self._thread = threading.Thread(target=self._eval_forever, daemon=True)
            self._thread.start()
            time.sleep(8.0)  # past its start-up (imports, Taichi), into the flying
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._thread is not None:  # first, so it cannot start another eval while the last one is killed
            self._thread.join(10)
        for proc in self.procs:
            proc.kill()
            proc.wait(10)


def _echo_node(vehicle: str, listen: str, connect: str) -> None:
    """The transport floor's far end: every depth frame answered at once with a zero command."""
    from ..deploy import messages as m
    from ..deploy.transport import Node, run_loop

    node = Node("policy", vehicle, listen=[listen], connect=[connect])
    node.subscribe("depth", lambda f, t: node.publish("cmd", m.Command(node.header("cmd"), 0, (0.0, 0.0, 0.0), 0.0,
                                                                       f.header.stamp_ns)))

    def body(now: float) -> bool:
        node.tick()
        node.heartbeat(now)
        return True

    run_loop(100.0, body)


def bench_loopback(policy_dir: str, cfg: Config, frames: int = 200, runtime: str = "torch",
                   config_args: list[str] | None = None, echo: bool = False) -> dict[str, Any]:
    """Depth published -> command received latency (ms) with a policy node process on loopback.

    ``echo``: an echo node (no inference) in place of the policy node: the transport floor.
    """
    import multiprocessing

    from ..deploy import messages as m
    from ..deploy.launch import free_port, stop_process
    from ..deploy.transport import Node, run_loop

    ep = [f"tcp/127.0.0.1:{free_port()}" for _ in range(2)]
    node = Node("bench", "bench0", listen=[ep[0]])
    if echo:  # a fresh interpreter (spawn): zenoh and Taichi must not be forked
        proc = multiprocessing.get_context("spawn").Process(target=_echo_node, args=("bench0", ep[1], ep[0]),
                                                            daemon=True)
        proc.start()
    else:
        proc = subprocess.Popen([sys.executable, "-m", "cmrl_ti.cli.main", "deploy", "policy", "--policy",
                                 policy_dir, "--runtime", runtime, "--vehicle", "bench0", "--listen", ep[1],
                                 "--connect", ep[0], "--threads", "1", *(config_args or [])],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    latencies: list[float] = []
    up = threading.Event()
    node.subscribe("status/policy", lambda st, t: up.set(), kind="status")
    node.subscribe("cmd", lambda c, t: latencies.append((t - c.depth_stamp_ns) * 1e-6))
    rng = np.random.default_rng(0)
    h, w = cfg.camera.height_px, cfg.camera.width_px
    images = [rng.uniform(1.0, cfg.camera.max_range_m, (h, w)) for _ in range(8)]
    try:
        if not up.wait(120):
            raise RuntimeError("the policy node did not start")
        odom = m.Odometry(node.header("odom"), (0.0, 1.0, 3.0), (0.0, 0.5, 0.0), (0.0, 0.0, 1.57), (0.0, 0.0, 0.0))
        k = {"i": 0}

        def body(now: float) -> bool:
            i = k["i"]
            node.publish("odom", m.Odometry(node.header("odom"), odom.pos_m, odom.vel_mps, odom.euler_rad,
                                            odom.omega_radps))
            if i % 100 == 0:
                node.publish("goal", m.Goal(node.header("goal"), 0, (0.0, 29.0, 3.0)))
            if i % 10 == 5:
                node.publish("depth", m.depth_frame(images[(i // 10) % 8], i // 10, time.time_ns()))
            k["i"] = i + 1
            return (i // 10) < frames + 5

        run_loop(100.0, body)
        time.sleep(0.5)
    finally:
        if echo:
            proc.terminate()
            proc.join(10)
        else:
            stop_process(proc)
        node.close()
    if len(latencies) < frames // 2:
        raise RuntimeError(f"only {len(latencies)} commands came back for {frames} frames")
    return {"runtime": "echo" if echo else runtime, "frames_sent": frames + 5, "commands": len(latencies),
            **latency_stats(latencies[5:])}


def bench_hil(policy_dir: str, cfg: Config, out_dir, scenes: int = 20, seed: int = 0,
              config_args: list[str] | None = None) -> dict[str, Any]:
    """Success of the same ``scenes`` nominal layouts (own start and goal) in simulation and in HIL."""
    from pathlib import Path

    from ..agent.loading import load_policy
    from ..deploy.launch import launch
    from ..evaluate.flights import fly
    from ..sim.scene import derive_seed, generate_scene
    from ..sim.scene_batch import pack_scenes
    from ..sim.world import World

    out = Path(out_dir)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    layouts = [generate_scene(cfg.scene.preset, cfg.scene.resolved_radius_m, derive_seed(seed, "hil-bench", i),
                              arena=cfg.arena, body_radius_m=cfg.airframe.body_radius_m) for i in range(scenes)]
    files = []
    for i, sc in enumerate(layouts):
        files.append(out / "scenes" / f"scene-{i:02d}.json")
        sc.save(files[-1])
    world = World(cfg, pack_scenes(layouts), num_envs=scenes)
    rec = fly(world, load_policy(policy_dir, cfg), scene_ids=torch.arange(scenes),
              start_m=torch.tensor([s.start_m for s in layouts], dtype=torch.float32),
              goal_m=torch.tensor([s.goal_m for s in layouts], dtype=torch.float32))
    sim = [o == "arrive" for o in rec.outcome]
    t0 = time.perf_counter()
    reports = launch(policy_dir, [str(f) for f in files], out / "hil", flights=1, config_args=config_args or [],
                     timeout_s=scenes * cfg.episode.max_episode_s + 300)
    hil = [r["outcome"] == "arrive" for r in reports]
    return {"scenes": scenes, "sim_success_rate": float(np.mean(sim)), "hil_success_rate": float(np.mean(hil)),
            "difference": float(np.mean(hil) - np.mean(sim)), "hil_wall_s": time.perf_counter() - t0,
            "sim_outcomes": list(rec.outcome), "hil_outcomes": [r["outcome"] for r in reports],
            "hil_depth_to_command_ms_p99": float(np.max([r["depth_to_command_ms_p99"] for r in reports]))}
