"""deploy/nodes.py with real processes on loopback: a HIL flight, the policy process killed mid-flight, the latency
bench, and record -> finetune."""

from __future__ import annotations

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

from cmrl_ti.config import Config
from cmrl_ti.deploy import messages as m

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "cmrl"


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
        time.sleep(8.0)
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
    # watchdog 0.3 s + braking (< 1.5 s from the 4 m/s speed limit) + the tracking controller settling (~1 s time
    # constant), with room for a loaded machine: the last 2 s of the 8 s after the kill
    after = [(t, o) for t, o in odom if t > seen["killed"] + 6.0]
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
        pub = Node("cam", "uav0", connect=[ep])
        try:
            up = threading.Event()
            pub.subscribe("status/record", lambda st, t: up.set(), kind="status")
            if not up.wait(60):  # publish only once the recorder is connected (its status reached us)
                return
            time.sleep(0.3)
            rng = np.random.default_rng(0)
            for goal_id in (0, 1):
                pub.publish("goal", m.Goal(pub.header("goal"), goal_id, (0.0, 29.0, 3.0)))
                # Topics arrive on separate subscriber callbacks, unordered between them: a frame sent right
                # behind the goal can be tagged with the previous goal (a 1-frame extra episode). A vehicle
                # sends its goal well before the flight's frames; so does this one.
                time.sleep(0.2)
                for k in range(25):
                    pub.publish("odom", m.Odometry(pub.header("odom"), (0.0, 1.0 + 0.1 * k, 3.0), (0.0, 1.0, 0.0),
                                                   (0.0, 0.0, math.pi / 2), (0.0, 0.0, 0.0)))
                    mm = rng.integers(500, 9000, (480, 640)).astype(np.uint16)
                    mm[rng.random((480, 640)) < 0.05] = 0
                    pub.publish("depth", m.DepthFrame(pub.header("depth"), 640, 480, mm.tobytes()))
                    time.sleep(0.03)
                time.sleep(1.2)  # a gap between flights
            time.sleep(1.0)
        finally:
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
    assert ft["calibration"] == read_manifest(SHIPPED)["calibration"]  # the folded gain is still on record
    assert (tmp_path / "cmrl-ft" / "actor.pt").read_bytes() == (SHIPPED / "actor.pt").read_bytes()  # actor frozen
    assert (tmp_path / "cmrl-ft" / "encoder" / "encoder.pt").read_bytes() != (SHIPPED / "encoder" / "encoder.pt").read_bytes()
    pol = load_policy(str(tmp_path / "cmrl-ft"), cfg)
    assert pol(torch.full((1, 64, 64), 5.0), torch.zeros(1, 14)).shape == (1, 4)
