"""Frame conventions shared by the torch side: world x across the garage, y along it, z up; body and camera
x forward, y left, z up; body-to-world rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""

from __future__ import annotations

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
