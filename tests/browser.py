"""A headless Chromium driven by Playwright, for the dashboard's browser test.

Playwright drives Debian's own Chromium (``executable_path``), so nothing is downloaded: ``playwright install`` is
never needed. Real-time polling (no virtual time): the page is screenshotted every second until the 3-D canvas
shows something or the deadline passes, so a slow machine only makes the test slower. What the browser reports
about WebGL, and its console, are kept, so a failure says whether the browser could draw at all.
"""

from __future__ import annotations

import io

import numpy as np

FLAGS = ("--no-sandbox", "--disable-gpu-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--hide-scrollbars", "--no-first-run",
         "--no-default-browser-check")

WEBGL_PROBE = ("(() => { const c = document.createElement('canvas'); const g = c.getContext('webgl2') || "
               "c.getContext('webgl'); if (!g) return 'none'; const d = g.getExtension('WEBGL_debug_renderer_info');"
               " return d ? g.getParameter(d.UNMASKED_RENDERER_WEBGL) : 'webgl'; })()")


class Browser:
    """``with Browser(chromium) as b: b.open(url); b.screenshot()`` (an (H, W, 3) uint8 array).

    Every call must come from the thread that entered the context (Playwright's sync API). Chromium runs in its
    new headless mode (``--headless=new``, as a desktop browser renders), not Playwright's default.
    """

    def __init__(self, executable: str) -> None:
        self.executable = executable
        self.console: list[str] = []
        self._pw = self._browser = self._context = self.page = None

    def __enter__(self) -> Browser:
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        self._browser = self._pw.chromium.launch(executable_path=self.executable, headless=False,
                                                args=["--headless=new", *FLAGS])
        self._context = self._browser.new_context(viewport={"width": 1280, "height": 800})
        self.page = self._context.new_page()
        self.page.on("console", lambda msg: self.console.append(f"{msg.type}: {msg.text}"))
        return self

    def __exit__(self, *exc) -> None:
        if self._browser is not None:
            self._browser.close()
        if self._pw is not None:
            self._pw.stop()

    def open(self, url: str) -> None:
        """Navigate to ``url`` (returns once the page has committed; the page keeps loading)."""
        self.page.goto(url, wait_until="commit", timeout=60_000)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page."""
        return self.page.evaluate(expression)

    def screenshot(self) -> np.ndarray:
        """The viewport as an (H, W, 3) uint8 array."""
        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(self.page.screenshot())).convert("RGB"))

    def stderr_tail(self, lines: int = 15) -> str:
        """The last of the page's console messages, those about the GPU and WebGL first."""
        keep = [ln for ln in self.console if any(k in ln for k in ("GPU", "gpu", "GL", "WebGL", "angle"))]
        return "\n".join((keep or self.console)[-lines:])
