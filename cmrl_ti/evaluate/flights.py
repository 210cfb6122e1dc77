"""Fly one episode per environment, in parallel, and measure each flight as it goes.

This is the rollout loop behind the demo and evaluation: every environment
is reset into a given scene (and, optionally, given endpoints), then policy and world are stepped until each
flight has ended (arrival, collision, exceed, divergence or the time limit). Per-flight metrics accumulate
online, so memory does not grow with the number of steps; full trajectories are kept only for the flights
named in ``record``. When fewer than ``compact_below`` of the environments are still flying, the batch is
compacted (``World.subset`` and ``Policy.select``) so stragglers do not pay for finished flights.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ..sim.world import World
from ..task import rollout


@dataclass
class FlightRecord:
    """One episode per environment. Arrays have shape (N,) unless noted.

    Attributes:
        outcome: One of :data:`cmrl_ti.task.rollout.OUTCOMES`.
        steps: Control steps flown.
        time_s: Flight time.
        path_m: Distance flown.
        jerk_sum_mps2: Sum over control steps of ``|a_t - a_{t-1}|`` (actual acceleration), the energy proxy.
        end_distance_m: Distance to the goal at the end.
        start_m, goal_m: Endpoints. Shape: (N, 3).
        scene_ids: Pool index of each flight's scene.
        trajectories: For recorded flights: positions (T + 1, 3) and speeds (T + 1,) from the start to the end.
    """

    outcome: list[str]
    steps: np.ndarray
    time_s: np.ndarray
    path_m: np.ndarray
    jerk_sum_mps2: np.ndarray
    end_distance_m: np.ndarray
    start_m: np.ndarray
    goal_m: np.ndarray
    scene_ids: np.ndarray
    trajectories: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def success(self) -> np.ndarray:
        """Reached the goal without collision. Shape: (N,), bool."""
        return np.array([o == rollout.OUTCOMES[rollout.ARRIVE] for o in self.outcome])

    @property
    def mean_speed_mps(self) -> np.ndarray:
        """Distance flown over flight time. Shape: (N,)."""
        return self.path_m / np.maximum(self.time_s, 1e-9)


def fly(world: World, policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], *,
        scene_ids: torch.Tensor | None = None, start_m: torch.Tensor | None = None,
        goal_m: torch.Tensor | None = None, max_steps: int | None = None, record: Sequence[int] = (),
        compact_below: float = 0.6, progress: Callable[[int], None] | None = None) -> FlightRecord:
    """Fly one episode in every environment of ``world``.

    Args:
        world: The batched world; its configuration gives the time limit. It is reset here.
        policy: ``policy(depth_m (N, H, W), state (N, 14)) -> actions (N, 4)``, optionally with ``reset(mask)``
            and ``select(env_ids)`` (see :class:`cmrl_ti.agent.base.Policy`).
        scene_ids: Pool index per env (random when None). Shape: (N,).
        start_m, goal_m: Explicit endpoints per env, shape (N, 3) (random or the scenes' own when None).
        max_steps: Time limit in control steps (default: the configuration's episode limit).
        record: Flights whose full trajectories are kept.
        compact_below: Shrink the batch when fewer than this fraction of its rows still fly (0 disables).
        progress: Called with the number of newly finished flights after each step.
    """
    cfg = world.cfg
    n = world.num_envs
    limit = int(max_steps or cfg.max_episode_steps)
    world.reset(scene_ids=scene_ids, start_m=start_m, goal_m=goal_m)
    if hasattr(policy, "reset"):
        policy.reset(torch.ones(n, dtype=torch.bool, device=world.device))
    start, goal = world.start_w.cpu().numpy().copy(), world.goal_w.cpu().numpy().copy()
    scenes = world.env_scene.cpu().numpy().copy()
    outcome = [rollout.OUTCOMES[rollout.TIMEOUT]] * n
    steps = np.full(n, limit, np.int64)
    path = np.zeros(n, np.float32)
    end_dist = np.zeros(n, np.float32)
    jerk = torch.zeros(n, device=world.device)
    recorded = {int(e): ([world.pos_w[e].cpu().numpy().copy()], [0.0]) for e in record}
    rows = torch.arange(n, device=world.device)       # original flight id of each row of the current batch
    flying = torch.ones(n, dtype=torch.bool, device=world.device)
    prev_acc = world.acc_w.clone()
    for t in range(1, limit + 1):
        event = rollout.step(world, policy, active=flying).event
        jerk.index_add_(0, rows[flying], (world.acc_w - prev_acc).norm(dim=-1)[flying])
        prev_acc = world.acc_w.clone()
        for e, (positions, speeds) in recorded.items():
            if len(positions) == t and steps[e] == limit:  # still flying
                r = int((rows == e).nonzero()[0])
                positions.append(world.pos_w[r].cpu().numpy().copy())
                speeds.append(float(world.vel_w[r].norm()))
        code = rollout.classify(event)
        ended = flying & (code != rollout.FLYING)
        if bool(ended.any()):
            idx = ended.nonzero().flatten()
            ids = rows[idx].cpu().numpy()
            path[ids] = world.path_m[idx].cpu().numpy()
            end_dist[ids] = (world.goal_w[idx] - world.pos_w[idx]).norm(dim=-1).cpu().numpy()
            for i, name in zip(ids.tolist(), rollout.outcome_names(code[idx])):
                outcome[i] = name
                steps[i] = t
            flying &= ~ended
            if progress is not None:
                progress(len(ids))
        if not bool(flying.any()):
            break
        if compact_below > 0 and int(flying.sum()) < compact_below * world.num_envs:
            keep = flying.nonzero().flatten()
            world = world.subset(keep)
            if hasattr(policy, "select"):
                policy.select(keep)
            rows, prev_acc = rows[keep], prev_acc[keep]
            flying = torch.ones(len(keep), dtype=torch.bool, device=world.device)
    if bool(flying.any()):  # time limit
        idx = flying.nonzero().flatten()
        ids = rows[idx].cpu().numpy()
        path[ids] = world.path_m[idx].cpu().numpy()
        end_dist[ids] = (world.goal_w[idx] - world.pos_w[idx]).norm(dim=-1).cpu().numpy()
        if progress is not None:
            progress(len(ids))
    trajectories = {e: (np.array(p), np.array(s)) for e, (p, s) in recorded.items()}
    return FlightRecord(outcome=outcome, steps=steps, time_s=steps * cfg.dynamics.dt_s, path_m=path,
                        jerk_sum_mps2=jerk.cpu().numpy(), end_distance_m=end_dist, start_m=start, goal_m=goal,
                        scene_ids=scenes, trajectories=trajectories)
