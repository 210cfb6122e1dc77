"""``cmrl dashboard --attach VEHICLE``: a deployed vehicle's telemetry instead of a local simulation.

Subscribes (over zenoh, loopback unless endpoints are given) to ``cmrl/<vehicle>/odom``, ``depth``, ``goal``,
``setpoint``, ``scene`` and every node's ``status``, and shows the vehicle's frame, trail, goal, the garage
when the vehicle publishes it (the HIL node does), the latest depth image and the nodes' status lines.
Messages are decoded and validated with the deployment wire format; rejects are counted, never shown.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from cmrl_ti.config import Config


class AttachView:
    """A viser page following one vehicle (see the module docstring)."""

    def __init__(self, cfg: Config, vehicle: str, *, host: str = "127.0.0.1", port: int = 8080,
                 connect: list[str] | None = None, listen: list[str] | None = None, config_file: str | None = None,
                 rate_hz: float = 20.0) -> None:
        import viser

        from cmrl_ti.deploy.transport import Node

        from .app import check_port

        check_port(host, port)
        self.cfg, self.vehicle, self.rate_hz = cfg, vehicle, rate_hz
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        self.node = Node("dashboard", vehicle, listen=listen or [], connect=connect or [], config_file=config_file)
        self.lock = threading.Lock()
        self.latest: dict = {"odom": None, "depth": None, "goal": None, "setpoint": None, "scene": None}
        self.status: dict[str, str] = {}
        self.trail: deque = deque(maxlen=600)
        self._scene_drawn: bytes | None = None
        self._stop = threading.Event()
        for topic in ("odom", "depth", "goal", "setpoint"):
            self.node.subscribe(topic, lambda msg, t, topic=topic: self._set(topic, msg))
        self.node.subscribe_bytes("scene", lambda b, t: self._set("scene", b))
        for name in ("policy", "shaper", "hil"):
            self.node.subscribe(f"status/{name}", self._on_status, kind="status")
        gui = self.server.gui
        self.g_status = gui.add_markdown(f"waiting for `cmrl/{vehicle}/...`")
        self.g_depth = gui.add_image(np.zeros((160, 160, 3), np.uint8), label="depth")

    def _set(self, topic: str, value) -> None:
        with self.lock:
            self.latest[topic] = value

    def _on_status(self, st, t_ns: int) -> None:
        with self.lock:
            rejects = ", ".join(f"{k} {v}" for k, v in sorted(st.rejected.items()) if v) or "none"
            self.status[st.node] = (f"**{st.node}** {st.mode} · {st.rate_hz:.0f} Hz · {st.latency_ms:.1f} ms · "
                                    f"rejected: {rejects} · {st.detail}")

    def _draw(self) -> None:
        import cv2

        from cmrl_ti.deploy.messages import depth_mm_array
        from cmrl_ti.sim.frames import depth_from_mm, euler_to_wxyz
        from cmrl_ti.sim.scene import Scene
        from cmrl_ti.viz import depth_to_rgb

        from .app import add_cylinders, trail_segments

        with self.lock:
            lat = dict(self.latest)
            status = dict(self.status)
        s = self.server.scene
        if lat["scene"] is not None and lat["scene"] != self._scene_drawn:
            import json

            try:
                sc = Scene.from_json_dict(json.loads(lat["scene"]), source="zenoh scene")
            except (ValueError, KeyError, TypeError):
                sc = None
            if sc is not None:
                add_cylinders(s, sc.cylinders_m, sc.room_max_m[2] - sc.room_min_m[2])
            self._scene_drawn = lat["scene"]
        o = lat["odom"]
        if o is not None:
            p = np.array(o.pos_m)
            if not self.trail or np.linalg.norm(p - self.trail[-1][0]) > 0.05:
                self.trail.append((p, float(np.linalg.norm(o.vel_mps))))
            s.add_batched_axes("/vehicle", euler_to_wxyz(np.array([o.euler_rad])), p[None], axes_length=0.6,
                               axes_radius=0.04)
            segs = trail_segments([self.trail])
            if segs is not None:
                s.add_line_segments("/trail", *segs, thickness=0.06)
        if lat["goal"] is not None:
            s.add_point_cloud("/goal", np.array([lat["goal"].pos_m]), colors=(230, 40, 40), point_size=0.45,
                              point_shape="circle")
        if lat["depth"] is not None:
            d = depth_from_mm(depth_mm_array(lat["depth"]))
            self.g_depth.image = cv2.resize(depth_to_rgb(d, self.cfg.camera.max_range_m), (160, 160),
                                            interpolation=cv2.INTER_NEAREST)
        lines = [status[k] for k in sorted(status)] or [f"waiting for `cmrl/{self.vehicle}/status/*`"]
        sp = lat["setpoint"]
        if sp is not None:
            lines.append(f"setpoint mode **{sp.mode}**, thrust {sp.thrust_n:.2f} N")
        self.g_status.content = "  \n".join(lines)

    def run(self, duration_s: float | None = None) -> None:
        """Refresh the page at ``rate_hz`` until Ctrl-C or ``duration_s``."""
        t0 = time.monotonic()
        try:
            while not self._stop.is_set() and (duration_s is None or time.monotonic() - t0 < duration_s):
                with self.server.atomic():
                    self._draw()
                time.sleep(1.0 / self.rate_hz)
        finally:
            self.node.close()
            self.server.stop()
