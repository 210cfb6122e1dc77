"""The paper's evaluation protocol (Section 5.1) as a flat list of flights.

For each test preset, each of its density radii and each repetition, a fresh layout is generated from a seed
derived from the protocol seed; in it, ``flights`` start/goal pairs are drawn (the layout's own pair first),
each with its shortest collision-free path (for the path-excess and goal-velocity metrics). Everything is a
pure function of (protocol, seed, arena, body radius), so every policy flies the identical scenes, starts and
goals, on any machine.

Named protocols: ``full`` (8 repetitions x 500 flights), ``quick`` (2 x 50), ``training`` (the paper's
periodic check during training: nominal preset at its training radius, 6 x 20) and ``validation`` (nominal-size
obstacles at several densities, :data:`VALIDATION_RADII_M`, 2 x 20 each: model selection that never sees a
test preset).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..config import TEST_PRESETS, ArenaConfig, Config, scene_preset
from ..sim.paths import shortest_path_length_m
from ..sim.scene import Scene, derive_seed, generate_scene

PROTOCOLS: dict[str, tuple[int, int]] = {"full": (8, 500), "quick": (2, 50), "training": (6, 20),
                                         "validation": (2, 20)}
"""Protocol name -> (repetitions, flights per repetition)."""
VALIDATION_RADII_M: tuple[float, ...] = (2.0, 2.5, 3.0, 3.5)
"""Poisson radii of the ``validation`` protocol (nominal diameters), dense to sparse: denser than the paper's
single training radius, since the test presets' free gaps reach down to about 2 m."""


@dataclass(frozen=True)
class ProtocolSpec:
    """Which configurations to fly."""

    name: str
    """``full``, ``quick``, ``training`` or ``scene``."""
    presets: tuple[str, ...]
    """Scene presets, in table order."""
    radii_m: dict[str, tuple[float, ...]]
    """Poisson radii per preset, dense to sparse."""
    repetitions: int
    """Layouts per (preset, radius)."""
    flights: int
    """Flights per layout."""
    seed: int
    """Protocol seed; layout and endpoint seeds derive from it."""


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


@dataclass
class FlightPlan:
    """Every flight of a protocol, flattened. Arrays have one entry per flight (F)."""

    spec: ProtocolSpec
    scenes: list[Scene]
    """One layout per (preset, radius, repetition)."""
    scene_index: np.ndarray
    """Layout of each flight. Shape: (F,)."""
    preset: list[str]
    radius_m: np.ndarray
    repetition: np.ndarray
    flight: np.ndarray
    start_m: np.ndarray
    """Shape: (F, 3)."""
    goal_m: np.ndarray
    """Shape: (F, 3)."""
    shortest_path_m: np.ndarray
    """Shape: (F,)."""
    timing_s: dict[str, float] = field(default_factory=dict)

    @property
    def size(self) -> int:
        """Number of flights F."""
        return len(self.scene_index)


def draw_endpoints(scene: Scene, count: int, seed: int, arena: ArenaConfig, body_radius_m: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``count`` start/goal pairs in ``scene`` (its own pair first), clear of cylinders by the endpoint
    clearance and connected by a collision-free path. Returns starts (count, 3), goals (count, 3), lengths."""
    rng = np.random.default_rng(seed)
    cyl = np.asarray(scene.cylinders_m).reshape(-1, 3)
    starts, goals, lengths = [np.asarray(scene.start_m)], [np.asarray(scene.goal_m)], [scene.shortest_path_m]

    def clear(p: np.ndarray) -> np.ndarray:
        if len(cyl) == 0:
            return np.ones(len(p), bool)
        gap = np.linalg.norm(p[:, None, :2] - cyl[None, :, :2], axis=-1) - cyl[None, :, 2]
        return gap.min(axis=1) >= arena.endpoint_clearance_m

    for _ in range(200):
        if len(starts) >= count:
            break
        m = 4 * (count - len(starts)) + 8
        s = rng.uniform(arena.start_min_m, arena.start_max_m, size=(m, 3))
        g = rng.uniform(arena.goal_min_m, arena.goal_max_m, size=(m, 3))
        ok = clear(s) & clear(g)
        for a, b in zip(s[ok], g[ok]):
            if len(starts) == count:
                break
            length = shortest_path_length_m(cyl, a, b, arena=arena, body_radius_m=body_radius_m)
            if length is not None:
                starts.append(a)
                goals.append(b)
                lengths.append(length)
    if len(starts) < count:
        raise ValueError(f"scene {scene.preset} seed {scene.seed}: found only {len(starts)} of {count} start/goal "
                         f"pairs clear of cylinders and connected; is the start or goal area blocked?")
    return np.array(starts[:count]), np.array(goals[:count]), np.array(lengths[:count])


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
    cols = {k: [] for k in ("scene_index", "preset", "radius_m", "repetition", "flight", "start_m", "goal_m",
                            "shortest_path_m")}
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
            _append_flights(cols, i, preset, radius, rep, starts, goals, lengths)
            if progress is not None:
                progress(i + 1, len(jobs))
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return _plan(spec, scenes, cols, {"plan_s": time.perf_counter() - t0})


def plan_for_scene(scene: Scene, cfg: Config, *, flights: int = 1, seed: int = 0) -> FlightPlan:
    """A plan that flies one given scene: its own start/goal first, then ``flights - 1`` drawn pairs."""
    spec = ProtocolSpec(name="scene", presets=(scene.preset,), radii_m={scene.preset: (scene.radius_m,)},
                        repetitions=1, flights=flights, seed=seed)
    starts, goals, lengths = draw_endpoints(scene, flights, derive_seed(seed, "scene-ends"), cfg.arena,
                                            cfg.airframe.body_radius_m)
    cols = {k: [] for k in ("scene_index", "preset", "radius_m", "repetition", "flight", "start_m", "goal_m",
                            "shortest_path_m")}
    _append_flights(cols, 0, scene.preset, scene.radius_m, 0, starts, goals, lengths)
    return _plan(spec, [scene], cols, {})


def _append_flights(cols, scene_index, preset, radius, rep, starts, goals, lengths) -> None:
    n = len(starts)
    cols["scene_index"] += [scene_index] * n
    cols["preset"] += [preset] * n
    cols["radius_m"] += [float(radius)] * n
    cols["repetition"] += [rep] * n
    cols["flight"] += list(range(n))
    cols["start_m"] += list(starts)
    cols["goal_m"] += list(goals)
    cols["shortest_path_m"] += list(lengths)


def _plan(spec, scenes, cols, timing) -> FlightPlan:
    return FlightPlan(spec=spec, scenes=scenes, scene_index=np.array(cols["scene_index"], np.int64),
                      preset=cols["preset"], radius_m=np.array(cols["radius_m"]),
                      repetition=np.array(cols["repetition"], np.int64), flight=np.array(cols["flight"], np.int64),
                      start_m=np.array(cols["start_m"], np.float64).reshape(-1, 3),
                      goal_m=np.array(cols["goal_m"], np.float64).reshape(-1, 3),
                      shortest_path_m=np.array(cols["shortest_path_m"], np.float64), timing_s=timing)
