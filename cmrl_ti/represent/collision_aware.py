"""Collision-aware (CA) depth images (paper Section 3.1): edges -> 3-D -> inflated by the UAV -> fused.

The processing reads depth images alone (no scene geometry), so it applies to rendered and to real camera
frames alike. Batched over ``(N, H, W)`` float32 metres on the runtime's torch device; the camera model is the
renderer's (``sim/render.py``): pixel (i, j) looks along ``d = (1, (cx - (j + 0.5)) / f, (cy - (i + 0.5)) / f)``
and its value is the z-depth ``t``, so the surface point is ``P = t d``.

Stages and the choices made in each:

1. **Validity.** A pixel is invalid when it is 0, negative or NaN (what real cameras report). Values above
   ``max_range_m`` (+inf included) are clipped to the range: valid and "far".
2. **Edges.** OpenCV Canny (``canny_low`` / ``canny_high``; OpenCV defaults: 3 x 3 Sobel, L1 gradient) on the
   depth scaled to uint8 over ``[0, max_range]``; a straight step of ``k`` levels has a Sobel magnitude of
   ``4 k``, so with 50 / 30 over 10 m an edge starts at a step of about 0.5 m and continues down to 0.3 m
   (a pole 0.3 m in front of a wall is not an edge). Invalid pixels read as *far*: each takes the farthest valid
   depth of its 3 x 3 neighbourhood, ``max_range`` when it has none. A large invalid region (out of range, sky)
   therefore reads as background, so its border edges snap onto the valid obstacle side, while an isolated
   dropout inside a surface reads as that surface and makes no edge (plain max-range filling would ring every
   dropout with edges and dent the floor around it). A Canny pixel is kept only where the filled depth jumps
   between it and a 3 x 3 neighbour by more than ``min_jump_ratio`` of the nearer of the two
   (``max3x3 > (1 + rho) t`` or ``t > (1 + rho) min3x3``): a real discontinuity, not the smooth floor gradient,
   which at 64 x 64 and 3 m altitude changes by about 7 % per row near the range limit. Canny runs in a Python
   loop over images (about 20 us each at 64 x 64, with OpenCV's own threading switched off during the loop: it
   costs more than it gains on images this small; the caller's setting is restored); everything else runs in
   Taichi kernels parallel over (image, row).
3. **Snapping.** Each kept edge pixel moves onto the nearest surface of the ``(2 snap_radius_px + 1)`` square
   around it, so the point lies on the obstacle, not on the background: to the pixel closest to it among the
   valid pixels within ``1 + min_jump_ratio`` of the square's minimum depth (no discontinuity between them and
   the minimum). The release moves to the minimum itself, which on a large curved obstacle is up to
   ``snap_radius_px`` pixels inside the silhouette (the cylinder's centre line is nearer than its rim), so the
   inflation would spill that much less into the background; with ``min_jump_ratio = 0`` the two coincide.
   Edge pixels with no valid pixel in reach are dropped. Several edge pixels snapping to one pixel
   give one point: the points are a per-image boolean mask, deduplicated by construction, which the inflation
   kernel scans in parallel (no compaction into a list on the hot path; :func:`edge_points` returns the list).
4. **Back-projection.** ``P = t d`` in the camera frame (x forward, y left, z up). Unlike the release, every
   snapped edge pixel is kept (not every 5th) and frames with fewer than 10 edge pixels are processed too: a far
   1 cm pole yields only a few edge pixels, and it is exactly what CA must keep.
5. **Inflation** (``I_infl``). Each point becomes a sphere of radius ``d_uav_m / 2`` (the release used cubes of
   side d_uav), rendered by a Taichi kernel that scans the sphere's conservative projected bounding box (the
   whole image when the sphere reaches the image plane) and lowers the z-buffer with ``atomic_min`` to the
   z-depth of each ray's near intersection. With the camera inside a sphere (an edge point closer than
   ``d_uav / 2``) every pixel reads 0: the UAV already touches that obstacle.
6. **Fusion.** ``I_corr = I_raw - d_uav / 2`` and ``I_ca = clip(min(I_infl, I_corr), 0, max_range)``. The
   z-buffer starts at ``I_corr`` (written by the first kernel), so the inflation's min is the fusion and
   ``I_infl`` is never materialised on its own. Invalid raw pixels take ``I_infl`` where a sphere covers them,
   else 0: invalid stays invalid rather than being invented.

A sphere centred on a fronto-parallel surface is never nearer than ``t - d_uav / 2``, so edgeless surfaces come
out as exactly ``I_raw - d_uav / 2``; at silhouettes the spheres spill ``d_uav / 2`` (projected) into the
background, the extra clearance a body of that size needs to pass the obstacle.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..config import CameraConfig, CollisionAwareConfig
from . import _ca_kernels

_EMPTY = 1.0e30  # z-buffer value of invalid pixels no sphere covers (finite: Taichi compiles with fast-math)
STAGES = ("edges", "snap_backproject", "inflate", "fuse")
"""Keys of :attr:`CollisionAwareProcessor.last_timings_s`: ``edges`` (validity, far-fill, ``zbuf = I_corr``,
Canny), ``snap_backproject`` (jump test, snapping), ``inflate`` (back-projection and sphere rendering), ``fuse``
(clip and invalid handling into the output)."""


@dataclass(frozen=True)
class EdgePoints:
    """The intermediate edge stages of a batch (for tests and figures).

    Attributes:
        canny: Raw Canny edges. Shape: (N, H, W), bool.
        discontinuity: Canny edges that pass the depth-jump test. Shape: (N, H, W), bool.
        snapped: The points: edge pixels after snapping to the obstacle side, deduplicated. Shape: (N, H, W), bool.
        image_index: Image of each point (row-major order). Shape: (P,), int64.
        pixel_ij: Row and column of each point. Shape: (P, 2), int64.
        points_c: Points in the camera frame (x forward, y left, z up). Shape: (P, 3), float32 metres.
    """

    canny: torch.Tensor
    discontinuity: torch.Tensor
    snapped: torch.Tensor
    image_index: torch.Tensor
    pixel_ij: torch.Tensor
    points_c: torch.Tensor


class CollisionAwareProcessor:
    """Collision-aware preprocessing with buffers reused across calls on batches of the same shape.

    Args:
        camera: Camera the images come from (resolution, focal length, max range).
        cfg: CA parameters.
        device: Torch device of inputs and outputs; must be the runtime's (it fixes the Taichi arch).
        timing: Record the wall time of each stage of the last call in :attr:`last_timings_s` (synchronises on
            CUDA after every stage).

    Raises:
        ValueError: ``device`` is not the runtime's device.
    """

    def __init__(self, camera: CameraConfig, cfg: CollisionAwareConfig, device: torch.device | str = "cpu",
                 timing: bool = False) -> None:
        from .. import runtime

        self.camera = camera
        self.cfg = cfg
        self.device = torch.device(device)
        expected = runtime.current().torch_device
        if self.device.type != expected.type:
            raise ValueError(f"device {self.device} does not match the runtime's {expected} "
                             f"(runtime.init picks the Taichi arch and the torch device together)")
        self.timing = timing
        self.last_timings_s: dict[str, float] = {}
        """Seconds per stage of the last call (only with ``timing``); keys :data:`STAGES`."""
        self._shape: tuple[int, int, int] | None = None

    # ------------------------------------------------------------------------------------------------------------------
    def _check(self, depth_m: torch.Tensor) -> tuple[torch.Tensor, bool]:
        """The input as a contiguous float32 ``(N, H, W)`` tensor, and whether it was a single ``(H, W)`` image."""
        if not isinstance(depth_m, torch.Tensor):
            raise ValueError(f"depth_m must be a torch.Tensor, got {type(depth_m).__name__}")
        hw = (self.camera.height_px, self.camera.width_px)
        if depth_m.ndim not in (2, 3) or tuple(depth_m.shape[-2:]) != hw:
            raise ValueError(f"depth_m must have shape (H, W) or (N, H, W) with (H, W) = {hw} of camera profile "
                             f"{self.camera.profile!r}, got {tuple(depth_m.shape)}")
        if depth_m.ndim == 3 and depth_m.shape[0] == 0:
            raise ValueError("depth_m is an empty batch (N = 0)")
        if depth_m.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"depth_m must be float32 or float64 metres, got {depth_m.dtype}")
        if depth_m.device.type != self.device.type:
            raise ValueError(f"depth_m is on {depth_m.device} but the processor runs on {self.device}")
        single = depth_m.ndim == 2
        depth = depth_m.unsqueeze(0) if single else depth_m
        return depth.detach().to(torch.float32).contiguous(), single

    def _buffers(self, shape: tuple[int, int, int]) -> None:
        if self._shape == shape:
            return
        f32 = {"dtype": torch.float32, "device": self.device}
        u8 = {"dtype": torch.uint8, "device": self.device}
        self._clipped = torch.empty(shape, **f32)
        self._filled = torch.empty(shape, **f32)
        self._zbuf = torch.empty(shape, **f32)
        self._snapped = torch.empty(shape, **u8)
        self._disc = torch.empty(shape, **u8)
        # OpenCV runs on the host: numpy arrays sharing memory with torch tensors (no copies on CPU).
        self._image_np = np.zeros(shape, np.uint8)
        self._canny_np = np.zeros(shape, np.uint8)
        host_image, host_canny = torch.from_numpy(self._image_np), torch.from_numpy(self._canny_np)
        on_cpu = self.device.type == "cpu"
        self._host_image, self._host_canny = host_image, host_canny
        self._image = host_image if on_cpu else torch.empty(shape, **u8)
        self._canny = host_canny if on_cpu else torch.empty(shape, **u8)
        self._shape = shape

    def _tick(self, stage: str, t0: float) -> float:
        if not self.timing:
            return t0
        if self.device.type == "cuda":
            import taichi as ti

            ti.sync()
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        self.last_timings_s[stage] = self.last_timings_s.get(stage, 0.0) + (t1 - t0)
        return t1

    # ------------------------------------------------------------------------------------------------------------------
    def _run_edges(self, depth: torch.Tensor) -> None:
        """Stages 1-2 (and ``zbuf = I_corr``): validity, far-fill, Canny into ``self._canny``."""
        cam, cfg = self.camera, self.cfg
        max_range = float(np.float32(cam.max_range_m))
        max_bits = int(np.float32(cam.max_range_m).view(np.int32))
        _ca_kernels.prepare_kernel(depth, self._clipped, self._filled, self._image, self._zbuf, self._snapped,
                                   max_range, max_bits, 0.5 * float(cfg.d_uav_m), _EMPTY)
        if self._image is not self._host_image:
            import taichi as ti

            ti.sync()  # the kernel's output must be complete before torch copies it to the host
            self._host_image.copy_(self._image)
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            for k in range(depth.shape[0]):
                cv2.Canny(self._image_np[k], cfg.canny_low, cfg.canny_high, edges=self._canny_np[k])
        finally:
            cv2.setNumThreads(threads)
        if self._canny is not self._host_canny:
            self._canny.copy_(self._host_canny)

    def _run_snap(self) -> None:
        """Stage 3: discontinuity test and snapping into ``self._snapped``."""
        _ca_kernels.snap_kernel(self._canny, self._clipped, self._filled, self._disc, self._snapped,
                                1.0 + float(self.cfg.min_jump_ratio), int(self.cfg.snap_radius_px))

    def edge_points(self, depth_m: torch.Tensor) -> EdgePoints:
        """The edge stages of :meth:`__call__` and the back-projected points (a single image: a batch of one).

        Args:
            depth_m: Raw depth in metres. Shape: (N, H, W) or (H, W), float32 or float64.
        """
        depth, _ = self._check(depth_m)
        self._buffers(tuple(depth.shape))
        self._run_edges(depth)
        self._run_snap()
        snapped = self._snapped != 0
        nij = snapped.nonzero()
        n, i, j = nij[:, 0], nij[:, 1], nij[:, 2]
        cam = self.camera
        f = float(cam.focal_px)
        t = self._clipped[n, i, j]
        y = (cam.width_px / 2.0 - (j.to(torch.float32) + 0.5)) / f
        z = (cam.height_px / 2.0 - (i.to(torch.float32) + 0.5)) / f
        return EdgePoints(canny=self._canny != 0, discontinuity=self._disc != 0, snapped=snapped, image_index=n,
                          pixel_ij=nij[:, 1:], points_c=torch.stack((t, t * y, t * z), dim=1))

    def __call__(self, depth_m: torch.Tensor) -> torch.Tensor:
        """Collision-aware depth of every image.

        Args:
            depth_m: Raw depth in metres; 0, negative or NaN marks invalid pixels. Shape: (N, H, W) or (H, W),
                float32 or float64, on the processor's device.

        Returns:
            ``I_ca``: a new float32 tensor of the input's shape, metres in ``[0, max_range]`` (0 where the raw
            pixel was invalid and no inflated edge covers it).

        Raises:
            ValueError: wrong shape, dtype or device.
        """
        depth, single = self._check(depth_m)
        self._buffers(tuple(depth.shape))
        cam = self.camera
        self.last_timings_s = {}
        t0 = time.perf_counter()
        self._run_edges(depth)
        t0 = self._tick("edges", t0)
        self._run_snap()
        t0 = self._tick("snap_backproject", t0)
        _ca_kernels.inflate_kernel(self._snapped, self._clipped, self._zbuf, float(cam.focal_px),
                                   cam.width_px / 2.0, cam.height_px / 2.0, 0.5 * float(self.cfg.d_uav_m))
        t0 = self._tick("inflate", t0)
        out = torch.empty_like(self._zbuf)
        _ca_kernels.finalize_kernel(self._zbuf, out, float(cam.max_range_m), _EMPTY)
        self._tick("fuse", t0)
        return out[0] if single else out


def collision_aware(depth_m: torch.Tensor, camera: CameraConfig, cfg: CollisionAwareConfig) -> torch.Tensor:
    """Collision-aware depth ``I_ca`` of one image or a batch (see the module docstring).

    Args:
        depth_m: Raw depth in metres on the runtime's device; 0, negative or NaN marks invalid pixels.
            Shape: (N, H, W) or (H, W), float32 or float64.
        camera: Camera the images come from (its resolution must match theirs).
        cfg: CA parameters.

    Returns:
        Float32 metres of the input's shape.

    Raises:
        ValueError: wrong shape, dtype or device.
    """
    device = depth_m.device if isinstance(depth_m, torch.Tensor) else "cpu"
    return CollisionAwareProcessor(camera, cfg, device)(depth_m)


def edge_points(depth_m: torch.Tensor, camera: CameraConfig, cfg: CollisionAwareConfig) -> EdgePoints:
    """The intermediate edge stages and 3-D points of one image or a batch (see :class:`EdgePoints`)."""
    device = depth_m.device if isinstance(depth_m, torch.Tensor) else "cpu"
    return CollisionAwareProcessor(camera, cfg, device).edge_points(depth_m)
