"""Flight plans: every flight of a protocol, flattened, with its layout, endpoints and shortest path.

:func:`draw_endpoints` draws a layout's start/goal pairs (clear of cylinders by
:func:`~cmrl_ti.sim.endpoints.clear_of_cylinders`, connected by a collision-free path).

:func:`plan_for_scene` makes a plan for one given scene (the ONNX check of an export, HIL runs); the
evaluation protocol (:mod:`cmrl_ti.evaluate.protocol`) builds plans over the test presets with the same
columns and :func:`make_plan`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import ArenaConfig, Config
from .endpoints import clear_of_cylinders
from .paths import shortest_path_length_m
from .scene import Scene, derive_seed

FLIGHT_COLUMNS = ("scene_index", "preset", "radius_m", "repetition", "flight", "start_m", "goal_m",
                  "shortest_path_m")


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
    clearance and connected by a collision-free path. Returns starts (count, 3), goals (count, 3), lengths.
    """
    rng = np.random.default_rng(seed)
    cyl = np.asarray(scene.cylinders_m).reshape(-1, 3)
    starts, goals, lengths = [np.asarray(scene.start_m)], [np.asarray(scene.goal_m)], [scene.shortest_path_m]

    for _ in range(200):
        if len(starts) >= count:
            break
        m = 4 * (count - len(starts)) + 8
        s = rng.uniform(arena.start_min_m, arena.start_max_m, size=(m, 3))
        g = rng.uniform(arena.goal_min_m, arena.goal_max_m, size=(m, 3))
        clearance = arena.endpoint_clearance_m
        ok = clear_of_cylinders(s, cyl, clearance) & clear_of_cylinders(g, cyl, clearance)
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


def flight_columns() -> dict[str, list]:
    """Empty columns for :func:`append_flights`."""
    return {k: [] for k in FLIGHT_COLUMNS}


def plan_for_scene(scene: Scene, cfg: Config, *, flights: int = 1, seed: int = 0) -> FlightPlan:
    """A plan that flies one given scene: its own start/goal first, then ``flights - 1`` drawn pairs."""
    spec = ProtocolSpec(name="scene", presets=(scene.preset,), radii_m={scene.preset: (scene.radius_m,)},
                        repetitions=1, flights=flights, seed=seed)
    starts, goals, lengths = draw_endpoints(scene, flights, derive_seed(seed, "scene-ends"), cfg.arena,
                                            cfg.airframe.body_radius_m)
    cols = flight_columns()
    append_flights(cols, 0, scene.preset, scene.radius_m, 0, starts, goals, lengths)
    return make_plan(spec, [scene], cols, {})


def append_flights(cols: dict[str, list], scene_index: int, preset: str, radius: float, rep: int, starts, goals,
                   lengths) -> None:
    """Add one layout's flights (endpoints (n, 3) each, shortest paths (n,)) to the columns."""
    n = len(starts)
    cols["scene_index"] += [scene_index] * n
    cols["preset"] += [preset] * n
    cols["radius_m"] += [float(radius)] * n
    cols["repetition"] += [rep] * n
    cols["flight"] += list(range(n))
    cols["start_m"] += list(starts)
    cols["goal_m"] += list(goals)
    cols["shortest_path_m"] += list(lengths)


def make_plan(spec: ProtocolSpec, scenes: list[Scene], cols: dict[str, list], timing: dict[str, float]) -> FlightPlan:
    """A :class:`FlightPlan` from the columns :func:`append_flights` filled."""
    return FlightPlan(spec=spec, scenes=scenes, scene_index=np.array(cols["scene_index"], np.int64),
                      preset=cols["preset"], radius_m=np.array(cols["radius_m"]),
                      repetition=np.array(cols["repetition"], np.int64), flight=np.array(cols["flight"], np.int64),
                      start_m=np.array(cols["start_m"], np.float64).reshape(-1, 3),
                      goal_m=np.array(cols["goal_m"], np.float64).reshape(-1, 3),
                      shortest_path_m=np.array(cols["shortest_path_m"], np.float64), timing_s=timing)
