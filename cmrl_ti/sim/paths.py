"""Shortest collision-free path through a garage: the solvability check and the path-excess reference.

Dijkstra on an 8-connected occupancy grid (cylinders and walls inflated by the body radius), then the grid
polyline is shortened with exact segment-versus-circle line-of-sight checks (corner cutting, then pulling the
vertices taut). The result is an upper bound on the true shortest length, within about 1 % of a 4x finer grid;
solvability is decided on the grid, so a gap within about one cell of the body width can be misjudged.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from cmrl_ti.config import ArenaConfig


@functools.lru_cache(maxsize=4)
def _grid_graph(nx: int, ny: int, dx_m: float, dy_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR arrays (indices, indptr, weights_m) of the full 8-connected nx x ny grid; node = ix * ny + iy.

    Built once per grid shape; each query only masks edges into blocked cells (weight inf).
    """
    ox = np.array([-1, -1, -1, 0, 0, 1, 1, 1])
    oy = np.array([-1, 0, 1, -1, 1, -1, 0, 1])  # increasing flat offsets: indices come out sorted per row
    ix, iy = np.divmod(np.arange(nx * ny), ny)
    jx, jy = ix[:, None] + ox, iy[:, None] + oy
    valid = (jx >= 0) & (jx < nx) & (jy >= 0) & (jy < ny)
    indices = (jx * ny + jy)[valid].astype(np.int32)
    weights = np.broadcast_to(np.hypot(ox * dx_m, oy * dy_m), valid.shape)[valid].astype(np.float64)
    indptr = np.zeros(nx * ny + 1, dtype=np.int32)
    np.cumsum(valid.sum(axis=1), out=indptr[1:])
    for array in (indices, indptr, weights):
        array.setflags(write=False)                                   # shared by every query via the cache
    return indices, indptr, weights


def _visible(p: np.ndarray, q: np.ndarray, cyl: np.ndarray, inflate_m: float) -> np.ndarray:
    """Which segments p -> q stay outside every cylinder inflated by ``inflate_m``.

    Shape: p (2,) or (M, 2), q (M, 2) -> (M,) bool.
    """
    if cyl.shape[0] == 0:
        return np.ones(q.shape[0], dtype=bool)
    p = np.broadcast_to(p, q.shape)
    seg = q - p                                                       # (M, 2)
    rel = cyl[None, :, :2] - p[:, None, :]                            # (M, K, 2)
    len2 = np.maximum(np.einsum("md,md->m", seg, seg), 1e-300)
    t = np.clip(np.einsum("mkd,md->mk", rel, seg) / len2[:, None], 0.0, 1.0)  # closest-point parameter
    dist2 = ((t[..., None] * seg[:, None, :] - rel) ** 2).sum(-1)
    return np.all(dist2 >= (cyl[:, 2] + inflate_m) ** 2, axis=1)


