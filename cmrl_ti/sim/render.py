"""Batched depth rendering of garages full of vertical cylinders (Taichi kernels over env, row, col).

Camera model (pinhole, square pixels):

- ``fx = fy = (W/2) / tan(hfov/2)``, ``cx = W/2``, ``cy = H/2``.
- Camera frame: x forward, y left, z up. Pixel (row i, col j), row 0 at the top and col 0 at the left, looks
  along ``d_c = (1, (cx - (j + 0.5)) / fx, (cy - (i + 0.5)) / fy)``.
- Camera-to-world rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)``; positive pitch tilts the view down.
- The value is z-depth (distance along the camera x axis, i.e. the ray parameter ``t`` of ``o + t R d_c``)
  of the first surface hit: cylinder, floor, ceiling or wall, clipped to ``max_range_m``.

Sampling:

- ``point``: one exact ray through each pixel centre.
- ``footprint`` (conservative): a cylinder is drawn into a pixel when it overlaps the pixel's footprint, a
  disc of radius ``0.7071 * t * |d_c| / fx`` around the central ray (the pixel's half diagonal), at the depth of
  the ray's closest approach to the cylinder. This models the min-reduction of a supersampled pixel: thin
  poles (1-2 cm, a quarter pixel at 4 m with 64 px) stay visible at low resolution, at the cost of drawing
  every silhouette up to half a pixel wider. Room surfaces are point sampled (they are never thin).

Cost does not grow with the room: a per-environment cull (range and horizontal field of view) keeps at most
``max_visible`` cylinders, sorted front to back, so each pixel stops at the first cylinder that cannot beat
its current depth.
"""

# No `from __future__ import annotations` here: Taichi reads kernel annotations as live objects.

import taichi as ti
import torch

from ..config import CameraConfig
from .scene_batch import SceneBatch
from .ti_funcs import wrap_angle

_VIS_FIELDS = 5  # per visible cylinder: [cx_rel_m, cy_rel_m, radius_m, near_key_m, centre_dist_sq_m2]
_FOOTPRINT_RADIUS_PX = 0.70711  # half the pixel diagonal


@ti.func
def camera_rotation(roll, pitch, yaw):
    """``Rz(yaw) Ry(pitch) Rx(roll)`` (camera/body to world)."""
    cr, sr = ti.cos(roll), ti.sin(roll)
    cp, sp = ti.cos(pitch), ti.sin(pitch)
    cy, sy = ti.cos(yaw), ti.sin(yaw)
    return ti.Matrix([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])



@ti.kernel
def _cull_kernel(
    cam_pos_w: ti.types.ndarray(dtype=ti.f32, ndim=2),
    cam_euler_rad: ti.types.ndarray(dtype=ti.f32, ndim=2),
    pool_cyl: ti.types.ndarray(dtype=ti.f32, ndim=3),
    pool_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
    env_scene: ti.types.ndarray(dtype=ti.i32, ndim=1),
    rot: ti.types.ndarray(dtype=ti.f32, ndim=2),
    vis: ti.types.ndarray(dtype=ti.f32, ndim=3),
    vis_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
    overflow: ti.types.ndarray(dtype=ti.i32, ndim=1),
    fx: ti.f32, cx: ti.f32, cy: ti.f32, width: ti.i32, height: ti.i32,
    max_range: ti.f32, footprint: ti.i32,
):
    cap = vis.shape[1]
    for e in range(cam_pos_w.shape[0]):
        R = camera_rotation(cam_euler_rad[e, 0], cam_euler_rad[e, 1], cam_euler_rad[e, 2])
        for a in ti.static(range(3)):
            for b in ti.static(range(3)):
                rot[e, a * 3 + b] = R[a, b]
        yaw = cam_euler_rad[e, 2]
        # Horizontal extent of the view from the image border (corners and edge midpoints).
        az_bound = 0.0
        ratio_bound = 1.0  # max |d_c| / |d_xy| over the border: footprint growth for steep rays
        norm_bound = 1.0   # max |d_c|: horizontal travel per unit z-depth is at most this
        for q in ti.static(range(8)):
            ju = (0.0, 0.5, 1.0, 1.0, 1.0, 0.5, 0.0, 0.0)[q]
            iv = (0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.5)[q]
            dc = ti.Vector([1.0, (cx - ju * width) / fx, (cy - iv * height) / fx])
            dw = R @ dc
            h = ti.sqrt(dw[0] * dw[0] + dw[1] * dw[1]) + 1e-6
            az_bound = ti.max(az_bound, ti.abs(wrap_angle(ti.atan2(dw[1], dw[0]) - yaw)))
            ratio_bound = ti.max(ratio_bound, dc.norm() / h)
            norm_bound = ti.max(norm_bound, dc.norm())
        ratio_bound *= 1.25
        s = env_scene[e]
        ox, oy = cam_pos_w[e, 0], cam_pos_w[e, 1]
        n = 0
        over = 0
        for k in range(pool_count[s]):
            dx = pool_cyl[s, k, 0] - ox
            dy = pool_cyl[s, k, 1] - oy
            r = pool_cyl[s, k, 2]
            c2 = dx * dx + dy * dy
            dist = ti.sqrt(c2)
            m = 0.0
            if footprint:
                m = _FOOTPRINT_RADIUS_PX * dist * ratio_bound / fx
            key = ti.max(dist - r - m, 0.0)
            visible = key <= max_range * norm_bound
            if visible and dist > r + m:
                half = ti.asin(ti.min((r + m) / dist, 1.0))
                visible = ti.abs(wrap_angle(ti.atan2(dy, dx) - yaw)) - half <= az_bound + 0.05
            if visible:
                # Insertion into the front-to-back list; when full, the farthest entry drops out.
                pos = n
                if n == cap:
                    over = 1
                    pos = cap - 1
                    if key >= vis[e, cap - 1, 3]:
                        pos = -1
                if pos >= 0:
                    while pos > 0:
                        if vis[e, pos - 1, 3] <= key:
                            break
                        for f in ti.static(range(_VIS_FIELDS)):
                            vis[e, pos, f] = vis[e, pos - 1, f]
                        pos -= 1
                    vis[e, pos, 0] = dx
                    vis[e, pos, 1] = dy
                    vis[e, pos, 2] = r
                    vis[e, pos, 3] = key
                    vis[e, pos, 4] = c2
                    if n < cap:
                        n += 1
        vis_count[e] = n
        overflow[e] = over


