"""``cmrl bench dashboard``: the dashboard loop's achieved update rate, optionally with a browser on the page."""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
from typing import Any

import numpy as np

from ..config import Config


def bench_dashboard(cfg: Config, policy: str, drones: int = 16, seconds: float = 20.0,
                    browser: bool = False) -> dict[str, Any]:
    """Run the dashboard (simulation + scene and panel updates) for ``seconds`` on a free loopback port and
    report the achieved rate and frame times; ``browser`` keeps a headless Chromium showing the page.

    Raises:
        ValueError: ``browser`` without a Chromium on the PATH.
    """
    from ..dashboard.app import Dashboard, make_settings

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser and chromium is None:
        raise ValueError("--browser needs Debian's chromium on the PATH")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dash = Dashboard(cfg, make_settings("mixed", 0, policy, drones), port=port)
    frame_ms: list[float] = []
    last = [time.perf_counter()]

    def on_frame(d) -> None:
        now = time.perf_counter()
        frame_ms.append(1e3 * (now - last[0]))
        last[0] = now

    proc = None
    if browser:
        def open_page() -> None:
            nonlocal proc
            time.sleep(1.0)
            proc = subprocess.Popen([chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                                     "--enable-unsafe-swiftshader", "--window-size=1280,800",
                                     "--remote-debugging-port=0", f"http://127.0.0.1:{port}/"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        threading.Thread(target=open_page, daemon=True).start()
    try:
        dash.run(duration_s=seconds, on_frame=on_frame)
    finally:
        if proc is not None:
            proc.kill()
    ms = np.array(frame_ms[5:])
    return {"drones": drones, "policy": policy, "seconds": seconds, "browser": bool(browser),
            "target_hz": dash.rate_hz, "achieved_hz": float(1e3 / ms.mean()),
            "frame_ms_p50": float(np.percentile(ms, 50)), "frame_ms_p99": float(np.percentile(ms, 99)),
            "sim_time_s": dash.sim.sim_time_s, "flights": dash.sim.counters.flights}
