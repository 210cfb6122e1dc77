"""Garage scenes: Poisson-disk cylinder layouts, start and goal, a solvability check, JSON on disk.

A scene is the static part of an episode (paper Section 5.1): vertical floor-to-ceiling cylinders in the
garage of :class:`~cmrl_ti.config.ArenaConfig`, a start and a goal. Generation is deterministic in
``(preset, radius_m, seed, arena, body_radius_m)`` and uses only explicit numpy Generators derived from the
seed, so the same arguments give a bit-identical JSON file on every machine.

Poisson radius: scipy's ``qmc.PoissonDisk`` (>= 1.15, ``rng=`` keyword) samples directly in the box
``[l_bounds, u_bounds]`` and compares candidate distances with ``radius`` in those same units, so ``radius``
is the minimum centre spacing in metres (not a unit-cube radius). Its neighbour grid stores samples as
float32, which can let two centres end up a few micrometres closer than ``radius``; such rare pairs are
removed afterwards so the spacing holds exactly in float64.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import qmc

from cmrl_ti.config import AirframeConfig, ArenaConfig, Config, EpisodeConfig, PoleRowConfig, scene_preset

from ..fileio import atomic_write_text, read_text
from .endpoints import clear_of_cylinders, surface_gap_m
from .paths import shortest_path, shortest_path_length_m

__all__ = ["SCENE_FORMAT", "Scene", "check_geometry", "derive_seed", "generate_pool", "generate_scene", "shortest_path",
           "shortest_path_length_m"]

SCENE_FORMAT = "cmrl-scene/1"
"""Value of the ``"format"`` key of every scene file."""

_ENDPOINT_TRIES = 100
"""Start/goal samples tried before offending cylinders are removed instead."""
DEFAULT_ARENA = ArenaConfig()
"""The garage every scene uses unless told otherwise."""
_MAX_POISSON_POINTS = 20_000
"""Refuse radii so small that ``fill_space`` would run for minutes."""


def derive_seed(*parts: int | str) -> int:
    """A deterministic 63-bit seed from integers and strings (per-scene, per-repetition seeds).

    Strings are hashed with SHA-256 (never Python's salted ``hash``); each part is tagged with its type so
    ``derive_seed(1)`` and ``derive_seed("1")`` differ. The words go through ``numpy.random.SeedSequence``.

    Raises:
        ValueError: with no parts, an integer outside [0, 2**64) or a part that is neither an int nor a str.
    """
    if not parts:
        raise ValueError("derive_seed needs at least one part")
    # Fixed-width words (count, then tag, low, high per part): SeedSequence pads short entropy with zeros, so
    # variable-length encodings would let derive_seed(1) collide with derive_seed(1, 0).
    words: list[int] = [len(parts)]
    for part in parts:
        if isinstance(part, str):
            tag, value = 1, int.from_bytes(hashlib.sha256(part.encode("utf-8")).digest()[:8], "little")
        elif isinstance(part, (int, np.integer)) and not isinstance(part, bool):
            if not 0 <= part < 2**64:
                raise ValueError(f"derive_seed: integer parts must be in [0, 2**64), got {part}")
            tag, value = 0, int(part)
        else:
            raise ValueError(f"derive_seed: parts must be int or str, got {part!r}")
        words += [tag, value & 0xFFFFFFFF, value >> 32]
    state = np.random.SeedSequence(words).generate_state(1, dtype=np.uint64)[0]
    return int(state >> np.uint64(1))


# ----------------------------------------------------------------------------------------------------------------------
# Scene and its JSON form
# ----------------------------------------------------------------------------------------------------------------------


def _fail(source: str, key: str, message: str) -> None:
    raise ValueError(f"{source}: {key}: {message}")


def _number(value: Any, source: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(source, key, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        _fail(source, key, f"must be finite, got {value!r}")
    return float(value)


def _vec3(value: Any, source: str, key: str) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        _fail(source, key, f"expected a list of 3 numbers, got {value!r}")
    return tuple(_number(v, source, f"{key}[{i}]") for i, v in enumerate(value))  # type: ignore[return-value]


def _parse_cylinders(value: Any, source: str) -> np.ndarray:
    if not isinstance(value, list):
        _fail(source, '"cylinders"', f"expected a list of [x_m, y_m, radius_m] rows, got {value!r}")
    rows = []
    for i, row in enumerate(value):
        key = f'"cylinders"[{i}]'
        if not isinstance(row, list) or len(row) != 3:
            _fail(source, key, f"expected a row [x_m, y_m, radius_m] of 3 numbers, got {row!r}")
        rows.append(tuple(_number(v, source, key) for v in row))
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


MAX_ROOM_SIZE_M = 1000.0
"""Largest accepted room extent along any axis."""
MAX_CYLINDER_RADIUS_M = 100.0
"""Largest accepted cylinder radius."""
MAX_BODY_RADIUS_M = 5.0
"""Largest accepted ``body_radius_m``."""


def check_geometry(cylinders_m: np.ndarray, room_min_m, room_max_m, start_m, goal_m, *, body_radius_m: float,
                   min_altitude_m: float, shortest_path_m: float | None, source: str = "scene",
                   arrive_radius_m: float = EpisodeConfig.arrive_radius_m) -> None:
    """Every rule a scene must meet, whoever made it; raises ``ValueError`` naming ``source`` and the field.

    Rules: finite numbers; a room of positive extent up to :data:`MAX_ROOM_SIZE_M` per axis; cylinder radii
    in (0, :data:`MAX_CYLINDER_RADIUS_M`] with centres inside the room; a body radius in (0,
    :data:`MAX_BODY_RADIUS_M`]; a minimum altitude inside the room with room for the body above it; start and
    goal inside the flight region (walls and ceiling at least the body radius away, at or above the minimum
    altitude) and clear of every cylinder by the body radius; start and goal further apart than the arrival
    radius; a stored shortest path no shorter than the straight line.
    """
    cyl = np.asarray(cylinders_m, dtype=np.float64).reshape(-1, 3)
    lo, hi = np.asarray(room_min_m, np.float64), np.asarray(room_max_m, np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        _fail(source, '"room"', "values must be finite")
    if not np.all(lo < hi):
        _fail(source, '"room"', f"min_m {lo.tolist()} must be below max_m {hi.tolist()} on every axis")
    if np.any(hi - lo > MAX_ROOM_SIZE_M):
        _fail(source, '"room"', f"extent {(hi - lo).tolist()} m exceeds {MAX_ROOM_SIZE_M:g} m on an axis")
    if not (math.isfinite(body_radius_m) and 0 < body_radius_m <= MAX_BODY_RADIUS_M):
        _fail(source, '"body_radius_m"', f"must be in (0, {MAX_BODY_RADIUS_M:g}] m, got {body_radius_m}")
    if not (math.isfinite(min_altitude_m) and lo[2] <= min_altitude_m < hi[2] - body_radius_m):
        _fail(source, '"min_altitude_m"', f"must lie in [{lo[2]:g}, {hi[2] - body_radius_m:g}) m (the room "
              f"height less the body radius), got {min_altitude_m}")
    for i, (x, y, r) in enumerate(cyl):
        key = f'"cylinders"[{i}]'
        if not all(math.isfinite(v) for v in (x, y, r)):
            _fail(source, key, f"values must be finite, got {[x, y, r]}")
        if not 0 < r <= MAX_CYLINDER_RADIUS_M:
            _fail(source, key, f"radius must be in (0, {MAX_CYLINDER_RADIUS_M:g}] m, got {r}")
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]):
            _fail(source, key, f"centre ({x:g}, {y:g}) lies outside the room {lo[:2].tolist()} .. {hi[:2].tolist()}")
    ends = {"start_m": np.asarray(start_m, np.float64), "goal_m": np.asarray(goal_m, np.float64)}
    for key, p in ends.items():
        if not np.all(np.isfinite(p)):
            _fail(source, f'"{key}"', f"values must be finite, got {p.tolist()}")
        inner_lo = np.array([lo[0] + body_radius_m, lo[1] + body_radius_m, min_altitude_m])
        inner_hi = hi - body_radius_m
        if not (np.all(p >= inner_lo) and np.all(p <= inner_hi)):
            _fail(source, f'"{key}"', f"{p.tolist()} lies outside the flight region {inner_lo.tolist()} .. "
                  f"{inner_hi.tolist()} (walls and ceiling at least body_radius_m {body_radius_m:g} m away, "
                  f"z >= min_altitude_m)")
        if len(cyl):
            gap = surface_gap_m(p[None], cyl)[0]
            j = int(np.argmin(gap))
            if gap[j] < 0:
                _fail(source, f'"{key}"', f"{p.tolist()} lies inside cylinder {j}")
            if gap[j] < body_radius_m:
                _fail(source, f'"{key}"', f"{p.tolist()} is {gap[j]:.3f} m from the surface of cylinder {j}, "
                      f"closer than body_radius_m {body_radius_m:g}")
    straight = float(np.linalg.norm(ends["goal_m"] - ends["start_m"]))
    if not straight > arrive_radius_m:
        _fail(source, '"goal_m"', f"is {straight:.3f} m from start_m, not further than the arrival radius "
              f"{arrive_radius_m:g} m")
    if shortest_path_m is not None:
        if not math.isfinite(shortest_path_m) or shortest_path_m < straight * (1 - 1e-9) - 1e-9:
            _fail(source, '"shortest_path_m"', f"{shortest_path_m} is shorter than the straight line "
                  f"{straight:.3f} m from start_m to goal_m (omit it to have it computed)")


_REQUIRED_KEYS = ("format", "cylinders", "room", "start_m", "goal_m")
_OPTIONAL_KEYS = ("preset", "seed", "radius_m", "shortest_path_m", "body_radius_m", "min_altitude_m")


@dataclass(frozen=True, eq=False)
class Scene:
    """One garage layout. Cylinders are vertical and span floor to ceiling.

    Equality compares every field (the cylinder array element-wise); scenes are not hashable.
    """

    cylinders_m: np.ndarray
    """Shape: (K, 3) float64 rows ``[x_m, y_m, radius_m]``, read-only; K may be 0."""
    room_min_m: tuple[float, float, float]
    """Lower corner of the room (walls, floor)."""
    room_max_m: tuple[float, float, float]
    """Upper corner of the room (walls, ceiling)."""
    start_m: tuple[float, float, float]
    """Start position in world metres."""
    goal_m: tuple[float, float, float]
    """Goal position in world metres."""
    preset: str
    """Preset the scene was generated from (``custom`` for hand-written files)."""
    radius_m: float
    """Poisson-disk radius (minimum centre spacing) used; 0 for hand-written layouts."""
    seed: int
    """Seed passed to :func:`generate_scene` (regenerates this scene exactly)."""
    shortest_path_m: float
    """Length of the shortest collision-free path start -> goal (see :func:`shortest_path`)."""
    body_radius_m: float
    """Obstacle inflation used for the path check."""
    min_altitude_m: float
    """Lower bound of the flight region (``ArenaConfig.min_altitude_m``)."""

    def __post_init__(self) -> None:
        cyl = np.array(self.cylinders_m, dtype=np.float64)
        if cyl.size == 0:
            cyl = cyl.reshape(0, 3)
        if cyl.ndim != 2 or cyl.shape[1] != 3:
            raise ValueError(f"Scene.cylinders_m: expected shape (K, 3), got {cyl.shape}")
        cyl.setflags(write=False)
        object.__setattr__(self, "cylinders_m", cyl)
        for name in ("room_min_m", "room_max_m", "start_m", "goal_m"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3:
                raise ValueError(f"Scene.{name}: expected 3 numbers, got {value}")
            object.__setattr__(self, name, value)
        for name in ("radius_m", "shortest_path_m", "body_radius_m", "min_altitude_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "seed", int(self.seed))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scene):
            return NotImplemented
        return all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name)) if f.name == "cylinders_m"
            else getattr(self, f.name) == getattr(other, f.name)
            for f in dataclasses.fields(self)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def num_cylinders(self) -> int:
        """K, the number of cylinders."""
        return int(self.cylinders_m.shape[0])

    @property
    def straight_line_m(self) -> float:
        """3-D distance from start to goal (a lower bound of ``shortest_path_m``)."""
        return math.dist(self.start_m, self.goal_m)

    def validate(self, source: str = "scene") -> Scene:
        """Check every rule of :func:`check_geometry` (raises ``ValueError`` naming the field); returns self."""
        check_geometry(self.cylinders_m, self.room_min_m, self.room_max_m, self.start_m, self.goal_m,
                       body_radius_m=self.body_radius_m, min_altitude_m=self.min_altitude_m,
                       shortest_path_m=self.shortest_path_m, source=source)
        return self

    def to_json_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (format ``cmrl-scene/1``)."""
        return {
            "format": SCENE_FORMAT,
            "preset": self.preset,
            "seed": self.seed,
            "radius_m": self.radius_m,
            "body_radius_m": self.body_radius_m,
            "min_altitude_m": self.min_altitude_m,
            "shortest_path_m": self.shortest_path_m,
            "room": {"min_m": list(self.room_min_m), "max_m": list(self.room_max_m)},
            "start_m": list(self.start_m),
            "goal_m": list(self.goal_m),
            "cylinders": self.cylinders_m.tolist(),
        }

    @classmethod
    def from_json_dict(cls, d: dict, source: str = "scene") -> Scene:
        """Validate and build a scene from its JSON dict.

        ``format``, ``cylinders``, ``room``, ``start_m`` and ``goal_m`` are required; the other keys default
        (``preset`` "custom", ``seed`` 0, ``radius_m`` 0, ``body_radius_m`` the airframe's, ``min_altitude_m``
        the arena's). A missing or null ``shortest_path_m`` is computed here. Cylinders may overlap.

        Raises:
            ValueError: naming ``source`` and the offending key, e.g.
                ``scene.json: "cylinders"[3]: radius must be positive, got -0.1``.
        """
        if not isinstance(d, dict):
            _fail(source, "top level", f"expected a JSON object, got {type(d).__name__}")
        for key in _REQUIRED_KEYS:
            if key not in d:
                _fail(source, f'"{key}"', "missing key" + (f' (expected "{SCENE_FORMAT}")' if key == "format" else ""))
        unknown = sorted(set(d) - set(_REQUIRED_KEYS) - set(_OPTIONAL_KEYS))
        if unknown:
            _fail(source, f'"{unknown[0]}"', f"unknown key; valid keys: {', '.join(_REQUIRED_KEYS + _OPTIONAL_KEYS)}")
        if d["format"] != SCENE_FORMAT:
            _fail(source, '"format"', f'expected "{SCENE_FORMAT}", got {d["format"]!r}')
        cylinders = _parse_cylinders(d["cylinders"], source)
        room = d["room"]
        if not isinstance(room, dict) or set(room) != {"min_m", "max_m"}:
            _fail(source, '"room"', f'expected {{"min_m": [x, y, z], "max_m": [x, y, z]}}, got {room!r}')
        room_min = _vec3(room["min_m"], source, '"room"["min_m"]')
        room_max = _vec3(room["max_m"], source, '"room"["max_m"]')
        points = {key: _vec3(d[key], source, f'"{key}"') for key in ("start_m", "goal_m")}
        preset = d.get("preset", "custom")
        if not isinstance(preset, str):
            _fail(source, '"preset"', f"expected a string, got {preset!r}")
        seed = d.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            _fail(source, '"seed"', f"expected an integer >= 0, got {seed!r}")
        floats = {"radius_m": 0.0, "body_radius_m": AirframeConfig.body_radius_m,
                  "min_altitude_m": ArenaConfig.min_altitude_m}
        for key, default in floats.items():
            value = _number(d.get(key, default), source, f'"{key}"')
            if value < 0 or (key == "body_radius_m" and value == 0):
                _fail(source, f'"{key}"', f"must be {'positive' if key == 'body_radius_m' else '>= 0'}, got {value}")
            floats[key] = value
        length = d.get("shortest_path_m")
        if length is not None:
            length = _number(length, source, '"shortest_path_m"')
        check_geometry(cylinders, room_min, room_max, points["start_m"], points["goal_m"],
                       body_radius_m=floats["body_radius_m"], min_altitude_m=floats["min_altitude_m"],
                       shortest_path_m=length, source=source)
        if length is None:
            arena = dataclasses.replace(ArenaConfig(), room_min_m=room_min, room_max_m=room_max)
            length = shortest_path_length_m(cylinders, points["start_m"], points["goal_m"], arena=arena,
                                            body_radius_m=floats["body_radius_m"])
            if length is None:
                _fail(source, '"cylinders"', "no collision-free path from start_m to goal_m for body radius "
                      f"{floats['body_radius_m']} m")
        return cls(cylinders_m=cylinders, room_min_m=room_min, room_max_m=room_max, start_m=points["start_m"],
                   goal_m=points["goal_m"], preset=preset, seed=seed, shortest_path_m=length, **floats)

    def to_json_text(self) -> str:
        """The file text: one key per line, one cylinder per line (bit-identical for equal scenes)."""
        d = self.to_json_dict()
        rows = d.pop("cylinders")
        lines = [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in d.items()]
        body = ",\n".join(f"    {json.dumps(r)}" for r in rows)
        lines.append('  "cylinders": [\n' + body + "\n  ]" if rows else '  "cylinders": []')
        return "{\n" + "\n".join(lines) + "\n}\n"

    def save(self, path: str | os.PathLike) -> None:
        """Write the scene as JSON atomically (temporary file in the same folder, then ``os.replace``)."""
        atomic_write_text(path, self.to_json_text())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Scene:
        """Read and validate a scene file.

        Raises:
            FileNotFoundError: if ``path`` does not exist.
            ValueError: if the file is not JSON or fails validation (the message names the key).
        """
        path = Path(path)
        text = read_text(path, "scene file")
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON: {exc}") from None
        return cls.from_json_dict(d, source=str(path))


def _enforce_spacing(centres_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Drop the later point of any pair closer than ``radius_m`` (PoissonDisk's float32 grid). Shape: (K, 2)."""
    pairs = cKDTree(centres_m).query_pairs(radius_m, output_type="ndarray")
    if pairs.size == 0:
        return centres_m
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[np.hypot(*(centres_m[pairs[:, 0]] - centres_m[pairs[:, 1]]).T) < radius_m]
    keep = np.ones(len(centres_m), dtype=bool)
    for i, j in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]:
        if keep[i] and keep[j]:
            keep[j] = False
    return centres_m[keep]


def _fit_radii(centres_m: np.ndarray, radii_m: np.ndarray, order: np.ndarray, min_gap_m: float,
               min_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Shrink (or drop) cylinders so every pair keeps ``centre distance >= r_i + r_j + min_gap_m``.

    Cylinders are settled in ``order``; each one shrinks to fit its already settled neighbours and is dropped
    when that would take it below ``min_radius_m``. Only cylinders in a conflicting pair are visited.

    Args:
        centres_m: Shape: (K, 2).
        radii_m: Shape: (K,) drawn radii.
        order: Shape: (K,) a permutation of ``range(K)``.
        min_gap_m: Smallest free gap between two surfaces.
        min_radius_m: Smallest radius kept.

    Returns:
        ``(radii_m, keep)``, shapes (K,) float64 and (K,) bool.
    """
    out, keep = radii_m.astype(np.float64).copy(), radii_m >= min_radius_m
    if len(out) < 2:
        return out, keep
    pairs = cKDTree(centres_m).query_pairs(2.0 * out.max() + min_gap_m, output_type="ndarray")
    if pairs.size == 0:
        return out, keep
    dist = np.hypot(*(centres_m[pairs[:, 0]] - centres_m[pairs[:, 1]]).T)
    bad = dist < out[pairs[:, 0]] + out[pairs[:, 1]] + min_gap_m
    pairs, dist = pairs[bad], dist[bad]
    rank = np.empty(len(out), dtype=np.int64)
    rank[order] = np.arange(len(out))
    later_first = rank[pairs[:, 0]] > rank[pairs[:, 1]]
    later = np.where(later_first, pairs[:, 0], pairs[:, 1])
    earlier = np.where(later_first, pairs[:, 1], pairs[:, 0])
    for i in sorted(set(later.tolist()), key=lambda k: rank[k]):
        sel = (later == i) & keep[earlier]
        # 1 nm of slack keeps the inequality strict after float rounding.
        allowed = min(out[i], float(np.min(dist[sel] - out[earlier[sel]] - min_gap_m, initial=np.inf)) - 1e-9)
        if allowed < min_radius_m:
            keep[i] = False
        else:
            out[i] = allowed
    return out, keep


def _place_endpoints(cyl: np.ndarray, arena: ArenaConfig, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start and goal with ``endpoint_clearance_m`` to every cylinder surface; returns (start, goal, cylinders).

    Draws ``_ENDPOINT_TRIES`` candidate pairs at once and takes the first clear one; if none is clear, the
    pair with the fewest offenders is used and the offending cylinders are removed.
    """
    starts = rng.uniform(arena.start_min_m, arena.start_max_m, size=(_ENDPOINT_TRIES, 3))
    goals = rng.uniform(arena.goal_min_m, arena.goal_max_m, size=(_ENDPOINT_TRIES, 3))
    if cyl.shape[0] == 0:
        return starts[0], goals[0], cyl

    clearance = arena.endpoint_clearance_m
    bad = (surface_gap_m(starts, cyl) < clearance) | (surface_gap_m(goals, cyl) < clearance)   # (T, K)
    k = int(np.argmin(bad.sum(axis=1)))
    return starts[k], goals[k], cyl[~bad[k]]


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """``(start, stop)`` of the longest run of True in a 1-D bool array (the first one on ties; (0, 0) if none)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    if edges.size == 0:
        return 0, 0
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def _pole_rows(cyl: np.ndarray, rows: PoleRowConfig, diameter_range_m: tuple[float, float], arena: ArenaConfig,
               rng: np.random.Generator) -> np.ndarray:
    """Replace ``rows.fraction`` of the cylinders (``rows.goal_fraction`` near the goal area, where larger) by
    rows of poles (see :class:`PoleRowConfig`).

    Rows are settled in a random order. Each is a straight line of poles centred on the cylinder it replaces,
    one diameter per row, neighbouring surfaces a drawn gap apart. Of its poles, only those with centres in
    the obstacle area and ``arena.min_gap_m`` from every other cylinder and settled pole count, and the row
    keeps the longest run of such consecutive poles; a run shorter than ``rows.min_poles`` leaves the
    original cylinder in place.

    Args:
        cyl: Shape: (K, 3) rows ``[x_m, y_m, radius_m]``, every pair already ``arena.min_gap_m`` apart.

    Returns:
        Shape: (K', 3), the cylinders not chosen followed by each row's poles (or its original cylinder).
    """
    share = np.full(len(cyl), rows.fraction)
    if rows.goal_fraction > rows.fraction:
        lo_goal = np.asarray(arena.goal_min_m[:2]) - rows.goal_margin_m
        hi_goal = np.asarray(arena.goal_max_m[:2]) + rows.goal_margin_m
        near_goal = np.all((cyl[:, :2] >= lo_goal) & (cyl[:, :2] <= hi_goal), axis=1)
        share[near_goal] = rows.goal_fraction
    chosen = np.flatnonzero(rng.random(len(cyl)) < share)
    if chosen.size == 0:
        return cyl
    chosen = rng.permutation(chosen)
    n = len(chosen)
    angle = rng.uniform(0.0, np.pi, n)
    length_m = rng.uniform(*rows.length_range_m, n)
    radius_m = 0.5 * rng.uniform(*diameter_range_m, n)
    gap_m = rng.uniform(*rows.gap_range_m, n)
    lo, hi = np.asarray(arena.obstacle_min_m), np.asarray(arena.obstacle_max_m)
    kept = np.ones(len(cyl), dtype=bool)
    kept[chosen] = False
    settled = [cyl[kept]]
    for k, i in enumerate(chosen):
        step_m = 2.0 * radius_m[k] + gap_m[k]
        poles = max(round((length_m[k] - 2.0 * radius_m[k]) / step_m) + 1, 1)
        along_m = (np.arange(poles) - 0.5 * (poles - 1)) * step_m
        centres = cyl[i, :2] + along_m[:, None] * np.array([np.cos(angle[k]), np.sin(angle[k])])
        ok = (clear_of_cylinders(centres, np.concatenate(settled), radius_m[k] + arena.min_gap_m)
              & np.all((centres >= lo) & (centres <= hi), axis=1))
        start, stop = _longest_run(ok)
        if stop - start >= rows.min_poles:
            settled.append(np.column_stack([centres[start:stop], np.full(stop - start, radius_m[k])]))
        else:
            settled.append(cyl[i:i + 1])
    return np.concatenate(settled)


def _layout(preset: str, radius_m: float, seed: int, arena: ArenaConfig, rows: PoleRowConfig | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One candidate layout: cylinders (K, 3), start (3,), goal (3,)."""
    spec = scene_preset(preset)
    # Child i of a SeedSequence depends on i only, so the fifth child (rows) leaves the other four unchanged.
    poisson_ss, diameter_ss, order_ss, endpoint_ss, rows_ss = np.random.SeedSequence(seed).spawn(5)
    engine = qmc.PoissonDisk(d=2, radius=radius_m, l_bounds=arena.obstacle_min_m, u_bounds=arena.obstacle_max_m,
                             rng=np.random.default_rng(poisson_ss))
    centres = _enforce_spacing(np.asarray(engine.fill_space(), dtype=np.float64).reshape(-1, 2), radius_m)
    low_m, high_m = spec.diameter_range_m
    radii = 0.5 * np.random.default_rng(diameter_ss).uniform(low_m, high_m, size=len(centres))
    order = np.random.default_rng(order_ss).permutation(len(centres))
    radii, keep = _fit_radii(centres, radii, order, arena.min_gap_m, 0.5 * low_m)
    cyl = np.column_stack([centres, radii])[keep]
    if rows is not None and rows.active:
        cyl = _pole_rows(cyl, rows, spec.diameter_range_m, arena, np.random.default_rng(rows_ss))
    start, goal, cyl = _place_endpoints(cyl, arena, np.random.default_rng(endpoint_ss))
    return cyl, start, goal


def generate_scene(preset: str, radius_m: float, seed: int, *, arena: ArenaConfig = DEFAULT_ARENA,
                   body_radius_m: float = AirframeConfig.body_radius_m, max_attempts: int = 50,
                   rows: PoleRowConfig | None = None) -> Scene:
    """Generate a solvable garage scene, deterministically.

    Centres come from Poisson-disk sampling (minimum spacing ``radius_m``) over the obstacle area, diameters
    uniformly from the preset's range; cylinders are then shrunk or dropped to keep ``arena.min_gap_m``
    between surfaces, start and goal are drawn with ``arena.endpoint_clearance_m`` clearance, and the layout
    must have a collision-free path (:func:`shortest_path`). Attempt ``k > 0`` uses ``derive_seed(seed, k)``.
    ``rows`` (a training-pool option) replaces some cylinders by rows of poles before start and goal are
    drawn; ``None`` or fraction 0 gives the same scene as without it.

    Raises:
        ConfigError: for an unknown preset (a ValueError).
        ValueError: for a non-positive or too small radius, a negative seed or bad attempt count.
        RuntimeError: if no solvable layout is found in ``max_attempts`` attempts.
    """
    scene_preset(preset)
    is_number = isinstance(radius_m, numbers.Real) and not isinstance(radius_m, bool)
    if not (is_number and math.isfinite(radius_m) and radius_m > 0):
        raise ValueError(f"radius_m must be a positive number, got {radius_m!r}")
    area_m2 = float(np.prod(np.subtract(arena.obstacle_max_m, arena.obstacle_min_m)))
    if area_m2 / radius_m**2 > _MAX_POISSON_POINTS:
        raise ValueError(f"radius_m={radius_m} is too small for the {area_m2:g} m^2 obstacle area")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if not (math.isfinite(body_radius_m) and body_radius_m > 0):
        raise ValueError(f"body_radius_m must be positive, got {body_radius_m!r}")
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    for attempt in range(max_attempts):
        cyl, start, goal = _layout(preset, float(radius_m), int(seed) if attempt == 0 else derive_seed(seed, attempt),
                                   arena, rows)
        length = shortest_path_length_m(cyl, start, goal, arena=arena, body_radius_m=body_radius_m)
        if length is not None:
            return Scene(cylinders_m=cyl, room_min_m=arena.room_min_m, room_max_m=arena.room_max_m,
                         start_m=tuple(start), goal_m=tuple(goal), preset=preset, radius_m=radius_m, seed=int(seed),
                         shortest_path_m=length, body_radius_m=body_radius_m,
                         min_altitude_m=arena.min_altitude_m).validate(f"{preset} scene (seed {seed})")
    raise RuntimeError(f"no solvable {preset} layout (radius {radius_m} m, seed {seed}) in {max_attempts} attempts")


def pool_radii_m(cfg: Config, count: int, seed: int) -> np.ndarray:
    """Poisson radius of each pool scene: draws from ``radius_range_m`` for the nominal preset without an
    explicit ``radius_m``, else ``cfg.scene.resolved_radius_m`` for all.

    Scene ``i``'s radius comes from its own generator (``derive_seed(seed, "pool-radius", i)``), so a pool's
    prefix does not depend on ``count``. Shape: (count,), metres.
    """
    sc = cfg.scene
    rng_range = sc.radius_range_m
    if rng_range is None or sc.radius_m is not None or sc.preset != "nominal":
        return np.full(int(count), cfg.scene.resolved_radius_m)
    lo, hi = rng_range
    return np.array([np.random.default_rng(derive_seed(seed, "pool-radius", i)).uniform(lo, hi)
                     for i in range(int(count))])


def generate_pool(cfg: Config, count: int, seed: int, *, progress: bool = False,
                  rows: PoleRowConfig | None = None) -> list[Scene]:
    """``count`` scenes of ``cfg.scene.preset``, each at its radius from :func:`pool_radii_m`; ``rows`` goes
    to :func:`generate_scene` for a ``rows.scene_share`` of them (scene ``i`` draws from its own generator).

    Scene ``i`` uses seed ``derive_seed(seed, "scene-pool", i)``, so pools are reproducible and a pool's
    prefix does not depend on ``count``. ``progress`` shows a rich progress bar on stderr.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ValueError(f"count must be an integer >= 0, got {count!r}")
    seeds = [derive_seed(seed, "scene-pool", i) for i in range(int(count))]
    radii = pool_radii_m(cfg, int(count), seed)
    with_rows = [rows is not None and rows.active
                 and np.random.default_rng(derive_seed(seed, "pool-rows", i)).random() < rows.scene_share
                 for i in range(int(count))]
    items: Any = list(zip(seeds, radii, with_rows))
    if progress:
        from rich.console import Console
        from rich.progress import track

        items = track(items, description=f"scenes ({cfg.scene.preset})", console=Console(stderr=True))
    return [generate_scene(cfg.scene.preset, float(r), s, arena=cfg.arena,
                           body_radius_m=cfg.airframe.body_radius_m, max_attempts=cfg.scene.max_attempts,
                           rows=rows if w else None)
            for s, r, w in items]
