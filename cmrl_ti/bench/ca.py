"""``cmrl bench ca``: collision-aware preprocessing throughput on rendered images, with per-stage times."""

from __future__ import annotations

import platform
import time
from typing import Any

import torch

from ..config import Config
from ..runtime import Runtime


def bench_ca(cfg: Config, rt: Runtime, images: int = 256, scenes: int = 16, repeats: int = 10) -> dict[str, Any]:
    """Images/s of the CA processor on ``images`` depth images from ``scenes`` generated scenes, the time of
    each stage, and what it did (edge points, inflated and invalid pixel fractions).
    """
    from ..represent.collision_aware import STAGES, CollisionAwareProcessor
    from ..sim.scene import generate_pool
    from ..sim.scene_batch import pack_scenes
    from ..sim.world import World

    world = World(cfg, pack_scenes(generate_pool(cfg, scenes, cfg.seed), rt.torch_device),
                  num_envs=images, device=rt.torch_device)
    world.reset()
    depth = world.render().clone()
    processor = CollisionAwareProcessor(cfg.camera, cfg.represent.ca, rt.torch_device)
    t0 = time.perf_counter()
    ca = processor(depth)  # compiles the kernels on first use
    warmup_s = time.perf_counter() - t0

    def sync() -> None:
        if rt.device == "cuda":
            torch.cuda.synchronize()

    sync()
    t0 = time.perf_counter()
    for _ in range(repeats):
        processor(depth)
    sync()
    batch_s = (time.perf_counter() - t0) / repeats
    processor.timing = True
    stages = dict.fromkeys(STAGES, 0.0)
    for _ in range(repeats):
        processor(depth)
        for k, v in processor.last_timings_s.items():
            stages[k] += v / repeats
    points = processor.edge_points(depth)
    n = depth.shape[0]
    valid = depth > 0
    corr = (depth.clamp(max=cfg.camera.max_range_m) - 0.5 * cfg.represent.ca.d_uav_m).clamp(min=0.0)
    inflated = valid & (ca < corr - 1e-4)
    return {
        "benchmark": "ca",
        "device": rt.device,
        "machine": f"{platform.machine()} {rt.cpu_threads} threads",
        "images": n,
        "profile": cfg.camera.profile,
        "resolution": [cfg.camera.height_px, cfg.camera.width_px],
        "preset": cfg.scene.preset,
        "d_uav_m": cfg.represent.ca.d_uav_m,
        "images_per_s": round(n / batch_s, 1),
        "batch_ms": round(batch_s * 1e3, 2),
        "stage_ms": {k: round(v * 1e3, 2) for k, v in stages.items()},
        "canny_pixels_per_image": round(float(points.canny.sum()) / n, 1),
        "edge_points_per_image": round(points.points_c.shape[0] / n, 1),
        "inflated_pixel_fraction": round(float(inflated.float().mean()), 4),
        "invalid_pixel_fraction": round(float((~valid).float().mean()), 4),
        "warmup_s_incl_kernel_compile": round(warmup_s, 2),
    }