def _grid_path(cyl: np.ndarray, xy0: np.ndarray, xy1: np.ndarray, arena: ArenaConfig,
               body_m: float) -> np.ndarray | None:
    """Cell-centre polyline from Dijkstra on the 8-connected occupancy grid, or None. Shape: (M, 2)."""
    lo, hi = np.array(arena.room_min_m[:2]), np.array(arena.room_max_m[:2])
    n = np.maximum(np.ceil((hi - lo) / arena.path_grid_m - 1e-9).astype(int), 3)
    d = (hi - lo) / n
    xs, ys = lo[0] + (np.arange(n[0]) + 0.5) * d[0], lo[1] + (np.arange(n[1]) + 0.5) * d[1]
    free = np.ones((n[0], n[1]), dtype=bool)
    free[(xs < lo[0] + body_m) | (xs > hi[0] - body_m), :] = False    # walls inflated by the body radius
    free[:, (ys < lo[1] + body_m) | (ys > hi[1] - body_m)] = False
    for cx, cy, r in cyl:
        reach = r + body_m
        i0, i1 = np.searchsorted(xs, [cx - reach, cx + reach])
        j0, j1 = np.searchsorted(ys, [cy - reach, cy + reach])
        if i0 < i1 and j0 < j1:
            disk = (xs[i0:i1, None] - cx) ** 2 + (ys[None, j0:j1] - cy) ** 2 <= reach * reach
            free[i0:i1, j0:j1] &= ~disk
    s = np.clip(((xy0 - lo) / d).astype(int), 0, n - 1)
    g = np.clip(((xy1 - lo) / d).astype(int), 0, n - 1)
    if not (free[s[0], s[1]] and free[g[0], g[1]]):
        return None
    indices, indptr, weights = _grid_graph(int(n[0]), int(n[1]), float(d[0]), float(d[1]))
    data = np.where(free.ravel()[indices], weights, np.inf)
    graph = csr_matrix((data, indices, indptr), shape=(free.size, free.size), copy=False)
    source, target = int(s[0] * n[1] + s[1]), int(g[0] * n[1] + g[1])
    dist, pred = dijkstra(graph, directed=True, indices=source, return_predecessors=True)
    if not np.isfinite(dist[target]):
        return None
    nodes = [target]
    while nodes[-1] != source:
        nodes.append(int(pred[nodes[-1]]))
    ix, iy = np.divmod(np.array(nodes[::-1]), n[1])
    return np.column_stack([xs[ix], ys[iy]])


def _string_pull(poly: np.ndarray, cyl: np.ndarray, inflate_m: float) -> np.ndarray:
    """Greedy shortcutting: from each anchor jump to the farthest vertex in exact line of sight. Shape: (M, 2)."""
    keep, a = [0], 0
    while a < len(poly) - 1:
        hits = np.flatnonzero(_visible(poly[a], poly[a + 1:], cyl, inflate_m))
        a = a + 1 + (int(hits[-1]) if hits.size else 0)
        keep.append(a)
    return poly[keep]


def _relax(poly: np.ndarray, cyl: np.ndarray, inflate_m: float, subdivisions: int = 4, rounds: int = 20) -> np.ndarray:
    """Pull a collision-free polyline taut: subdivide it, then move vertices toward their neighbours' midpoint.

    Red-black sweeps (odd, then even vertices) keep each vertex's neighbours fixed while it moves, and a move
    is kept only if both new segments are in exact line of sight, so the result stays collision-free and
    never gets longer; rejected vertices halve their step. Vertices inside the (convex) room stay inside.
    Shape: (M, 2) -> (M', 2).
    """
    frac = np.arange(1, subdivisions + 1) / subdivisions
    seg = np.diff(poly, axis=0)
    pts = np.vstack([poly[:1], (poly[:-1, None, :] + frac[None, :, None] * seg[:, None, :]).reshape(-1, 2)])
    step = np.ones(len(pts))
    for _ in range(rounds):
        moved = 0.0
        for first in (1, 2):
            i = np.arange(first, len(pts) - 1, 2)
            if i.size == 0:
                continue
            cand = pts[i] + step[i, None] * (0.5 * (pts[i - 1] + pts[i + 1]) - pts[i])
            ok = _visible(pts[i - 1], cand, cyl, inflate_m) & _visible(cand, pts[i + 1], cyl, inflate_m)
            if ok.any():
                moved = max(moved, float(np.abs(cand[ok] - pts[i[ok]]).max()))
            pts[i[ok]] = cand[ok]
            step[i] = np.where(ok, np.minimum(1.0, 1.5 * step[i]), 0.5 * step[i])
        if moved < 1e-6:
            break
    return pts