@ti.kernel
def _render_kernel(
    cam_pos_w: ti.types.ndarray(dtype=ti.f32, ndim=2),
    rot: ti.types.ndarray(dtype=ti.f32, ndim=2),
    vis: ti.types.ndarray(dtype=ti.f32, ndim=3),
    vis_count: ti.types.ndarray(dtype=ti.i32, ndim=1),
    depth_m: ti.types.ndarray(dtype=ti.f32, ndim=3),
    fx: ti.f32, cx: ti.f32, cy: ti.f32,
    room_min_x: ti.f32, room_min_y: ti.f32, room_min_z: ti.f32,
    room_max_x: ti.f32, room_max_y: ti.f32, room_max_z: ti.f32,
    max_range: ti.f32, footprint: ti.i32,
):
    inv_fx = 1.0 / fx
    for e, i in ti.ndrange(depth_m.shape[0], depth_m.shape[1]):
        # One row per thread iteration: the row's ray directions are base + u * R[:, 1].
        v = (cy - (ti.cast(i, ti.f32) + 0.5)) * inv_fx
        bx = rot[e, 0] + rot[e, 2] * v
        by = rot[e, 3] + rot[e, 5] * v
        bz = rot[e, 6] + rot[e, 8] * v
        r1x, r1y, r1z = rot[e, 1], rot[e, 4], rot[e, 7]
        ox, oy, oz = cam_pos_w[e, 0], cam_pos_w[e, 1], cam_pos_w[e, 2]
        count = vis_count[e]
        for j in range(depth_m.shape[2]):
            u = (cx - (ti.cast(j, ti.f32) + 0.5)) * inv_fx
            dx = bx + r1x * u
            dy = by + r1y * u
            dz = bz + r1z * u
            best = max_range
            # Room box (camera inside): the exit distance along each axis.
            if dx > 1e-9:
                best = ti.min(best, (room_max_x - ox) / dx)
            elif dx < -1e-9:
                best = ti.min(best, (room_min_x - ox) / dx)
            if dy > 1e-9:
                best = ti.min(best, (room_max_y - oy) / dy)
            elif dy < -1e-9:
                best = ti.min(best, (room_min_y - oy) / dy)
            if dz > 1e-9:
                best = ti.min(best, (room_max_z - oz) / dz)
            elif dz < -1e-9:
                best = ti.min(best, (room_min_z - oz) / dz)
            h2 = dx * dx + dy * dy
            if h2 > 1e-14:
                inv_h = 1.0 / ti.sqrt(h2)
                ux, uy = dx * inv_h, dy * inv_h
                # Footprint radius per metre of horizontal travel (0 for point sampling).
                grow = 0.0
                if footprint:
                    grow = _FOOTPRINT_RADIUS_PX * ti.sqrt(1.0 + u * u + v * v) * inv_h * inv_fx
                for n in range(count):
                    if vis[e, n, 3] * inv_h >= best:
                        break
                    ccx, ccy, r, c2 = vis[e, n, 0], vis[e, n, 1], vis[e, n, 2], vis[e, n, 4]
                    sc = ux * ccx + uy * ccy  # horizontal travel to the closest approach to the axis
                    inside = c2 <= r * r
                    if sc > 0.0 or inside:
                        rho2 = ti.max(c2 - sc * sc, 0.0)
                        rr = r + grow * ti.max(sc, 0.0)
                        if rho2 < rr * rr:
                            s = sc - ti.sqrt(ti.max(r * r - rho2, 0.0))
                            if inside:
                                s = 0.0
                            best = ti.min(best, ti.max(s, 0.0) * inv_h)
            depth_m[e, i, j] = ti.min(best, max_range)


