"""Depth images from the wire (simulator or a real camera) to the policy's input.

:func:`adapt_depth_mm` is the one preprocessing function of deployment, for the hardware-in-the-loop
simulator and for real 16-bit millimetre cameras (e.g. RealSense D435) alike:

1. millimetres -> metres; 0 (the sensor's "no reading") stays 0, which the encoder treats as invalid;
2. valid readings beyond the camera's range are clipped to it (the simulator renders them at the range);
3. centre-crop to the policy camera's aspect ratio (square for both profiles);
4. resize to the profile's resolution with area averaging over the *valid* pixels only; an output pixel with
   less than half of its footprint valid becomes invalid (0). Invalid zeros are never averaged into depth.

At the policy's own resolution (the simulator's frames) steps 3-4 are the identity.
"""

from __future__ import annotations

import numpy as np

from ..config import CameraConfig
from ..sim.frames import depth_from_mm


def adapt_depth_mm(depth_mm: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """uint16 millimetres (H, W) -> float32 metres (camera.height_px, camera.width_px); 0 = invalid."""
    import cv2

    mm = np.asarray(depth_mm)
    if mm.ndim != 2 or mm.shape[0] < 1 or mm.shape[1] < 1:
        raise ValueError(f"depth must be a 2-D image, got shape {mm.shape}")
    depth = depth_from_mm(mm)
    valid = depth > 0
    depth = np.where(valid, np.minimum(depth, camera.max_range_m), 0.0).astype(np.float32)
    h, w = depth.shape
    want = camera.width_px / camera.height_px
    if w / h > want:  # too wide: crop the sides
        cw = max(1, round(h * want))
        x0 = (w - cw) // 2
        depth, valid = depth[:, x0:x0 + cw], valid[:, x0:x0 + cw]
    elif w / h < want:
        ch = max(1, round(w / want))
        y0 = (h - ch) // 2
        depth, valid = depth[y0:y0 + ch], valid[y0:y0 + ch]
    size = (camera.width_px, camera.height_px)
    if depth.shape[::-1] == size:
        return np.ascontiguousarray(depth)
    frac = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    total = cv2.resize(depth, size, interpolation=cv2.INTER_AREA)
    out = np.where(frac >= 0.5, total / np.maximum(frac, 1e-6), 0.0)
    return np.ascontiguousarray(np.minimum(out, camera.max_range_m), dtype=np.float32)