def shortest_path(cylinders_m: np.ndarray, start_m, goal_m, *, arena: ArenaConfig,
                  body_radius_m: float) -> tuple[float, np.ndarray] | None:
    """Shortest collision-free path from start to goal around the inflated cylinders, or None.

    Cylinders are inflated by ``body_radius_m`` and the walls moved in by it. If the straight segment is free
    the answer is exact. Otherwise Dijkstra runs on an 8-connected occupancy grid of the room (cell
    ``arena.path_grid_m``, a cell blocked when its centre lies within radius + body radius of an axis). An
    8-connected grid path overestimates the Euclidean length by up to ~8 %, so it is then string-pulled and
    relaxed (:func:`_relax`) with exact segment-versus-circle line-of-sight checks. The result is the length
    of a truly collision-free polyline, an upper bound that measured within ~0.1-0.3 % of the analytic
    tangent-arc length around one cylinder and within ~1 % of a 4x finer, fully relaxed reference (the
    residual comes from Dijkstra picking a slightly worse route when two differ by less than the grid bias).
    Solvability itself is decided on the grid, so a gap within about one cell of the body diameter may be
    misjudged; generated scenes keep ``arena.min_gap_m`` between surfaces, far above that.

    Args:
        cylinders_m: Shape: (K, 3) rows ``[x_m, y_m, radius_m]``.
        start_m: Start ``(x, y, z)``.
        goal_m: Goal ``(x, y, z)``.
        arena: Room bounds and grid cell size.
        body_radius_m: Vehicle radius used to inflate obstacles and walls.

    Returns:
        ``(length_m, polyline)`` with ``length_m = sqrt(L_xy^2 + dz^2)`` and the horizontal polyline of shape
        (M, 2) from start to goal; None if no path exists or start/goal is inside an inflated obstacle.
    """
    cyl = np.asarray(cylinders_m, dtype=np.float64)
    cyl = cyl.reshape(0, 3) if cyl.size == 0 else cyl
    if cyl.ndim != 2 or cyl.shape[1] != 3:
        raise ValueError(f"cylinders_m: expected shape (K, 3), got {cyl.shape}")
    start, goal = np.asarray(start_m, dtype=np.float64), np.asarray(goal_m, dtype=np.float64)
    if start.shape != (3,) or goal.shape != (3,):
        raise ValueError(f"start_m and goal_m must have shape (3,), got {start.shape} and {goal.shape}")
    if not (body_radius_m >= 0 and math.isfinite(body_radius_m)):
        raise ValueError(f"body_radius_m must be finite and >= 0, got {body_radius_m}")
    lo = np.array(arena.room_min_m[:2]) + body_radius_m
    hi = np.array(arena.room_max_m[:2]) - body_radius_m
    ends = np.stack([start[:2], goal[:2]])
    if not (np.all(ends >= lo) and np.all(ends <= hi)):
        return None
    if cyl.shape[0] and not np.all(np.hypot(*(ends[:, None] - cyl[None, :, :2]).transpose(2, 0, 1))
                                   >= cyl[:, 2] + body_radius_m):
        return None
    if _visible(ends[0], ends[1:], cyl, body_radius_m)[0]:
        poly = ends
    else:
        grid = _grid_path(cyl, ends[0], ends[1], arena, body_radius_m)
        if grid is None:
            return None
        poly = _string_pull(np.vstack([ends[:1], grid, ends[1:]]), cyl, body_radius_m)
        poly = _string_pull(_relax(poly, cyl, body_radius_m), cyl, body_radius_m)
    length_xy = float(np.hypot(*np.diff(poly, axis=0).T).sum())
    return math.hypot(length_xy, goal[2] - start[2]), poly


def shortest_path_length_m(cylinders_m: np.ndarray, start_m, goal_m, *, arena: ArenaConfig,
                           body_radius_m: float) -> float | None:
    """Length of :func:`shortest_path` in metres, or None when no collision-free path exists."""
    result = shortest_path(cylinders_m, start_m, goal_m, arena=arena, body_radius_m=body_radius_m)
    return None if result is None else result[0]


# ----------------------------------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------------------------------
