"""A headless Chromium driven over the DevTools protocol, for the dashboard's browser test.

Real-time polling (not ``--virtual-time-budget``): the page is screenshotted every second until the 3-D
canvas shows something or the deadline passes, so a slow machine only makes the test slower. What the
browser reports about WebGL is kept, so a failure says whether the browser could draw at all.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np

FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--disable-dev-shm-usage",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
         "--window-size=1280,800", "--hide-scrollbars", "--no-first-run", "--no-default-browser-check")

WEBGL_PROBE = ("(() => { const c = document.createElement('canvas'); const g = c.getContext('webgl2') || "
               "c.getContext('webgl'); if (!g) return 'none'; const d = g.getExtension('WEBGL_debug_renderer_info');"
               " return d ? g.getParameter(d.UNMASKED_RENDERER_WEBGL) : 'webgl'; })()")


class Browser:
    """``with Browser(chromium, profile_dir) as b: b.open(url); b.screenshot()`` (an (H, W, 3) uint8 array)."""

    def __init__(self, executable: str, profile_dir: Path) -> None:
        self.profile = Path(profile_dir)
        self.log = self.profile.with_suffix(".log")
        with open(self.log, "wb") as log:  # a file, not a pipe: chromium's chatter must never block it
            self.proc = subprocess.Popen([executable, *FLAGS, "--remote-debugging-port=0",
                                          f"--user-data-dir={self.profile}", "about:blank"],
                                         stdout=subprocess.DEVNULL, stderr=log)
        self._ids = itertools.count(1)
        self.ws = None

    def __enter__(self) -> Browser:
        from websockets.sync.client import connect

        port_file = self.profile / "DevToolsActivePort"
        deadline = time.time() + 60
        while not port_file.exists() or len(port_file.read_text().split()) < 2:
            if self.proc.poll() is not None or time.time() > deadline:
                raise RuntimeError(f"chromium did not start: {self.stderr_tail()}")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=10)
        return self

    def __exit__(self, *exc) -> None:
        if self.ws is not None:
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()

    def call(self, method: str, **params) -> dict:
        """One DevTools command; events that arrive meanwhile are dropped."""
        msg_id = next(self._ids)
        self.ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv(timeout=60))
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def open(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def stderr_tail(self, lines: int = 15) -> str:
        """The last of chromium's log lines, those about the GPU and WebGL first."""
        text = self.log.read_text(errors="replace").splitlines() if self.log.exists() else []
        keep = [ln for ln in text if any(k in ln for k in ("GPU", "gpu", "GL", "WebGL", "angle", "vulkan"))]
        return "\n".join((keep or text)[-lines:])
