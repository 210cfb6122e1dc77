"""Ground-truth 2-D range scans around the drone: a target for a memory that keeps what left the camera's view.

The camera sees 70 degrees; a cylinder passed on the side leaves the frame within a few steps. A scan is the
distance from the drone to the nearest surface (cylinder or garage wall) along ``bins`` horizontal rays spread
evenly over 360 degrees, in the yaw frame: bin 0 points along the heading, bin ``b`` at ``2 pi b / bins``
counter-clockwise (to the left). The cylinders are vertical and span the garage's height, so the horizontal
plane through the drone is the whole geometry. Only the representation stage uses scans, as a training target
(``represent.memory.scan_bins``); no policy input is ever a ground-truth scan.
"""

from __future__ import annotations

import math

import torch


def scan_angles_rad(bins: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Ray directions relative to the heading. Shape: (bins,), rad, counter-clockwise from 0."""
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    return torch.arange(bins, dtype=torch.float32, device=device) * (2.0 * math.pi / bins)


def mirror_scan(scan: torch.Tensor) -> torch.Tensor:
    """The scan of the left-right mirrored world (bin ``b`` -> bin ``-b mod bins``). Shape: (..., bins)."""
    return torch.roll(scan.flip(-1), 1, dims=-1)


def range_scan_m(pos_xy_m: torch.Tensor, yaw_rad: torch.Tensor, cylinders_m: torch.Tensor, counts: torch.Tensor,
                 room_min_m, room_max_m, *, bins: int, max_range_m: float) -> torch.Tensor:
    """Distance to the nearest cylinder or wall along each ray, clipped to ``max_range_m``.

    Args:
        pos_xy_m: Drone positions. Shape: (N, 2), m.
        yaw_rad: Headings. Shape: (N,), rad.
        cylinders_m: ``[x, y, radius]`` per cylinder of each drone's scene, padded rows ignored. Shape: (N, K, 3).
        counts: Valid cylinders per drone. Shape: (N,).
        room_min_m, room_max_m: The garage's corners (at least x and y).
        bins: Rays over 360 degrees.
        max_range_m: Range where a ray without a hit ends.

    Returns:
        Shape: (N, bins), m; 0 along rays from inside a cylinder.
    """
    n, k = cylinders_m.shape[:2]
    ang = yaw_rad[:, None] + scan_angles_rad(bins, pos_xy_m.device)[None, :]  # (N, B)
    d = torch.stack([torch.cos(ang), torch.sin(ang)], dim=-1)  # (N, B, 2)
    # walls: the ray leaves the box [min, max] in x and y
    lo = torch.tensor([room_min_m[0], room_min_m[1]], dtype=pos_xy_m.dtype, device=pos_xy_m.device)
    hi = torch.tensor([room_max_m[0], room_max_m[1]], dtype=pos_xy_m.dtype, device=pos_xy_m.device)
    p = pos_xy_m[:, None, :]
    safe = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t_wall = torch.where(d > 0, (hi - p) / safe, (lo - p) / safe)
    t_wall = torch.where(d.abs() < 1e-9, torch.full_like(d, float("inf")), t_wall).amin(-1).clamp_min(0.0)
    # cylinders: nearest root of |p + t d - c| = r with t >= 0 (0 from inside)
    f = cylinders_m[:, None, :, :2] - p[:, :, None, :]  # (N, 1, K, 2)
    r = cylinders_m[:, None, :, 2]
    t_ca = (f * d[:, :, None, :]).sum(-1)  # (N, B, K)
    miss2 = (f * f).sum(-1) - t_ca**2
    half = torch.sqrt((r**2 - miss2).clamp_min(0.0))
    inside = (f * f).sum(-1) <= r**2
    t_hit = torch.where(inside, torch.zeros_like(t_ca), t_ca - half)
    valid = (torch.arange(k, device=pos_xy_m.device)[None, None, :] < counts.view(n, 1, 1)) & (
        inside | ((miss2 <= r**2) & (t_hit >= 0)))
    t_cyl = torch.where(valid, t_hit, torch.full_like(t_hit, float("inf"))).amin(-1) if k else t_wall
    return torch.minimum(t_wall, t_cyl).clamp(max=float(max_range_m))


def world_scan_m(world, *, bins: int, max_range_m: float) -> torch.Tensor:
    """:func:`range_scan_m` of every environment of a :class:`~cmrl_ti.sim.world.World`. Shape: (N, bins), m."""
    scenes = world.scenes
    ids = world.env_scene.long()
    return range_scan_m(world.pos_w[:, :2], world.yaw_rad, scenes.cylinders_m[ids], scenes.counts[ids],
                        scenes.room_min_m, scenes.room_max_m, bins=bins, max_range_m=max_range_m)
