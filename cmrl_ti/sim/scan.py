"""Ground-truth 2-D range scans around the drone: a target for a memory that keeps what left the camera's view.

The camera sees 70 degrees; a cylinder passed on the side leaves the frame within a few steps. A scan divides
the horizontal plane around the drone into ``bins`` equal sectors in the yaw frame (sector 0 centred on the
heading, sector ``b`` on ``2 pi b / bins`` counter-clockwise, to the left) and gives, for each, the distance to
the nearest surface in it, cylinder or garage wall (:func:`sector_scan_m`). The cylinders are vertical and span
the garage's height, so the plane through the drone is the whole geometry. Sectors rather than single rays: a
ray through a field of 10-50 cm poles hits one or misses it by a few centimetres, a target no memory can
predict (E52 in ``docs/experiments.md``), while the nearest pole in a sector is what a detour needs. Only the
representation stage uses scans, as a training target (``represent.memory.scan_bins``); no policy input is
ever a ground-truth scan.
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


def sector_scan_m(pos_xy_m: torch.Tensor, yaw_rad: torch.Tensor, cylinders_m: torch.Tensor, counts: torch.Tensor,
                  room_min_m, room_max_m, *, bins: int, max_range_m: float, wall_rays: int = 8) -> torch.Tensor:
    """Distance to the nearest surface within each of ``bins`` sectors, clipped to ``max_range_m``.

    A cylinder counts in every sector its angular extent (``asin(r / d)`` either side of its centre's bearing)
    overlaps, at the distance of its nearest point, ``d - r``; the walls are sampled with ``wall_rays`` rays
    spread over each sector (:func:`range_scan_m`). Arguments as :func:`range_scan_m`.

    Returns:
        Shape: (N, bins), m; 0 in every sector from inside a cylinder.
    """
    n, k = cylinders_m.shape[:2]
    width = 2.0 * math.pi / bins
    # wall_rays rays per sector, centred on it: ray i of sector b at b * width + width * ((i + 0.5) / R - 0.5)
    first_ray = yaw_rad + width * (0.5 / wall_rays - 0.5)
    t_wall = range_scan_m(pos_xy_m, first_ray, cylinders_m.new_zeros((n, 0, 3)), counts.new_zeros(n), room_min_m,
                          room_max_m, bins=bins * wall_rays, max_range_m=max_range_m).reshape(n, bins, wall_rays)
    t_wall = t_wall.amin(-1)
    if k == 0:
        return t_wall
    f = cylinders_m[:, :, :2] - pos_xy_m[:, None, :]  # (N, K, 2)
    dist = f.norm(dim=-1)
    r = cylinders_m[:, :, 2]
    near = (dist - r).clamp_min(0.0)
    half = torch.asin((r / dist.clamp_min(1e-6)).clamp(max=1.0))  # pi/2 from inside or touching
    bearing = torch.atan2(f[..., 1], f[..., 0]) - yaw_rad[:, None]
    gap = bearing[:, None, :] - scan_angles_rad(bins, pos_xy_m.device)[None, :, None]  # (N, B, K)
    gap = torch.remainder(gap + math.pi, 2.0 * math.pi) - math.pi
    inside = (dist <= r)[:, None, :]
    valid = (torch.arange(k, device=pos_xy_m.device)[None, None, :] < counts.view(n, 1, 1)) & (
        inside | (gap.abs() <= half[:, None, :] + width / 2))
    t_cyl = torch.where(valid, near[:, None, :].expand_as(gap), torch.full_like(gap, float("inf"))).amin(-1)
    return torch.minimum(t_wall, t_cyl).clamp(max=float(max_range_m))


def world_scan_m(world, *, bins: int, max_range_m: float) -> torch.Tensor:
    """:func:`sector_scan_m` of every environment of a :class:`~cmrl_ti.sim.world.World`. Shape: (N, bins), m."""
    scenes = world.scenes
    ids = world.env_scene.long()
    return sector_scan_m(world.pos_w[:, :2], world.yaw_rad, scenes.cylinders_m[ids], scenes.counts[ids],
                         scenes.room_min_m, scenes.room_max_m, bins=bins, max_range_m=max_range_m)
