"""``cmrl dashboard``: live rollouts in the browser (viser).

The page shows the garage (room outline, floor grid, every cylinder as one batched mesh), each drone's frame
and its trail coloured by speed, start and goal markers, and the selected drone's camera frustum with its
current depth image. The side panel holds the controls (preset, density radius, seed, policy, number of
drones, play / pause / step / reset, simulation speed), the selected drone's images (raw depth, CA target,
VAE reconstruction, the LSTM's reconstructions of ``t - T`` and ``t``), its action and speed plots and the
flight counters.

Threads: viser serves the page and runs the GUI callbacks on its own threads; callbacks only record what
changed. The simulation and every scene update run in :meth:`Dashboard.run`'s loop on the main thread
(Taichi's), at ``rate_hz`` display updates per second. ``attach`` mode shows a deployed vehicle's telemetry
from zenoh instead of running a simulation (:mod:`cmrl_ti.dashboard.attach`).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cmrl_ti.config import SCENE_PRESETS, Config, scene_preset
from cmrl_ti.sim.frames import euler_to_wxyz
from cmrl_ti.viz import depth_to_rgb

from .live import LiveSim, Settings

PANEL_PX = 160
PANEL_EVERY = 4
"""Display frames between updates of the selected drone's panels (5 Hz at 20 Hz)."""
SPEED_MAX_MPS = 4.0


def check_port(host: str, port: int) -> None:
    """Raise ``ValueError`` naming the host or port when the server could not listen there: a host that does
    not resolve or is not this machine's, or a port that is taken (viser would silently move to the next).
    """
    import errno

    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as exc:
        raise ValueError(f"--host {host}: cannot resolve this name ({exc.strerror})") from None
    with socket.socket(family, kind, proto) as s:
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ValueError(f"port {port} on {host} is busy; pass another --port") from None
            raise ValueError(f"--host {host} --port {port}: cannot listen there ({exc.strerror})") from None


def policy_choices(root: str | Path = "policies") -> list[str]:
    """The reactive baseline plus every folder of ``root`` with a manifest.json."""
    found = sorted(str(p.parent) for p in Path(root).glob("*/manifest.json"))
    return ["baseline/reactive", *found]


_SPEED_LUT: np.ndarray | None = None


