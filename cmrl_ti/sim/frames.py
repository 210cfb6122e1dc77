"""Frame and unit conventions: world x across the garage, y along it, z up; body and camera x forward, y left,
z up; body-to-world rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)``; depth images as uint16 millimetres on the wire
and on disk, float32 metres everywhere else.
"""

from __future__ import annotations

import numpy as np
import torch


def rotation_matrices(euler_rad: torch.Tensor) -> torch.Tensor:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` for ``[roll, pitch, yaw]``. Shape: (N, 3) -> (N, 3, 3)."""
    r, p, y = euler_rad.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    return torch.stack([
        torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        torch.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


def euler_to_wxyz(euler_rad: np.ndarray) -> np.ndarray:
    """``[roll, pitch, yaw]`` (R = Rz Ry Rx) -> unit quaternion ``[w, x, y, z]``. Shape: (N, 3) -> (N, 4)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("ZYX", np.asarray(euler_rad, np.float64)[:, ::-1]).as_quat()
    return q[:, [3, 0, 1, 2]]


MM_PER_M = 1000.0
"""Depth images travel and are stored as uint16 millimetres (0 = no reading, at most 65.535 m)."""


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres, rounded to nearest in float32 (the renderer's precision, so a recorded
    dataset is reproducible bit for bit); NaN, infinite and non-positive -> 0, clipped at 65535.
    """
    d = np.asarray(depth_m, np.float32)
    d = np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0))
    return np.clip(np.rint(d * np.float32(MM_PER_M)), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def depth_from_mm(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres -> float32 metres (0 stays 0: no reading)."""
    return np.asarray(depth_mm, np.float32) / np.float32(MM_PER_M)
