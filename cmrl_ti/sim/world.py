"""The batched world: owns the state tensors and the scene pool, orders the kernels. No reward, no policy.

Per control step: ``step(cmd)`` runs the dynamics kernel (integration, swept collisions, flight region,
arrival) and returns the event of each environment; ``render()`` draws depth from the new camera poses;
``reset(env_ids)`` puts environments back at a start, in a scene drawn from the pool. All tensors live on
the runtime's device; kernels read and write them in place.
"""

from __future__ import annotations

import torch

from ..config import Config
from . import dynamics
from .endpoints import surface_gap_m_torch
from .frames import rotation_matrices
from .render import DepthRenderer
from .scene_batch import SceneBatch


class World:
    """N quadrotors in N garages drawn from a scene pool.

    Args:
        cfg: Configuration (camera, airframe, dynamics, episode, arena).
        scenes: The scene pool (see :func:`cmrl_ti.sim.scene_batch.pack_scenes`).
        num_envs: Number of environments N (default ``cfg.num_envs``).
        device: Torch device (must match the Taichi arch).
        seed: Seed of the world's generator (scene draws, endpoints, lag randomisation, noise).
    """

    def __init__(self, cfg: Config, scenes: SceneBatch, *, num_envs: int | None = None,
                 device: torch.device | str = "cpu", seed: int | None = None) -> None:
        self.cfg = cfg
        self.scenes = scenes
        self.num_envs = n = int(num_envs or cfg.num_envs)
        self.device = torch.device(device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(cfg.seed if seed is None else seed)
        f32 = dict(dtype=torch.float32, device=self.device)
        self.pos_w = torch.zeros((n, 3), **f32)
        """Body (and camera) position, world frame. Shape: (N, 3), m."""
        self.vel_w = torch.zeros((n, 3), **f32)
        """Velocity, world frame. Shape: (N, 3), m/s."""
        self.acc_w = torch.zeros((n, 3), **f32)
        """Actual (lagged) acceleration, world frame. Shape: (N, 3), m/s^2."""
        self.euler_rad = torch.zeros((n, 3), **f32)
        """``[roll, pitch, yaw]`` of body-to-world (camera pose). Shape: (N, 3), rad."""
        self.omega_b = torch.zeros((n, 3), **f32)
        """Body angular velocity. Shape: (N, 3), rad/s."""
        self.lag_s = torch.full((n,), cfg.dynamics.lag_time_constant_range_s[0], **f32)
        """Acceleration lag time constant of each episode. Shape: (N,), s."""
        self.start_w = torch.zeros((n, 3), **f32)
        """Start of the current episode. Shape: (N, 3), m."""
        self.goal_w = torch.zeros((n, 3), **f32)
        """Goal of the current episode. Shape: (N, 3), m."""
        self.path_m = torch.zeros((n,), **f32)
        """Distance flown this episode. Shape: (N,), m."""
        self.env_scene = torch.zeros((n,), dtype=torch.int32, device=self.device)
        """Pool index of each environment's scene. Shape: (N,)."""
        self.event = torch.zeros((n,), dtype=torch.int32, device=self.device)
        """Event of the last step (``dynamics.EVENT_*``). Shape: (N,)."""
        self._cmd = torch.zeros((n, 4), **f32)
        self._traj = torch.zeros((n, cfg.dynamics.substeps + 1, 10), **f32)
        self.renderer = DepthRenderer(cfg.camera, n, self.device)
        self._action_scale = torch.tensor(cfg.dynamics.action_scale, **f32)

    # ------------------------------------------------------------------------------------------------------------------
    def reset(self, env_ids: torch.Tensor | None = None, scene_ids: torch.Tensor | None = None, *,
              start_m: torch.Tensor | None = None, goal_m: torch.Tensor | None = None) -> None:
        """Start new episodes for ``env_ids`` (all when None) in scenes ``scene_ids`` (random from the pool when
        None): at rest at the start, facing the goal, with a fresh lag time constant.

        Args:
            env_ids: Environments to reset. Shape: (M,).
            scene_ids: Pool index per reset environment. Shape: (M,).
            start_m, goal_m: Explicit endpoints, shape (M, 3) each (evaluation); otherwise fresh random ones
                (``scene.randomize_endpoints``) or each scene's own.
        """
        if env_ids is None:
            env_ids = torch.arange(self.num_envs, device=self.device)
        env_ids = env_ids.to(self.device, torch.long)
        m = int(env_ids.numel())
        if m == 0:
            return
        if scene_ids is None:
            scene_ids = torch.randint(0, self.scenes.size, (m,), generator=self.generator, device=self.device)
        scene_ids = scene_ids.to(self.device, torch.long)
        if int(scene_ids.min()) < 0 or int(scene_ids.max()) >= self.scenes.size:
            raise ValueError(f"scene_ids must lie in [0, {self.scenes.size}), got {scene_ids.tolist()}")
        self.env_scene[env_ids] = scene_ids.to(torch.int32)
        if (start_m is None) != (goal_m is None):
            raise ValueError("give both start_m and goal_m, or neither")
        if start_m is not None:
            start = start_m.to(self.device, torch.float32).reshape(m, 3)
            goal = goal_m.to(self.device, torch.float32).reshape(m, 3)
        elif self.cfg.scene.randomize_endpoints:
            start, goal = self._sample_endpoints(scene_ids)
        else:
            start, goal = self.scenes.start_m[scene_ids], self.scenes.goal_m[scene_ids]
        self.start_w[env_ids] = start
        self.goal_w[env_ids] = goal
        self.pos_w[env_ids] = start
        self.vel_w[env_ids] = 0.0
        self.acc_w[env_ids] = 0.0
        self.omega_b[env_ids] = 0.0
        self.path_m[env_ids] = 0.0
        to_goal = goal - start
        self.euler_rad[env_ids] = 0.0
        self.euler_rad[env_ids, 2] = torch.atan2(to_goal[:, 1], to_goal[:, 0])
        lo, hi = self.cfg.dynamics.lag_time_constant_range_s
        u = torch.rand((m,), generator=self.generator, device=self.device)
        self.lag_s[env_ids] = lo + (hi - lo) * u

    def _sample_endpoints(self, scene_ids: torch.Tensor, candidates: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
        start, goal = self.sample_endpoints(scene_ids, candidates)
        if self.cfg.scene.stall_start.fraction > 0:
            stall = torch.rand((len(scene_ids),), generator=self.generator, device=self.device)
            ids = torch.nonzero(stall < self.cfg.scene.stall_start.fraction).squeeze(1)
            if ids.numel():
                start[ids] = self.stalled_starts(scene_ids[ids], goal[ids], start[ids])
        return start, goal

    def stalled_starts(self, scene_ids: torch.Tensor, goal_m: torch.Tensor, fallback_m: torch.Tensor,
                       candidates: int = 32) -> torch.Tensor:
        """Starts at a standoff in front of a cylinder, on the far side of it from the goal
        (``scene.stall_start``): the first of ``candidates`` random cylinders per environment whose surface
        lies ``goal_range_m`` from the goal and whose start point keeps the lower standoff from every cylinder
        and one metre from the walls; ``fallback_m`` where none does.

        Shapes: scene_ids (M,), goal_m (M, 3), fallback_m (M, 3) -> (M, 3), m.
        """
        st = self.cfg.scene.stall_start
        m = len(scene_ids)
        cyl = self.scenes.cylinders_m[scene_ids]                                   # (M, K, 3)
        counts = self.scenes.counts[scene_ids].to(torch.long)                      # (M,)
        if cyl.shape[1] == 0 or m == 0:
            return fallback_m
        valid = torch.arange(cyl.shape[1], device=self.device)[None] < counts[:, None]
        u = torch.rand((m, candidates, 2), generator=self.generator, device=self.device)
        pick = (u[..., 0] * counts[:, None]).to(torch.long).clamp(max=cyl.shape[1] - 1)   # (M, C)
        c = torch.gather(cyl, 1, pick[..., None].expand(-1, -1, 3))                # (M, C, 3)
        away = c[..., :2] - goal_m[:, None, :2]                                    # goal -> cylinder centre
        centre_m = away.norm(dim=-1).clamp_min(1e-6)
        goal_gap_m = centre_m - c[..., 2]
        lo, hi = st.standoff_range_m
        standoff_m = lo + (hi - lo) * u[..., 1]
        xy = c[..., :2] + away / centre_m[..., None] * (c[..., 2] + standoff_m)[..., None]
        pts = torch.cat([xy, fallback_m[:, None, 2:].expand(-1, candidates, -1)], dim=-1)   # (M, C, 3)
        room_lo = torch.tensor(self.cfg.arena.room_min_m[:2], device=self.device) + 1.0
        room_hi = torch.tensor(self.cfg.arena.room_max_m[:2], device=self.device) - 1.0
        ok = ((counts[:, None] > 0) & (goal_gap_m >= st.goal_range_m[0]) & (goal_gap_m <= st.goal_range_m[1])
              & (xy >= room_lo).all(-1) & (xy <= room_hi).all(-1)
              & (surface_gap_m_torch(pts, cyl, valid).min(-1).values >= lo - 1e-4))
        first = torch.argmax(ok.to(torch.int8), dim=1)
        chosen = pts[torch.arange(m, device=self.device), first]
        return torch.where(ok.any(1, keepdim=True), chosen, fallback_m)

    def sample_endpoints(self, scene_ids: torch.Tensor, candidates: int = 16,
                         x_band_m: tuple[float, float] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Uniform starts and goals in their areas, the first of ``candidates`` draws that keeps the clearance
        to every cylinder of the scene (falls back to the scene's own endpoint when none does).

        ``x_band_m = (lo, hi)``: start and goal instead both get ``|x|`` in ``[lo, hi]`` on one side of the room
        (drawn per environment), a flight along a side wall. Shapes: (M, 3) each.
        """
        arena = self.cfg.arena
        cyl = self.scenes.cylinders_m[scene_ids]                                   # (M, K, 3)
        valid = torch.arange(cyl.shape[1], device=self.device)[None] < self.scenes.counts[scene_ids, None]
        if x_band_m is not None:  # one side of the room per environment, shared by its start and goal
            side = torch.where(torch.rand((len(scene_ids), 1), generator=self.generator, device=self.device) < 0.5,
                               -1.0, 1.0)
        out = []
        for lo, hi, fallback in ((arena.start_min_m, arena.start_max_m, self.scenes.start_m),
                                 (arena.goal_min_m, arena.goal_max_m, self.scenes.goal_m)):
            lo_t = torch.tensor(lo, device=self.device)
            hi_t = torch.tensor(hi, device=self.device)
            u = torch.rand((len(scene_ids), candidates, 3), generator=self.generator, device=self.device)
            pts = lo_t + (hi_t - lo_t) * u                                          # (M, C, 3)
            if x_band_m is not None:
                band = x_band_m[0] + (x_band_m[1] - x_band_m[0]) * u[..., 0]
                pts = torch.cat([(side * band)[..., None], pts[..., 1:]], dim=-1)
            if cyl.shape[1]:
                ok = surface_gap_m_torch(pts, cyl, valid).min(-1).values >= arena.endpoint_clearance_m  # (M, C)
            else:
                ok = torch.ones(pts.shape[:2], dtype=torch.bool, device=self.device)
            first = torch.argmax(ok.to(torch.int8), dim=1)
            chosen = pts[torch.arange(len(scene_ids), device=self.device), first]
            out.append(torch.where(ok.any(1, keepdim=True), chosen, fallback[scene_ids]))
        return out[0], out[1]

    def subset(self, env_ids: torch.Tensor) -> World:
        """A new world holding copies of the state of ``env_ids`` (same scene pool and generator state).

        Evaluation uses it to stop stepping environments whose flight has ended.
        """
        env_ids = env_ids.to(self.device, torch.long)
        sub = World(self.cfg, self.scenes, num_envs=int(env_ids.numel()), device=self.device)
        sub.generator.set_state(self.generator.get_state())
        for name in ("pos_w", "vel_w", "acc_w", "euler_rad", "omega_b", "lag_s", "start_w", "goal_w", "path_m",
                     "env_scene", "event"):
            getattr(sub, name).copy_(getattr(self, name)[env_ids])
        return sub

    # ------------------------------------------------------------------------------------------------------------------
    def scale_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Clip actions to [-1, 1] and scale to ``[a_x, a_y, a_z]`` m/s^2 (yaw frame) and yaw rate rad/s.

        Shape: (N, 4) -> (N, 4). Non-finite entries become 0 (hover) so they never reach the integrator.
        """
        if actions.shape != (self.num_envs, 4):
            raise ValueError(f"actions must have shape ({self.num_envs}, 4), got {tuple(actions.shape)}")
        a = torch.nan_to_num(actions.to(self.device, torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
        return a.clamp(-1.0, 1.0) * self._action_scale

    def step(self, actions: torch.Tensor) -> torch.Tensor:
        """Advance one control step with normalised actions ``[a_x, a_y, a_z, yaw_rate]`` in [-1, 1].

        Returns:
            The event of each environment (``dynamics.EVENT_*``). Shape: (N,), int32.
        """
        self._cmd.copy_(self.scale_actions(actions))
        d, a, c = self.cfg.dynamics, self.cfg.airframe, self.scenes
        dynamics.step_kernel(
            self.pos_w, self.vel_w, self.acc_w, self.euler_rad, self.omega_b, self.lag_s, self._cmd, self.goal_w,
            c.cylinders_m, c.counts, self.env_scene, self._traj, self.event, self.path_m,
            d.substeps, d.substep_dt_s, d.gravity_mps2, a.body_radius_m, self.cfg.episode.arrive_radius_m,
            d.max_speed_mps, c.room_min_m[0], c.room_min_m[1], c.min_altitude_m,
            c.room_max_m[0], c.room_max_m[1], c.room_max_m[2])
        return self.event

    def render(self) -> torch.Tensor:
        """Depth from every camera at the current pose. Shape: (N, H, W), float32 metres."""
        return self.renderer.render(self.pos_w, self.euler_rad, self.scenes, self.env_scene, self.generator)

    @property
    def yaw_rad(self) -> torch.Tensor:
        """Yaw of every body. Shape: (N,), rad."""
        return self.euler_rad[:, 2]

    def body_velocity(self) -> torch.Tensor:
        """Velocity in the body frame (x forward, y left, z up): ``R^T v_w``. Shape: (N, 3), m/s."""
        return torch.einsum("nab,na->nb", rotation_matrices(self.euler_rad), self.vel_w)


def hover_actions(num_envs: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Zero actions (hold velocity). Shape: (N, 4)."""
    return torch.zeros((num_envs, 4), device=device)

