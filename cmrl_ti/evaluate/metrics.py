"""Per-flight rows and the aggregates of the paper's tables (Section 5.1) and AvoidBench's metrics.

Per flight: success (goal reached with no collision before the time limit), collision, exceed, timeout,
time, path length, mean speed, jerk energy. Aggregated per (policy, preset):

- success rate: for each repetition, the success rate averaged over the preset's radii; then the mean and
  population standard deviation over repetitions (per radius too, for the density figure);
- average speed over successful flights (the paper's "average speed");
- AvoidBench: path excess ``(flown - shortest) / shortest`` and average goal velocity ``shortest / time`` over
  successful flights (a flight ends on entering the arrival sphere, ``arrive_radius_m`` short of the goal the
  shortest path runs to, so a perfect straight flight scores about -0.4 m / shortest, -1.4 % at 28 m), energy
  ``jerk_sum / shortest`` over successful flights, relative end distance
  ``end distance / start-goal distance`` over all flights.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..sim.plans import FlightPlan
from .flights import FlightRecord
from .report import RESULTS_FORMAT


def flight_rows(policy: str, plan: FlightPlan, record: FlightRecord, flight_ids: np.ndarray) -> list[dict[str, Any]]:
    """One row per flight of ``record``, whose env ``i`` flew plan flight ``flight_ids[i]``."""
    rows = []
    for i, f in enumerate(np.asarray(flight_ids).tolist()):
        scene = plan.scenes[plan.scene_index[f]]
        s, g = plan.start_m[f], plan.goal_m[f]
        rows.append({
            "policy": policy, "preset": plan.preset[f], "radius_m": float(plan.radius_m[f]),
            "repetition": int(plan.repetition[f]), "flight": int(plan.flight[f]), "scene_seed": int(scene.seed),
            "start_x": float(s[0]), "start_y": float(s[1]), "start_z": float(s[2]),
            "goal_x": float(g[0]), "goal_y": float(g[1]), "goal_z": float(g[2]),
            "shortest_path_m": float(plan.shortest_path_m[f]), "outcome": record.outcome[i],
            "success": bool(record.outcome[i] == "arrive"), "time_s": float(record.time_s[i]),
            "path_m": float(record.path_m[i]), "mean_speed_mps": float(record.mean_speed_mps[i]),
            "jerk_sum_mps2": float(record.jerk_sum_mps2[i]), "end_distance_m": float(record.end_distance_m[i]),
            "start_goal_distance_m": float(np.linalg.norm(g - s)),
        })
    return rows


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _rate_stats(per_rep: list[float]) -> dict[str, Any]:
    return {"mean": float(np.mean(per_rep)), "std": float(np.std(per_rep)),
            "per_repetition": [float(v) for v in per_rep]}


def aggregate(rows: list[dict[str, Any]], radii_m: Sequence[float], repetitions: int) -> dict[str, Any]:
    """Aggregates of one (policy, preset) from its rows."""
    def rate(sel, key="success"):
        return float(np.mean([r[key] for r in sel])) if sel else 0.0

    by = {}
    for r in rows:
        by.setdefault((r["radius_m"], r["repetition"]), []).append(r)
    per_rep = [float(np.mean([rate(by.get((rad, k), [])) for rad in radii_m])) for k in range(repetitions)]
    ok = [r for r in rows if r["success"]]
    radii = {}
    for rad in radii_m:
        sel = [r for r in rows if r["radius_m"] == rad]
        radii[f"{rad:g}"] = {
            "radius_m": float(rad),
            "success_rate": _rate_stats([rate(by.get((rad, k), [])) for k in range(repetitions)]),
            "avg_speed_mps": _mean([r["mean_speed_mps"] for r in sel if r["success"]]),
            "flights": len(sel),
        }
    outcome_rate = {o: float(np.mean([r["outcome"] == o for r in rows])) if rows else 0.0
                    for o in ("collision", "exceed", "timeout")}
    return {
        "success_rate": _rate_stats(per_rep),
        "collision_rate": outcome_rate["collision"],
        "exceed_rate": outcome_rate["exceed"],
        "timeout_rate": outcome_rate["timeout"],
        "avg_speed_mps": _mean([r["mean_speed_mps"] for r in ok]),
        "path_excess": _mean([(r["path_m"] - r["shortest_path_m"]) / r["shortest_path_m"] for r in ok]),
        "avg_goal_velocity_mps": _mean([r["shortest_path_m"] / r["time_s"] for r in ok]),
        "energy": _mean([r["jerk_sum_mps2"] / r["shortest_path_m"] for r in ok]),
        "relative_end_distance": float(np.mean([r["end_distance_m"] / max(r["start_goal_distance_m"], 1e-9)
                                                for r in rows])) if rows else 0.0,
        "flights": len(rows),
        "radii": radii,
    }


def summarize(plan: FlightPlan, rows: list[dict[str, Any]], policies: Sequence[str],
              camera: dict[str, Any]) -> dict[str, Any]:
    """The ``results.json`` document (schema: ``evaluate/results.schema.json``, documented in docs/results.md)."""
    spec = plan.spec
    results = {}
    for policy in policies:
        results[policy] = {}
        for preset in spec.presets:
            sel = [r for r in rows if r["policy"] == policy and r["preset"] == preset]
            results[policy][preset] = aggregate(sel, spec.radii_m[preset], spec.repetitions)
    summary = {
        "format": RESULTS_FORMAT,
        "protocol": {"name": spec.name, "repetitions": spec.repetitions, "flights": spec.flights, "seed": spec.seed,
                     "presets": list(spec.presets),
                     "radii_m": {p: list(map(float, r)) for p, r in spec.radii_m.items()}},
        "camera": camera,
        "policies": list(policies),
        "results": results,
    }
    return _finite(summary)


def _finite(obj: Any) -> Any:
    """Replace NaN/inf by None so the JSON stays valid."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
