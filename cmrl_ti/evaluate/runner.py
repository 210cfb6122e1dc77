"""Fly a flight plan with one or more policies, batched, and collect rows and sample trajectories."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from ..agent.base import Policy
from ..agent.loading import load_policy
from ..config import Config
from ..sim.plans import FlightPlan
from ..sim.scene_batch import pack_scenes
from ..sim.world import World
from .flights import fly
from .metrics import flight_rows


def sample_flights(plan: FlightPlan, per_preset: int = 12) -> np.ndarray:
    """Flights drawn in the trajectory figure: per preset, the first ``per_preset`` flights of repetition 0 at
    the densest radius.
    """
    picks = []
    for preset in plan.spec.presets:
        densest = min(plan.spec.radii_m[preset])
        sel = np.flatnonzero((np.array(plan.preset) == preset) & (plan.radius_m == densest) & (plan.repetition == 0))
        picks.extend(sel[:per_preset].tolist())
    return np.array(sorted(picks), np.int64)


def evaluate(policies: Sequence[str | tuple[str, Policy]], plan: FlightPlan, cfg: Config,
             device: torch.device | str = "cpu", *,
             batch_envs: int = 4096, samples_per_preset: int = 12,
             progress: Callable[[str, int], None] | None = None) -> tuple[list[dict], list[dict], dict[str, float]]:
    """Fly every flight of ``plan`` with every policy.

    Args:
        policies: Policy names or folders (see :func:`cmrl_ti.agent.loading.load_policy`), or ``(name, policy)``
            pairs of already built policies (a policy being trained); all are loaded (and so validated) before
            anything flies.
        plan: The flights.
        cfg: Configuration (camera, dynamics, episode limit).
        device: Torch device.
        batch_envs: Flights flown in parallel per batch.
        samples_per_preset: Trajectories kept per preset for the figure.
        progress: ``progress(policy, finished_flights)`` after each step.

    Returns:
        rows (one per flight per policy), samples (trajectories for the figure), timing in seconds.
    """
    device = torch.device(device)
    loaded = [p if isinstance(p, tuple) else (p, load_policy(p, cfg, device)) for p in policies]
    pool = pack_scenes(plan.scenes, device)
    sampled = set(sample_flights(plan, samples_per_preset).tolist())
    rows: list[dict[str, Any]] = []
    samples: list[dict[str, Any]] = []
    timing: dict[str, float] = {}
    for name, policy in loaded:
        t0 = time.perf_counter()
        for a in range(0, plan.size, batch_envs):
            ids = np.arange(a, min(a + batch_envs, plan.size))
            world = World(cfg, pool, num_envs=len(ids), device=device, seed=plan.spec.seed)
            record_local = [i for i, f in enumerate(ids.tolist()) if f in sampled]
            rec = fly(world, policy, scene_ids=torch.as_tensor(plan.scene_index[ids], device=device),
                      start_m=torch.as_tensor(plan.start_m[ids], dtype=torch.float32, device=device),
                      goal_m=torch.as_tensor(plan.goal_m[ids], dtype=torch.float32, device=device),
                      record=record_local,
                      progress=None if progress is None else (lambda k, name=name: progress(name, k)))
            rows.extend(flight_rows(name, plan, rec, ids))
            for i in record_local:
                f = int(ids[i])
                positions, speeds = rec.trajectories[i]
                samples.append({"policy": name, "preset": plan.preset[f], "radius_m": float(plan.radius_m[f]),
                                "repetition": int(plan.repetition[f]), "flight": int(plan.flight[f]),
                                "scene": plan.scenes[plan.scene_index[f]], "positions_m": positions,
                                "speeds_mps": speeds, "success": rec.outcome[i] == "arrive",
                                "start_m": plan.start_m[f].tolist(), "goal_m": plan.goal_m[f].tolist()})
        timing[f"fly_s/{name}"] = time.perf_counter() - t0
    return rows, samples, timing