def speed_colors(speed: np.ndarray) -> np.ndarray:
    """Speed (m/s) -> RGB uint8 (blue slow, red fast; the evaluation figures' scale, 0-4 m/s)."""
    global _SPEED_LUT
    if _SPEED_LUT is None:  # matplotlib's colormap call is slow per frame: look up a 256-entry table
        import matplotlib

        _SPEED_LUT = (matplotlib.colormaps["turbo"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    idx = (np.clip(np.asarray(speed) / SPEED_MAX_MPS, 0, 1) * 255).astype(np.int64)
    return _SPEED_LUT[idx]


def trail_segments(trails) -> tuple[np.ndarray, np.ndarray] | None:
    """Trails (each a sequence of ``(position (3,), speed)``) -> line segments (S, 2, 3) and their speed colours
    (S, 2, 3) uint8, or None when no trail has two points.
    """
    segs, cols = [], []
    for trail in trails:
        if len(trail) >= 2:
            p = np.array([t[0] for t in trail])
            v = np.array([t[1] for t in trail])
            segs.append(np.stack([p[:-1], p[1:]], 1))
            cols.append(np.repeat(speed_colors(v[1:])[:, None], 2, 1))
    return (np.concatenate(segs), np.concatenate(cols)) if segs else None


def _cylinder_mesh(segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Unit cylinder (radius 1, z from 0 to 1), closed. Returns vertices (V, 3), faces (F, 3)."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], -1)
    verts = np.concatenate([np.c_[ring, np.zeros(segments)], np.c_[ring, np.ones(segments)],
                            [[0, 0, 0], [0, 0, 1]]]).astype(np.float32)
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [[i, j, segments + j], [i, segments + j, segments + i],
                  [2 * segments, j, i], [2 * segments + 1, segments + i, segments + j]]
    return verts, np.array(faces, np.uint32)


def add_cylinders(scene_api, cylinders_m: np.ndarray, height_m: float) -> None:
    """Every ``[x, y, r]`` cylinder (floor to ``height_m``) as one batched mesh at ``/cylinders``."""
    c = np.asarray(cylinders_m).reshape(-1, 3)
    if not len(c):
        scene_api.remove_by_name("/cylinders")
        return
    verts, faces = _cylinder_mesh()
    scene_api.add_batched_meshes_simple(
        "/cylinders", verts, faces, batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(c), 1)),
        batched_positions=np.c_[c[:, :2], np.zeros(len(c))],
        batched_scales=np.c_[c[:, 2], c[:, 2], np.full(len(c), height_m)], batched_colors=(170, 150, 120))


def _panel(depth_m: np.ndarray | None, max_range_m: float) -> np.ndarray:
    """A depth image as an (H, W, 3) uint8 panel of ``PANEL_PX`` rows (grey where there is none)."""
    import cv2

    if depth_m is None:
        return np.full((PANEL_PX, PANEL_PX, 3), 40, np.uint8)
    rgb = depth_to_rgb(depth_m, max_range_m)
    return cv2.resize(rgb, (PANEL_PX, PANEL_PX), interpolation=cv2.INTER_NEAREST)


class Dashboard:
    """The viser server, its GUI and the loop that keeps the page in step with the simulation.

    Args:
        cfg: Configuration (camera, dynamics, arena).
        settings: Initial preset, radius, seed, policy and number of drones.
        host, port: Where to serve (the port must be free: a busy port is an error).
        policies: Choices of the policy control (default: ``policy_choices()``).
        rate_hz: Display updates per second.
    """

    def __init__(self, cfg: Config, settings: Settings, *, host: str = "127.0.0.1", port: int = 8080,
                 policies: list[str] | None = None, rate_hz: float = 20.0) -> None:
        import viser

        check_port(host, port)
        self.cfg, self.rate_hz = cfg, rate_hz
        self.sim = LiveSim(cfg, settings)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.host, self.port = host, self.server.get_port()
        self.server.scene.set_up_direction("+z")
        lo, hi = np.array(cfg.arena.room_min_m), np.array(cfg.arena.room_max_m)
        self.server.initial_camera.position = (float(hi[0]) + 8.0, float(lo[1]) - 8.0, 18.0)
        self.server.initial_camera.look_at = (0.0, float(lo[1] + hi[1]) / 2, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.playing, self.speed = True, 1.0
        self._pending: dict[str, object] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.frames = 0
        self.scene_version = 0
        self._ends: np.ndarray | None = None
        self._drawn_step = -1
        self.policies = policies or policy_choices()
        if settings.policy not in self.policies:
            self.policies = [settings.policy, *self.policies]
        self._build_gui(settings)
        self._draw_scene()

    # ------------------------------------------------------------------------------------------------------------------
    # GUI (callbacks run on viser's threads: they only record requests)
    # ------------------------------------------------------------------------------------------------------------------
    def _request(self, key: str, value: object = True) -> None:
        with self._lock:
            self._pending[key] = value

    def _build_gui(self, s: Settings) -> None:
        gui = self.server.gui
        with gui.add_folder("Scene"):
            self.g_preset = gui.add_dropdown("preset", tuple(SCENE_PRESETS), initial_value=s.preset)
            radius = s.radius_m if s.radius_m is not None else scene_preset(s.preset).default_radius_m
            self.g_radius = gui.add_slider("density radius (m)", 1.0, 10.0, 0.5, float(radius))
            self.g_seed = gui.add_number("seed", s.seed, min=0, step=1)
            self.g_policy = gui.add_dropdown("policy", tuple(self.policies), initial_value=s.policy)
            self.g_drones = gui.add_slider("drones", 1, 64, 1, s.drones)
            self.g_apply = gui.add_button("apply (regenerate)")
        with gui.add_folder("Run"):
            self.g_play = gui.add_button_group("", ("play", "pause", "step", "reset"))
            self.g_speed = gui.add_slider("simulation speed (x real time)", 0.25, 8.0, 0.25, 1.0)
            self.g_select = gui.add_slider("selected drone", 0, max(0, s.drones - 1), 1, 0)
            self.g_counts = gui.add_markdown("")
        with gui.add_folder("Selected drone"):
            blank = np.zeros((PANEL_PX, PANEL_PX, 3), np.uint8)
            self.g_img = {k: gui.add_image(blank, label=k) for k in
                          ("raw depth", "CA target", "VAE reconstruction", "LSTM t - T", "LSTM t")}
            self.g_notes = gui.add_markdown("")
            x = np.arange(2, dtype=np.float64)
            import viser.uplot as up

            self.g_actions = gui.add_uplot((x, *(np.zeros(2) for _ in range(4))),
                                           (up.Series(label="step"), *(up.Series(label=n, stroke=c, width=1) for n, c in
                                            zip(("a_x", "a_y", "a_z", "yaw rate"),
                                                ("red", "green", "blue", "orange")))),
                                           title="action [-1, 1]", aspect=2.0)
            self.g_speed_plot = gui.add_uplot((x, np.zeros(2)), (up.Series(label="step"),
                                                                 up.Series(label="speed m/s", stroke="black", width=1)),
                                              title="speed (m/s)", aspect=2.0)
        self.g_preset.on_update(lambda _: self._request("regenerate"))
        self.g_apply.on_click(lambda _: self._request("regenerate"))
        self.g_play.on_click(lambda e: self._request(e.target.value))
        self.g_speed.on_update(lambda e: setattr(self, "speed", float(self.g_speed.value)))
        self.g_select.on_update(lambda e: self._request("select", int(self.g_select.value)))

    def _settings_from_gui(self) -> Settings:
        preset = str(self.g_preset.value)
        radius = float(self.g_radius.value)
        if preset != self.sim.settings.preset:  # a new preset starts at its own default radius
            radius = scene_preset(preset).default_radius_m
            self.g_radius.value = radius
        return Settings(preset=preset, radius_m=radius, seed=int(self.g_seed.value), policy=str(self.g_policy.value),
                        drones=int(self.g_drones.value))

    # ------------------------------------------------------------------------------------------------------------------
    # 3-D scene
    # ------------------------------------------------------------------------------------------------------------------
    def _draw_scene(self) -> None:
        sc, s = self.sim.scene, self.server.scene
        lo, hi = np.array(sc.room_min_m), np.array(sc.room_max_m)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        s.add_line_segments("/room", corners[np.array(edges)], (120, 120, 120), thickness=0.05)
        s.add_grid("/floor", width=hi[0] - lo[0], height=hi[1] - lo[1], position=((lo[0] + hi[0]) / 2,
                   (lo[1] + hi[1]) / 2, 0.0), cell_size=1.0)
        add_cylinders(s, sc.cylinders_m, hi[2] - lo[2])
        self.scene_version += 1
        self._draw_drones(full=True)

    def _draw_drones(self, full: bool = False) -> None:
        st, s, sim = self.sim.state(), self.server.scene, self.sim
        n = len(st["pos"])
        wxyz = euler_to_wxyz(st["euler"])
        s.add_batched_axes("/drones", batched_wxyzs=wxyz, batched_positions=st["pos"], axes_length=0.6,
                           axes_radius=0.04)
        ends = np.concatenate([st["start"], st["goal"]])
        if full or self._ends is None or not np.array_equal(ends, self._ends):  # they change only on restarts
            s.add_point_cloud("/starts", st["start"], colors=(40, 200, 40), point_size=0.3, point_shape="circle")
            s.add_point_cloud("/goals", st["goal"], colors=(230, 40, 40), point_size=0.3, point_shape="circle")
            self._ends = ends
        segs = trail_segments(sim.trails)
        if segs is not None:
            s.add_line_segments("/trails", *segs, thickness=0.06)
        sel = min(sim.selected, n - 1)
        cam = self.cfg.camera
        self.frustum = s.add_camera_frustum(
            "/camera", fov=math.radians(cam.hfov_deg), aspect=cam.width_px / cam.height_px, scale=1.0,
            image=_panel(sim._depth[sel].cpu().numpy(), cam.max_range_m), format="jpeg",
            wxyz=self._camera_wxyz(st["euler"][sel]), position=st["pos"][sel])

    @staticmethod
    def _camera_wxyz(euler: np.ndarray) -> np.ndarray:
        """Body (x forward, y left, z up) to viser's camera convention (z forward, y down)."""
        from scipy.spatial.transform import Rotation

        body = Rotation.from_euler("ZYX", euler[::-1])
        cam_in_body = Rotation.from_matrix(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float))
        q = (body * cam_in_body).as_quat()
        return np.array([q[3], q[0], q[1], q[2]])

    def _update_panels(self) -> None:
        sim, r = self.sim, self.cfg.camera.max_range_m
        p = sim.panels()
        for key, img in zip(self.g_img, (p.raw_m, p.ca_m, p.vae_m, p.past_m, p.now_m)):
            self.g_img[key].image = _panel(img, r)
        self.g_notes.content = " ".join(f"*{n}*" for n in p.notes)
        if len(sim.actions) >= 2:
            a = np.array(sim.actions)
            x = np.arange(len(a), dtype=np.float64)
            self.g_actions.data = (x, *(a[:, i].astype(np.float64) for i in range(4)))
            self.g_speed_plot.data = (x, np.array(sim.speeds, np.float64))
        c = sim.counters
        rate = c.arrive / c.flights if c.flights else 0.0
        self.g_counts.content = (f"**flights** {c.flights} · **success** {c.arrive} ({rate:.0%}) · **collisions** "
                                 f"{c.collision} · **timeouts** {c.timeout} · exceed {c.exceed} · diverged "
                                 f"{c.diverged}  \n"
                                 f"sim time {sim.sim_time_s:.1f} s · {self.measured_hz:.0f} Hz display")

    # ------------------------------------------------------------------------------------------------------------------
    # Main loop (main thread)
    # ------------------------------------------------------------------------------------------------------------------
    def _apply_requests(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        if "regenerate" in pending or "reset" in pending:
            settings = self._settings_from_gui()
            self.sim.build(settings)
            self.g_select.max = max(1, settings.drones - 1)
            self._draw_scene()
        if "play" in pending:
            self.playing = True
        if "pause" in pending:
            self.playing = False
        if "step" in pending:
            self.playing = False
            self.sim.step()
        if "select" in pending:
            self.sim.selected = min(int(pending["select"]), self.sim.settings.drones - 1)

    def run(self, duration_s: float | None = None, on_frame=None) -> None:
        """Serve until Ctrl-C (or ``duration_s``): ``rate_hz`` display updates, the simulation paced to
        ``speed`` x real time.
        """
        period = 1.0 / self.rate_hz
        debt = 0.0
        t0 = last = next_t = time.monotonic()
        ticks: list[float] = []
        self.measured_hz = 0.0
        try:
            while not self._stop.is_set() and (duration_s is None or time.monotonic() - t0 < duration_s):
                now = time.monotonic()
                self._apply_requests()
                if self.playing:
                    debt = min(debt + (now - last) * self.speed, 1.0)
                    dt = self.cfg.dynamics.dt_s
                    while debt >= dt:
                        self.sim.step()
                        debt -= dt
                last = now
                with self.server.atomic():
                    if self.sim.total_steps != self._drawn_step:  # nothing moved: nothing to resend
                        self._draw_drones()
                        self._drawn_step = self.sim.total_steps
                    if self.frames % PANEL_EVERY == 0:
                        self._update_panels()
                self.frames += 1
                ticks.append(now)
                ticks = [t for t in ticks if t > now - 1.0]
                self.measured_hz = float(len(ticks))
                if on_frame is not None:
                    on_frame(self)
                # Deadline schedule: a slow frame (a simulation step plus the panels) is made up by the next
                # ones instead of lowering the rate; more than 5 frames behind, it starts over from now.
                next_t = max(next_t + period, time.monotonic() - 5 * period)
                time.sleep(max(0.0, next_t - time.monotonic()))
        finally:
            self.server.stop()

    def stop(self) -> None:
        """Ask the main loop to end."""
        self._stop.set()


def make_settings(preset: str, seed: int, policy: str, drones: int, radius_m: float | None = None) -> Settings:
    """Validated :class:`Settings` (drones 1-64, known preset)."""
    if not 1 <= drones <= 64:
        raise ValueError(f"--drones must be in 1..64, got {drones}")
    scene_preset(preset)
    return replace(Settings(), preset=preset, seed=seed, policy=policy, drones=drones, radius_m=radius_m)
