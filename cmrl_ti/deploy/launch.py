"""``cmrl deploy run``: the policy node, the shaper and the HIL vehicle as three processes on loopback.

The vehicle listens on a free loopback port; the other two connect to it. The launcher waits for the vehicle
to finish its flights, then stops the other nodes (SIGINT, then SIGKILL after a grace period). Ctrl-C stops
everything. Each node's output goes to ``<out>/<node>.log``; the vehicle's flight reports to
``<out>/flights.json``.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


NODE_WAIT_S = 180.0
"""How long a node waits for the ones it needs to come up. A node's start-up (torch, taichi, onnxruntime
imports) takes seconds on an idle laptop but over a minute on two cores busy with training; waiting longer
costs nothing when all is well."""


def _wait_port(port: int, timeout_s: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


def stop_process(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGINT, then SIGKILL if it has not exited within ``grace_s``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def launch(policy: str, scene: str | Sequence[str], out_dir: str | Path, *, flights: int = 1, vehicle: str = "uav0",
           config_args: Sequence[str] = (), runtime: str = "onnx", timeout_s: float = 900.0,
           link: str = "zenoh") -> list[dict[str, Any]]:
    """Run the three nodes (four with ``link="mavlink"``: the vehicle then plays a MAVLink autopilot and a
    ``deploy mavlink`` node bridges setpoints and odometry); returns the vehicle's flight reports.
    """
    if link not in ("zenoh", "mavlink"):
        raise ValueError(f"--link must be zenoh or mavlink, got {link!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenes = [scene] if isinstance(scene, (str, Path)) else list(scene)
    scene_args = [a for s in scenes for a in ("--scene", str(s))]
    # A full mesh on loopback: every node listens on its own port and connects to the ones started before
    # it (zenoh peers do not route for each other).
    order = ("hil", "shaper", "mavlink", "policy") if link == "mavlink" else ("hil", "shaper", "policy")
    ports = {name: free_port() for name in order}
    ep = {name: f"tcp/127.0.0.1:{p}" for name, p in ports.items()}
    port = ports["hil"]
    base = [sys.executable, "-m", "cmrl_ti.cli.main", "deploy"]
    common = ["--vehicle", vehicle, *config_args]
    mav_port = free_port()
    connect = lambda name: [a for other in order[:order.index(name)] for a in ("--connect", ep[other])]
    specs = {
        "hil": [*base, "hil", *scene_args, "--flights", str(flights), "--out", str(out), "--listen", ep["hil"],
                *(["--mavlink", f"udpin:127.0.0.1:{mav_port}"] if link == "mavlink" else []), *common],
        "shaper": [*base, "shaper", "--listen", ep["shaper"], *connect("shaper"), *common],
        "policy": [*base, "policy", "--policy", policy, "--runtime", runtime, "--listen", ep["policy"],
                   *connect("policy"), *common],
    }
    if link == "mavlink":
        specs["mavlink"] = [*base, "mavlink", "--mavlink", f"udpout:127.0.0.1:{mav_port}", "--listen", ep["mavlink"],
                            *connect("mavlink"), *common]
    specs = {name: specs[name] for name in order}
    procs: dict[str, subprocess.Popen] = {}
    logs = {name: open(out / f"{name}.log", "w") for name in specs}
    try:
        procs["hil"] = subprocess.Popen(specs["hil"], stdout=logs["hil"], stderr=subprocess.STDOUT)
        if not _wait_port(port, NODE_WAIT_S):
            raise RuntimeError(f"the vehicle node did not open {ep['hil']}; see {out / 'hil.log'}")
        for name in order[1:]:
            procs[name] = subprocess.Popen(specs[name], stdout=logs[name], stderr=subprocess.STDOUT)
            if name != "policy" and not _wait_port(ports[name], NODE_WAIT_S):
                raise RuntimeError(f"the {name} node did not open {ep[name]}; see {out / (name + '.log')}")
        t0 = time.monotonic()
        while procs["hil"].poll() is None:
            for name in order[1:]:
                if procs[name].poll() is not None:
                    raise RuntimeError(f"the {name} node exited with status {procs[name].returncode}; "
                                       f"see {out / (name + '.log')}")
            if time.monotonic() - t0 > timeout_s:
                raise TimeoutError(f"the flights did not finish in {timeout_s:.0f} s")
            time.sleep(0.2)
        if procs["hil"].returncode != 0:
            raise RuntimeError(f"the vehicle node failed (status {procs['hil'].returncode}); see {out / 'hil.log'}")
    finally:
        for p in procs.values():
            stop_process(p)
        for f in logs.values():
            f.close()
    return json.loads((out / "flights.json").read_text())
