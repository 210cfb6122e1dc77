"""The dashboard's simulation: N drones flying one policy in one garage, with what the panels show.

:class:`LiveSim` owns a :class:`~cmrl_ti.sim.world.World` with ``drones`` environments in one generated scene
and steps it with any policy :func:`cmrl_ti.agent.loading.load_policy` accepts (the evaluation code path). A drone
whose flight ends is counted by outcome and restarts from new random endpoints in
the same scene. It keeps per-drone trails (positions and speeds) and, for one selected drone, histories of
the action and speed, plus on request the images of the panels: raw depth, CA target, the VAE's
reconstruction, and the LSTM's reconstructions of ``t - T`` and ``t`` through the frozen decoder.

Taichi must run on the thread that initialised it, so the dashboard steps this object from its main loop; the
web server runs on viser's own threads.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from cmrl_ti.agent.loading import load_policy
from cmrl_ti.config import Config
from cmrl_ti.sim.scene import Scene, generate_scene
from cmrl_ti.sim.scene_batch import pack_scenes
from cmrl_ti.sim.world import World
from cmrl_ti.task import rollout

TRAIL_POINTS = 300
HISTORY = 200


@dataclass
class Counters:
    """Finished flights since the last reset, by outcome (:data:`cmrl_ti.task.rollout.OUTCOMES`)."""

    flights: int = 0
    arrive: int = 0
    collision: int = 0
    exceed: int = 0
    timeout: int = 0
    diverged: int = 0


@dataclass
class Settings:
    """What the controls choose."""

    preset: str = "mixed"
    radius_m: float | None = None
    seed: int = 0
    policy: str = "baseline/reactive"
    drones: int = 16


@dataclass
class Panels:
    """Images of the selected drone, metres; ``None`` where the policy has no such part."""

    raw_m: np.ndarray
    ca_m: np.ndarray
    vae_m: np.ndarray | None = None
    past_m: np.ndarray | None = None
    now_m: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


class LiveSim:
    """See the module docstring."""

    def __init__(self, cfg: Config, settings: Settings, device: torch.device | str = "cpu") -> None:
        self.cfg, self.device = cfg, torch.device(device)
        self.settings = settings
        self.selected = 0
        self.build(settings)

    def build(self, settings: Settings) -> None:
        """(Re)generate the scene and restart every drone with ``settings``."""
        from cmrl_ti.config import scene_preset

        radius = settings.radius_m if settings.radius_m is not None else scene_preset(settings.preset).default_radius_m
        self.settings = replace(settings, radius_m=float(radius))
        cfg = self.cfg
        self.scene: Scene = generate_scene(settings.preset, float(radius), settings.seed, arena=cfg.arena,
                                           body_radius_m=cfg.airframe.body_radius_m)
        self.policy = load_policy(settings.policy, cfg, self.device)
        self.world = World(cfg, pack_scenes([self.scene], self.device), num_envs=settings.drones,
                           device=self.device, seed=settings.seed)
        self.world.reset(scene_ids=torch.zeros(settings.drones, dtype=torch.long))
        if hasattr(self.policy, "reset"):
            self.policy.reset(torch.ones(settings.drones, dtype=torch.bool))
        self.steps = torch.zeros(settings.drones, dtype=torch.long)
        self.counters = Counters()
        self.selected = min(self.selected, settings.drones - 1)
        self.trails = [deque(maxlen=TRAIL_POINTS) for _ in range(settings.drones)]
        self.actions = deque(maxlen=HISTORY)
        self.speeds = deque(maxlen=HISTORY)
        self.sim_time_s = 0.0
        self.total_steps = getattr(self, "total_steps", 0) + 1  # changes on every rebuild and step
        self._depth = self.world.render().clone()
        self._record()

    # ------------------------------------------------------------------------------------------------------------------
    def _record(self) -> None:
        pos = self.world.pos_w.cpu().numpy()
        speed = self.world.vel_w.norm(dim=-1).cpu().numpy()
        for i, trail in enumerate(self.trails):
            trail.append((pos[i].copy(), float(speed[i])))

    def step(self) -> None:
        """One control step (0.1 s of simulated time) of every drone, with restarts of finished flights."""
        w = self.world
        st = rollout.step(w, self.policy)
        self._depth = st.depth_m.clone()
        actions = st.actions
        self.steps += 1
        self.total_steps += 1
        self.sim_time_s += self.cfg.dynamics.dt_s
        sel = self.selected
        self.actions.append(actions[sel].detach().cpu().numpy().copy())
        self.speeds.append(float(w.vel_w[sel].norm()))
        code = rollout.classify(st.event, self.steps >= self.cfg.max_episode_steps)
        done = code != rollout.FLYING
        self._record()
        if bool(done.any()):
            ids = done.nonzero().flatten()
            c = self.counters
            for i, name in zip(ids.tolist(), rollout.outcome_names(code[ids])):
                c.flights += 1
                setattr(c, name, getattr(c, name) + 1)
                self.trails[i].clear()
            w.reset(ids, scene_ids=torch.zeros(len(ids), dtype=torch.long))
            self.steps[ids] = 0
            if hasattr(self.policy, "reset"):
                self.policy.reset(done.to(self.device))
            self._record()

    # ------------------------------------------------------------------------------------------------------------------
    def panels(self) -> Panels:
        """The selected drone's images (see :class:`Panels`)."""
        from cmrl_ti.represent.collision_aware import collision_aware

        sel = self.selected
        raw = self._depth[sel:sel + 1]
        out = Panels(raw_m=raw[0].cpu().numpy(), ca_m=collision_aware(raw, self.cfg.camera, self.cfg.represent.ca)[0]
                     .cpu().numpy())
        enc = getattr(self.policy, "encoder", None)
        if enc is None:
            out.notes.append("no encoder: the reactive baseline reads the raw depth")
            return out
        rec = enc.reconstruct(raw, torch.tensor([sel]))
        out.vae_m = rec["vae_m"][0].cpu().numpy()
        if "past_m" in rec:
            out.past_m, out.now_m = rec["past_m"][0].cpu().numpy(), rec["now_m"][0].cpu().numpy()
        elif enc.memory is None:
            out.notes.append("no memory: this variant has no LSTM")
        return out

    def state(self) -> dict[str, np.ndarray]:
        """Positions (N, 3), yaw-pitch-roll (N, 3), speeds (N,), starts and goals (N, 3) for the 3-D view."""
        w = self.world
        return {"pos": w.pos_w.cpu().numpy(), "euler": w.euler_rad.cpu().numpy(),
                "speed": w.vel_w.norm(dim=-1).cpu().numpy(), "start": w.start_w.cpu().numpy(),
                "goal": w.goal_w.cpu().numpy()}