class DepthRenderer:
    """Renders ``(N, H, W)`` float32 depth in metres for N cameras into a tensor it owns.

    Args:
        camera: Camera configuration (resolution, FOV, range, sampling, noise).
        num_envs: Number of cameras N.
        device: Torch device of every buffer (must match the Taichi arch chosen in ``runtime.init``).
        max_visible: Cylinders kept per camera after culling (front to back).
    """

    def __init__(self, camera: CameraConfig, num_envs: int, device: "torch.device | str" = "cpu",
                 max_visible: int = 128) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.camera = camera
        self.num_envs = num_envs
        self.device = torch.device(device)
        f32 = dict(dtype=torch.float32, device=self.device)
        i32 = dict(dtype=torch.int32, device=self.device)
        self.depth_m = torch.zeros((num_envs, camera.height_px, camera.width_px), **f32)
        """Last rendered depth. Shape: (N, H, W), metres."""
        self._rot = torch.zeros((num_envs, 9), **f32)
        self._vis = torch.zeros((num_envs, max_visible, _VIS_FIELDS), **f32)
        self.vis_count = torch.zeros((num_envs,), **i32)
        """Cylinders that survived culling per camera. Shape: (N,)."""
        self.overflow = torch.zeros((num_envs,), **i32)
        """1 where more than ``max_visible`` cylinders were in view (the farthest were dropped). Shape: (N,)."""

    def render(self, cam_pos_w: torch.Tensor, cam_euler_rad: torch.Tensor, scenes: SceneBatch,
               env_scene: torch.Tensor, generator: "torch.Generator | None" = None) -> torch.Tensor:
        """Render every camera.

        Args:
            cam_pos_w: Camera positions in the world frame. Shape: (N, 3), metres.
            cam_euler_rad: ``[roll, pitch, yaw]`` of camera-to-world. Shape: (N, 3), radians.
            scenes: The scene pool.
            env_scene: Pool index of each camera's scene. Shape: (N,), int32.
            generator: Torch generator for the noise model (only used when noise is enabled).

        Returns:
            ``self.depth_m``, shape (N, H, W), float32 metres.
        """
        n = self.num_envs
        for name, t, shape in (("cam_pos_w", cam_pos_w, (n, 3)), ("cam_euler_rad", cam_euler_rad, (n, 3))):
            if tuple(t.shape) != shape or t.dtype != torch.float32 or not t.is_contiguous():
                raise ValueError(f"{name} must be a contiguous float32 tensor of shape {shape}, "
                                 f"got {tuple(t.shape)} {t.dtype}")
        if tuple(env_scene.shape) != (n,) or env_scene.dtype != torch.int32:
            raise ValueError(f"env_scene must be int32 of shape ({n},), got {tuple(env_scene.shape)} {env_scene.dtype}")
        cam = self.camera
        fx = float(cam.focal_px)
        footprint = 1 if cam.sampling == "footprint" else 0
        _cull_kernel(cam_pos_w, cam_euler_rad, scenes.cylinders_m, scenes.counts, env_scene, self._rot, self._vis,
                     self.vis_count, self.overflow, fx, cam.width_px / 2.0, cam.height_px / 2.0, cam.width_px,
                     cam.height_px, float(cam.max_range_m), footprint)
        lo, hi = scenes.room_min_m, scenes.room_max_m
        _render_kernel(cam_pos_w, self._rot, self._vis, self.vis_count, self.depth_m, fx, cam.width_px / 2.0,
                       cam.height_px / 2.0, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2], float(cam.max_range_m),
                       footprint)
        if cam.noise.enabled:
            apply_depth_noise(self.depth_m, cam, generator)
        return self.depth_m


def apply_depth_noise(depth_m: torch.Tensor, camera: CameraConfig, generator: "torch.Generator | None") -> None:
    """In place: Gaussian noise with ``sigma = base + quadratic * d^2``, then dropped pixels set to 0.

    Zero is what real depth cameras report for invalid pixels; downstream preprocessing treats it as invalid.
    """
    noise = camera.noise
    sigma = noise.sigma_base_m + noise.sigma_quadratic_per_m * depth_m * depth_m
    eps = torch.randn(depth_m.shape, generator=generator, device=depth_m.device, dtype=depth_m.dtype)
    depth_m.add_(eps * sigma).clamp_(0.0, camera.max_range_m)
    if noise.dropout_prob > 0:
        drop = torch.rand(depth_m.shape, generator=generator, device=depth_m.device) < noise.dropout_prob
        depth_m.masked_fill_(drop, 0.0)
