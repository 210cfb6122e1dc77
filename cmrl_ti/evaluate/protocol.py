"""The paper's evaluation protocol (Section 5.1) as a flat list of flights.

For each test preset, each of its density radii and each repetition, a fresh layout is generated from a seed
derived from the protocol seed; in it, ``flights`` start/goal pairs are drawn (the layout's own pair first),
each with its shortest collision-free path (for the path-excess and goal-velocity metrics). Everything is a
pure function of (protocol, seed, arena, body radius), so every policy flies the identical scenes, starts and
goals, on any machine.

Plans themselves (:class:`~cmrl_ti.sim.plans.FlightPlan`) and the endpoint draws (:mod:`cmrl_ti.sim.plans`)
are scene-level code. Named protocols: ``full`` (8 repetitions x 500 flights), ``quick`` (2 x 50), ``training``
(the paper's periodic check during training: nominal preset at its training radius, 6 x 20) and ``validation``
(nominal-size obstacles at several densities, :data:`VALIDATION_RADII_M`, 2 x 20 each: model selection that never sees a
test preset).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ..config import TEST_PRESETS, Config, scene_preset
from ..sim.plans import FlightPlan, ProtocolSpec, append_flights, draw_endpoints, flight_columns, make_plan
from ..sim.scene import Scene, derive_seed, generate_scene

PROTOCOLS: dict[str, tuple[int, int]] = {"full": (8, 500), "quick": (2, 50), "training": (6, 20),
                                         "validation": (2, 20)}
"""Protocol name -> (repetitions, flights per repetition)."""
VALIDATION_RADII_M: tuple[float, ...] = (2.0, 2.5, 3.0, 3.5)
"""Poisson radii of the ``validation`` protocol (nominal diameters), dense to sparse: denser than the paper's
single training radius, since the test presets' free gaps reach down to about 2 m."""


def parse_presets(text: str) -> tuple[str, ...]:
    """``all`` (the six test presets), or a comma list such as ``nominal`` or ``ultra-small,mixed``."""
    if text.strip() == "all":
        return TEST_PRESETS
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    if not names:
        raise ValueError("--envs needs 'all' or a comma-separated list of presets")
    for name in names:
        scene_preset(name)
    return names


def make_protocol(name: str, presets: Sequence[str] = TEST_PRESETS, seed: int = 0, *,
                  repetitions: int | None = None, flights: int | None = None) -> ProtocolSpec:
    """A named protocol over ``presets`` (``training`` and ``validation`` fly nominal only)."""
    if name not in PROTOCOLS:
        raise ValueError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {name!r}")
    reps, n = PROTOCOLS[name]
    if name == "training":
        presets = ("nominal",)
        radii = {"nominal": (scene_preset("nominal").default_radius_m,)}
    elif name == "validation":
        presets = ("nominal",)
        radii = {"nominal": VALIDATION_RADII_M}
    else:
        radii = {p: scene_preset(p).density_radii_m for p in presets}
    return ProtocolSpec(name=name, presets=tuple(presets), radii_m=radii, repetitions=repetitions or reps,
                        flights=flights or n, seed=seed)


def _layout_flights(args: tuple) -> tuple[Scene, np.ndarray, np.ndarray, np.ndarray]:
    """One (preset, radius, repetition): its layout and its flights' endpoints and shortest paths."""
    spec, cfg, preset, radius, rep = args
    tag = f"{radius:g}"
    body = cfg.airframe.body_radius_m
    scene = generate_scene(preset, radius, derive_seed(spec.seed, preset, tag, rep), arena=cfg.arena,
                           body_radius_m=body, max_attempts=cfg.scene.max_attempts)
    starts, goals, lengths = draw_endpoints(scene, spec.flights, derive_seed(spec.seed, preset, tag, rep, "ends"),
                                            cfg.arena, body)
    return scene, starts, goals, lengths


def build_plan(spec: ProtocolSpec, cfg: Config, *, workers: int | None = None,
               progress: Callable[[int, int], None] | None = None) -> FlightPlan:
    """Generate every layout and endpoint of ``spec`` (deterministic whatever ``workers``).

    Args:
        spec: The protocol.
        cfg: Arena, body radius and generation limits.
        workers: Processes for the shortest-path searches (default: all cores; 1 = in this process).
        progress: ``progress(done, total)`` after each layout.
    """
    import os
    import time

    t0 = time.perf_counter()
    jobs = [(spec, cfg, p, r, k) for p in spec.presets for r in spec.radii_m[p] for k in range(spec.repetitions)]
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    cols = flight_columns()
    scenes = []
    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: the parent may already run Taichi and torch threads.
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
        results = pool.map(_layout_flights, jobs)
    else:
        pool, results = None, map(_layout_flights, jobs)
    try:
        for i, ((_, _, preset, radius, rep), (scene, starts, goals, lengths)) in enumerate(zip(jobs, results)):
            scenes.append(scene)
            append_flights(cols, i, preset, radius, rep, starts, goals, lengths)
            if progress is not None:
                progress(i + 1, len(jobs))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return make_plan(spec, scenes, cols, {"plan_s": time.perf_counter() - t0})
