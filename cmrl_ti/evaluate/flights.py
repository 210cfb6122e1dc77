"""Fly one episode per environment, in parallel, and record what happened.

This is the single rollout loop behind the demo, evaluation and (later) the dashboard: reset every
environment into a chosen scene, then step controller and world until each environment has ended (arrival,
collision, exceed, divergence or the time limit). Environments that ended keep being stepped with zero
actions (the kernels are batched) but nothing more is recorded for them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from ..sim import dynamics
from ..sim.world import World
from ..task import navigation

Controller = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``controller(depth_m (N, H, W), state (N, 14)) -> actions (N, 4)`` in [-1, 1]."""

OUTCOME_TIMEOUT = "timeout"


@dataclass
class FlightRecord:
    """Result of one episode per environment.

    Attributes:
        outcome: ``arrive``, ``collision``, ``exceed``, ``diverged`` or ``timeout`` per env.
        steps: Control steps flown. Shape: (N,).
        time_s: Flight time. Shape: (N,).
        path_m: Distance flown. Shape: (N,).
        positions_m: Positions per step, NaN after the end. Shape: (T + 1, N, 3).
        velocities_mps: Velocities per step, NaN after the end. Shape: (T + 1, N, 3).
        accelerations_mps2: Actual accelerations per step, NaN after the end. Shape: (T + 1, N, 3).
        start_m, goal_m: Endpoints. Shape: (N, 3).
        scene_ids: Pool index of each env's scene. Shape: (N,).
    """

    outcome: list[str]
    steps: np.ndarray
    time_s: np.ndarray
    path_m: np.ndarray
    positions_m: np.ndarray
    velocities_mps: np.ndarray
    accelerations_mps2: np.ndarray
    start_m: np.ndarray
    goal_m: np.ndarray
    scene_ids: np.ndarray

    @property
    def success(self) -> np.ndarray:
        """Reached the goal without collision. Shape: (N,), bool."""
        return np.array([o == "arrive" for o in self.outcome])

    def trajectory(self, env: int) -> np.ndarray:
        """Positions of one env until its end. Shape: (steps + 1, 3)."""
        return self.positions_m[: self.steps[env] + 1, env]


def fly(world: World, controller: Controller, *, scene_ids: torch.Tensor | None = None,
        max_steps: int | None = None, progress: Callable[[int], None] | None = None) -> FlightRecord:
    """Fly one episode in every environment of ``world`` and return the record.

    Args:
        world: The batched world (its configuration gives the time limit).
        controller: Depth + state -> actions.
        scene_ids: Pool index per env (random when None).
        max_steps: Time limit in control steps (default: the episode limit of the config).
        progress: Called with the number of finished envs after each step (progress bars).
    """
    cfg = world.cfg
    n = world.num_envs
    limit = int(max_steps or cfg.max_episode_steps)
    world.reset(scene_ids=scene_ids)
    if hasattr(controller, "reset"):
        controller.reset(torch.ones(n, dtype=torch.bool, device=world.device))
    nan3 = np.full((limit + 1, n, 3), np.nan, np.float32)
    pos, vel, acc = nan3.copy(), nan3.copy(), nan3.copy()
    pos[0], vel[0], acc[0] = world.pos_w.cpu().numpy(), world.vel_w.cpu().numpy(), world.acc_w.cpu().numpy()
    active = torch.ones(n, dtype=torch.bool, device=world.device)
    outcome = [OUTCOME_TIMEOUT] * n
    steps = np.full(n, limit, np.int64)
    path = np.zeros(n, np.float32)
    for t in range(1, limit + 1):
        depth = world.render()
        state = navigation.observation(world, cfg.reward)
        actions = torch.where(active[:, None], controller(depth, state), torch.zeros(n, 4, device=world.device))
        event = world.step(actions).clone()
        act_np = active.cpu().numpy()
        pos[t, act_np] = world.pos_w.cpu().numpy()[act_np]
        vel[t, act_np] = world.vel_w.cpu().numpy()[act_np]
        acc[t, act_np] = world.acc_w.cpu().numpy()[act_np]
        ended = active & (event != dynamics.EVENT_NONE)
        for e in ended.nonzero().flatten().tolist():
            outcome[e] = dynamics.EVENT_NAMES[int(event[e])]
            steps[e] = t
            path[e] = float(world.path_m[e])
        active &= ~ended
        if progress is not None:
            progress(int(n - active.sum()))
        if not bool(active.any()):
            break
    for e in active.nonzero().flatten().tolist():
        path[e] = float(world.path_m[e])
    return FlightRecord(
        outcome=outcome, steps=steps, time_s=steps * cfg.dynamics.dt_s, path_m=path, positions_m=pos,
        velocities_mps=vel, accelerations_mps2=acc, start_m=world.start_w.cpu().numpy(),
        goal_m=world.goal_w.cpu().numpy(), scene_ids=world.env_scene.cpu().numpy().copy())
