"""Plain vectorised torch implementation of the camera model, the oracle for the Taichi renderer.

Brute force on purpose: every ray against every cylinder of the scene, no culling, no early exit, point
sampling only. Tests compare the Taichi kernels against it; ``cmrl bench sim`` reports its speed beside
the kernels' so the gain is measured in the same run.
"""

from __future__ import annotations

import torch

from ..config import CameraConfig
from .frames import rotation_matrices

__all__ = ["camera_rays", "render_reference", "rotation_matrices"]


def camera_rays(camera: CameraConfig, device: torch.device | str = "cpu") -> torch.Tensor:
    """Camera-frame ray directions ``(1, (cx - j - 0.5)/fx, (cy - i - 0.5)/fy)``. Shape: (H, W, 3)."""
    fx = camera.focal_px
    j = torch.arange(camera.width_px, dtype=torch.float64, device=device) + 0.5
    i = torch.arange(camera.height_px, dtype=torch.float64, device=device) + 0.5
    u = (camera.width_px / 2.0 - j) / fx
    v = (camera.height_px / 2.0 - i) / fx
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([torch.ones_like(uu), uu, vv], -1)


def render_reference(camera: CameraConfig, cam_pos_w: torch.Tensor, cam_euler_rad: torch.Tensor,
                     cylinders_m: torch.Tensor, counts: torch.Tensor, room_min_m, room_max_m) -> torch.Tensor:
    """Point-sampled z-depth for N cameras, each with its own padded cylinder list.

    Args:
        camera: Camera configuration (sampling is ignored: always point sampling).
        cam_pos_w: Camera positions. Shape: (N, 3), metres.
        cam_euler_rad: ``[roll, pitch, yaw]``. Shape: (N, 3), radians.
        cylinders_m: ``[x_m, y_m, radius_m]`` per camera. Shape: (N, K, 3).
        counts: Valid cylinders per camera. Shape: (N,).
        room_min_m, room_max_m: Room corners, 3 floats each.

    Returns:
        Depth in metres, clipped to ``camera.max_range_m``. Shape: (N, H, W), float32.
    """
    dev = cam_pos_w.device
    f64 = dict(dtype=torch.float64, device=dev)
    o = cam_pos_w.to(**f64)
    d = torch.einsum("nab,hwb->nhwa", rotation_matrices(cam_euler_rad.to(**f64)), camera_rays(camera, dev))
    lo = torch.tensor(room_min_m, **f64)
    hi = torch.tensor(room_max_m, **f64)
    # Room: exit distance of the box along each axis, for rays starting inside it.
    bound = torch.where(d > 0, hi, lo)
    with torch.no_grad():
        t_axes = torch.where(d.abs() > 1e-12, (bound - o[:, None, None, :]) / d, torch.inf)
    best = t_axes.min(-1).values
    # Cylinders: |o_xy + t d_xy - c|^2 = r^2, smallest non-negative root.
    cyl = cylinders_m.to(**f64)
    valid = torch.arange(cyl.shape[1], device=dev)[None, :] < counts[:, None].to(dev)
    rel = cyl[:, :, :2] - o[:, None, :2]                                   # (N, K, 2)
    dxy = d[..., :2]                                                       # (N, H, W, 2)
    a = (dxy * dxy).sum(-1)[..., None]                                     # (N, H, W, 1)
    b = torch.einsum("nhwc,nkc->nhwk", dxy, rel)                            # d . c
    c = ((rel * rel).sum(-1) - cyl[:, :, 2] ** 2)[:, None, None, :]         # |c|^2 - r^2
    disc = b * b - a * c
    t = (b - disc.clamp_min(0).sqrt()) / a.clamp_min(1e-18)
    inside = (c < 0).expand_as(t)
    hit = valid[:, None, None, :] & (disc >= 0) & ((t >= 0) | inside)
    t = torch.where(inside, torch.zeros_like(t), t)
    t_cyl = torch.where(hit, t, torch.full_like(t, torch.inf)).min(-1).values if cyl.shape[1] else best
    return torch.minimum(torch.minimum(best, t_cyl), torch.tensor(camera.max_range_m, **f64)).to(torch.float32)


class ReferenceRenderer:
    """Drop-in stand-in for :class:`~cmrl_ti.sim.render.DepthRenderer` built on :func:`render_reference`
    (point sampling, processed in chunks of ``chunk`` cameras to bound memory). Used by benchmarks.
    """

    def __init__(self, camera: CameraConfig, num_envs: int, device: torch.device | str = "cpu",
                 chunk: int = 16) -> None:
        self.camera = camera
        self.chunk = chunk
        self.depth_m = torch.zeros((num_envs, camera.height_px, camera.width_px), device=device)

    def render(self, cam_pos_w, cam_euler_rad, scenes, env_scene, generator=None) -> torch.Tensor:
        """Same contract as ``DepthRenderer.render`` (noise is not modelled)."""
        idx = env_scene.long()
        for a in range(0, len(idx), self.chunk):
            sl = slice(a, a + self.chunk)
            self.depth_m[sl] = render_reference(self.camera, cam_pos_w[sl], cam_euler_rad[sl],
                                                scenes.cylinders_m[idx[sl]], scenes.counts[idx[sl]],
                                                scenes.room_min_m, scenes.room_max_m)
        return self.depth_m
