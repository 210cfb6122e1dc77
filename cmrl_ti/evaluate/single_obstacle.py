"""Diagnostic protocol: one cylinder on the straight start-goal line, its diameter swept from 1 cm to 5 m.

The fastest check of "does the policy see big and thin obstacles": every flight has exactly one obstacle, so a
failure is a failure to react to it. For each diameter of :data:`DIAMETERS_M`, each distance of
:data:`DISTANCES_M` (start to cylinder centre, along the line) and each lateral offset of
:data:`OFFSET_FRACTIONS` (cylinder centre off the line by ``fraction x (radius + body radius)``, so the line
always crosses the inflated cylinder and a straight flight collides), ``flights`` start/goal pairs are drawn:
start in the arena's start area with ``|x| <= 3 m``, goal in the goal area within 1 m of the start's x. Each
pair is its own one-cylinder scene with its shortest path. Everything is a pure function of the seed.

Outputs (``cmrl eval --protocol single-obstacle``): ``single_obstacle.json`` (success per policy and
diameter, per distance too), ``single_obstacle.md`` (the table), ``single_obstacle.png`` (success against
diameter, log scale) and ``flights.csv``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..sim.paths import shortest_path_length_m
from ..sim.plans import FlightPlan, ProtocolSpec
from ..sim.scene import Scene, derive_seed

DIAMETERS_M: tuple[float, ...] = (0.01, 0.03, 0.1, 0.3, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
"""Cylinder diameters swept, metres (the paper's 1 cm to 5 m)."""
DISTANCES_M: tuple[float, ...] = (8.0, 14.0, 20.0)
"""Distance from the start to the cylinder centre along the start-goal line, metres."""
OFFSET_FRACTIONS: tuple[float, ...] = (0.0, 0.5, -0.5)
"""Lateral offset of the cylinder centre from the line, as a fraction of (cylinder radius + body radius)."""
START_HALF_WIDTH_M = 3.0
"""Starts are drawn with ``|x| <= this`` so that a 5 m cylinder leaves room on both sides."""
GOAL_X_SPREAD_M = 1.0
"""The goal's x lies within this of the start's x."""


@dataclass(frozen=True)
class SingleObstaclePlan:
    """A flight plan plus the geometry of each flight's obstacle. Arrays have one entry per flight (F)."""

    plan: FlightPlan
    diameter_m: np.ndarray
    """Shape: (F,)."""
    distance_m: np.ndarray
    """Shape: (F,): start to cylinder centre, along the start-goal line."""
    offset_m: np.ndarray
    """Shape: (F,): signed distance of the cylinder centre from the line (positive: to the left)."""


def _endpoints(rng: np.random.Generator, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    a = cfg.arena
    sx = rng.uniform(max(a.start_min_m[0], -START_HALF_WIDTH_M), min(a.start_max_m[0], START_HALF_WIDTH_M))
    start = np.array([sx, rng.uniform(a.start_min_m[1], a.start_max_m[1]),
                      rng.uniform(a.start_min_m[2], a.start_max_m[2])])
    gx = np.clip(sx + rng.uniform(-GOAL_X_SPREAD_M, GOAL_X_SPREAD_M), a.goal_min_m[0], a.goal_max_m[0])
    goal = np.array([gx, rng.uniform(a.goal_min_m[1], a.goal_max_m[1]), rng.uniform(a.goal_min_m[2], a.goal_max_m[2])])
    return start, goal


def obstacle_on_line(start_m: np.ndarray, goal_m: np.ndarray, distance_m: float, offset_m: float) -> np.ndarray:
    """Horizontal centre of a cylinder ``distance_m`` along the start-goal line, ``offset_m`` to its left.
    Shape: (2,).
    """
    d = (goal_m - start_m)[:2]
    u = d / np.linalg.norm(d)
    left = np.array([-u[1], u[0]])
    return start_m[:2] + distance_m * u + offset_m * left


def build_single_obstacle_plan(cfg: Config, *, flights: int = 2, seed: int = 0,
                               diameters_m: Sequence[float] = DIAMETERS_M,
                               distances_m: Sequence[float] = DISTANCES_M,
                               offset_fractions: Sequence[float] = OFFSET_FRACTIONS) -> SingleObstaclePlan:
    """Every flight of the protocol (``flights`` per diameter x distance x offset).

    Raises:
        ValueError: a cylinder that cannot stay clear of the start and goal (``arena.endpoint_clearance_m``)
            at the requested distance, or that leaves no path.
    """
    if flights < 1:
        raise ValueError(f"flights must be >= 1, got {flights}")
    body = cfg.airframe.body_radius_m
    a = cfg.arena
    scenes, starts, goals, lengths, dia, dist, off = [], [], [], [], [], [], []
    for d in diameters_m:
        for s_along in distances_m:
            for frac in offset_fractions:
                for k in range(flights):
                    rng = np.random.default_rng(derive_seed(seed, "single-obstacle", f"{d:g}", f"{s_along:g}",
                                                            f"{frac:g}", k))
                    start, goal = _endpoints(rng, cfg)
                    r = d / 2.0
                    offset = frac * (r + body)
                    centre = obstacle_on_line(start, goal, s_along, offset)
                    cyl = np.array([[centre[0], centre[1], r]])
                    for name, p in (("start", start), ("goal", goal)):
                        gap = float(np.hypot(*(p[:2] - centre))) - r
                        if gap < a.endpoint_clearance_m:
                            raise ValueError(f"a {d:g} m cylinder {s_along:g} m along the line comes {gap:.2f} m "
                                             f"from the {name}, closer than arena.endpoint_clearance_m")
                    length = shortest_path_length_m(cyl, start, goal, arena=a, body_radius_m=body)
                    if length is None:
                        raise ValueError(f"no path around a {d:g} m cylinder at {s_along:g} m")
                    scenes.append(Scene(cylinders_m=cyl, room_min_m=a.room_min_m, room_max_m=a.room_max_m,
                                        start_m=tuple(start), goal_m=tuple(goal), preset="custom", radius_m=0.0,
                                        seed=derive_seed(seed, "single-obstacle-scene", len(scenes)),
                                        shortest_path_m=length, body_radius_m=body,
                                        min_altitude_m=a.min_altitude_m).validate("single-obstacle scene"))
                    starts.append(start), goals.append(goal), lengths.append(length)
                    dia.append(d), dist.append(s_along), off.append(offset)
    n = len(scenes)
    spec = ProtocolSpec(name="single-obstacle", presets=("custom",), radii_m={"custom": (0.0,)}, repetitions=1,
                        flights=n, seed=seed)
    plan = FlightPlan(spec=spec, scenes=scenes, scene_index=np.arange(n), preset=["custom"] * n,
                      radius_m=np.zeros(n), repetition=np.zeros(n, np.int64), flight=np.arange(n),
                      start_m=np.array(starts), goal_m=np.array(goals), shortest_path_m=np.array(lengths))
    return SingleObstaclePlan(plan=plan, diameter_m=np.array(dia), distance_m=np.array(dist), offset_m=np.array(off))


def summarize_single_obstacle(sop: SingleObstaclePlan, rows: Sequence[dict[str, Any]],
                              policies: Sequence[str]) -> dict[str, Any]:
    """Success per policy and diameter (and per diameter x distance), outcome counts per diameter."""
    diameters = sorted(set(sop.diameter_m.tolist()))
    distances = sorted(set(sop.distance_m.tolist()))
    out: dict[str, Any] = {"format": "cmrl-single-obstacle/1", "diameters_m": diameters, "distances_m": distances,
                           "flights_per_diameter": int(np.sum(sop.diameter_m == diameters[0])), "policies": {}}
    for p in policies:
        mine = [r for r in rows if r["policy"] == p]
        by_d: dict[str, Any] = {}
        for d in diameters:
            sel = [r for r in mine if sop.diameter_m[r["flight"]] == d]
            outcomes = [r["outcome"] for r in sel]
            by_d[f"{d:g}"] = {
                "success": float(np.mean([r["success"] for r in sel])),
                "by_distance": {f"{s:g}": float(np.mean([r["success"] for r in sel
                                                         if sop.distance_m[r["flight"]] == s]))
                                for s in distances},
                "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))},
                "mean_speed_mps": float(np.mean([r["mean_speed_mps"] for r in sel])),
            }
        out["policies"][p] = {"by_diameter": by_d,
                              "success": float(np.mean([r["success"] for r in mine]))}
    return out


def format_single_obstacle(summary: dict[str, Any]) -> str:
    """Markdown table: one row a diameter, one column a policy (success rate)."""
    from .report import policy_display_names

    policies = list(summary["policies"])
    header = ["diameter", *policy_display_names(policies)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for d in summary["diameters_m"]:
        key = f"{d:g}"
        label = f"{d * 100:g} cm" if d < 1 else f"{d:g} m"
        cells = [f"{summary['policies'][p]['by_diameter'][key]['success']:.2f}" for p in policies]
        lines.append("| " + " | ".join([label, *cells]) + " |")
    lines.append("| all | " + " | ".join(f"{summary['policies'][p]['success']:.2f}" for p in policies) + " |")
    return "\n".join(lines)


def plot_single_obstacle(summary: dict[str, Any], path: str | Path) -> Path:
    """Success against diameter (log axis), one line a policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .report import policy_display_names

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    ds = summary["diameters_m"]
    for p, label in zip(summary["policies"], policy_display_names(list(summary["policies"]))):
        ax.plot(ds, [summary["policies"][p]["by_diameter"][f"{d:g}"]["success"] for d in ds], "o-", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("cylinder diameter (m)")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"one cylinder on the start-goal line ({summary['flights_per_diameter']} flights per diameter)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_single_obstacle(out_dir: str | Path, summary: dict[str, Any], rows: Sequence[dict]) -> dict[str, Path]:
    """Write the JSON summary, the markdown table, the plot and ``flights.csv``; returns their paths."""
    from ..fileio import atomic_write_text
    from .report import write_flights_csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"summary": out / "single_obstacle.json", "table": out / "single_obstacle.md",
             "plot": out / "single_obstacle.png", "flights": out / "flights.csv"}
    atomic_write_text(paths["summary"], json.dumps(summary, indent=2) + "\n")
    atomic_write_text(paths["table"], format_single_obstacle(summary) + "\n")
    plot_single_obstacle(summary, paths["plot"])
    write_flights_csv(rows, paths["flights"])
    return paths
