"""On-disk cache of flight plans: layouts, endpoints and shortest paths cost most of a full evaluation's set-up
(13 min of 29 for the full protocol here) and are a pure function of the protocol and the arena, so they are
computed once per key and reused by every later evaluation.

The key hashes the protocol, the presets' definitions (diameter ranges), the arena, the body radius, the
generation limits, the scipy version and the source of the modules that generate plans (layouts, endpoints,
clearance tests, shortest paths), so a change to any of them starts a new entry. Entries are written
atomically; an unreadable entry is rebuilt.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np

from ..config import Config
from ..config.io import to_dict
from ..fileio import atomic_write
from ..sim.plans import FlightPlan, ProtocolSpec, make_plan

CACHE_FORMAT = "cmrl-plan/1"


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/cmrl_ti/plans`` (``~/.cache/cmrl_ti/plans``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cmrl_ti" / "plans"


def plan_key(spec: ProtocolSpec, cfg: Config) -> str:
    """Content key of the plan ``build_plan(spec, cfg)`` would produce."""
    import scipy

    from ..config import scene_preset
    from ..sim import endpoints, paths, plans, scene
    from . import protocol

    h = hashlib.sha256()
    presets = {p: dataclasses.asdict(scene_preset(p)) for p in spec.presets}
    h.update(json.dumps({"format": CACHE_FORMAT, "spec": dataclasses.asdict(spec), "presets": presets,
                         "arena": to_dict(cfg.arena), "body_radius_m": cfg.airframe.body_radius_m,
                         "max_attempts": cfg.scene.max_attempts, "scipy": scipy.__version__},
                        sort_keys=True).encode())
    for module in (scene, paths, plans, endpoints, protocol):
        h.update(Path(module.__file__).read_bytes())
    return h.hexdigest()[:32]


def save_plan(plan: FlightPlan, path: Path) -> None:
    """Write a plan (scenes as their JSON text, flights as arrays) atomically."""
    buf = io.BytesIO()
    np.savez_compressed(buf, scene_index=plan.scene_index, preset=np.array(plan.preset), radius_m=plan.radius_m,
                        repetition=plan.repetition, flight=plan.flight, start_m=plan.start_m, goal_m=plan.goal_m,
                        shortest_path_m=plan.shortest_path_m,
                        scenes=np.array([s.to_json_text() for s in plan.scenes]))
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: f.write(buf.getvalue()))


def load_plan(path: Path, spec: ProtocolSpec) -> FlightPlan:
    """Read a plan written by :func:`save_plan`."""
    from ..sim.scene import Scene

    with np.load(path) as z:
        cols = {k: z[k] for k in z.files}
    scenes = [Scene.from_json_dict(json.loads(str(t)), source=str(path)) for t in cols.pop("scenes")]
    cols["preset"] = [str(p) for p in cols["preset"]]
    cols["start_m"], cols["goal_m"] = list(cols["start_m"]), list(cols["goal_m"])
    return make_plan(spec, scenes, cols, {"plan_s": 0.0, "plan_cached": 1.0})


def cached_plan(spec: ProtocolSpec, cfg: Config, cache_dir: Path | None, build) -> FlightPlan:
    """The plan from ``cache_dir`` when present and readable, else ``build()`` (and store it)."""
    if cache_dir is None:
        return build()
    path = Path(cache_dir) / f"{spec.name}-{plan_key(spec, cfg)}.npz"
    if path.is_file():
        try:
            return load_plan(path, spec)
        except (OSError, ValueError, KeyError):
            pass  # unreadable entry: rebuild and overwrite it
    plan = build()
    save_plan(plan, path)
    return plan
