"""Where flights may start and end: the one clearance test.

A point is *clear* of the cylinders when its horizontal distance to every cylinder surface is at least the
clearance (:func:`surface_gap_m`; its torch twin :func:`surface_gap_m_torch` serves the batched world). Scene
generation, scene validation, the evaluation protocol and the training world's endpoint draws all use it.
:func:`cmrl_ti.sim.plans.draw_endpoints` draws a layout's start/goal pairs with it.
"""

from __future__ import annotations

import numpy as np
import torch


def surface_gap_m(points_m: np.ndarray, cylinders_m: np.ndarray) -> np.ndarray:
    """Horizontal distance from each point to each cylinder surface (negative inside).

    Shapes: points (P, 2 or 3) metres, cylinders (K, 3) as (x, y, radius) -> (P, K).
    """
    points_m = np.asarray(points_m, np.float64).reshape(len(points_m), -1)
    cyl = np.asarray(cylinders_m, np.float64).reshape(-1, 3)
    return np.hypot(points_m[:, None, 0] - cyl[None, :, 0], points_m[:, None, 1] - cyl[None, :, 1]) - cyl[None, :, 2]


def clear_of_cylinders(points_m: np.ndarray, cylinders_m: np.ndarray, clearance_m: float) -> np.ndarray:
    """Whether each point keeps ``clearance_m`` to every cylinder surface. Shape: (P,) bool."""
    gap = surface_gap_m(points_m, cylinders_m)
    return gap.min(axis=1, initial=np.inf) >= clearance_m


def surface_gap_m_torch(points_m: torch.Tensor, cylinders_m: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """:func:`surface_gap_m` for batches of scenes; padded cylinders (``valid`` False) are infinitely far.

    Shapes: points (M, C, 2 or 3), cylinders (M, K, 3), valid (M, K) bool -> (M, C, K).
    """
    gap = torch.cdist(points_m[..., :2], cylinders_m[..., :2]) - cylinders_m[:, None, :, 2]
    return torch.where(valid[:, None, :], gap, torch.inf)
