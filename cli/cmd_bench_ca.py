"""``cmrl bench ca``: collision-aware preprocessing throughput on rendered garage images (JSON on stdout)."""

from __future__ import annotations

import argparse
import platform
import time

from .common import CommandError, build_config, config_options, print_json


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``ca`` to the ``cmrl bench`` subcommands."""
    s = bench_subparsers.add_parser("ca", parents=[config_options()], help="collision-aware preprocessing images/s",
                                    description="Renders a batch of depth images from random starts in generated "
                                                "garages, then times CollisionAwareProcessor on it: images/s and "
                                                "milliseconds per batch for each stage.")
    s.add_argument("--images", type=int, default=512, help="images per batch (default 512)")
    s.add_argument("--preset", default="nominal", help="scene preset (default nominal)")
    s.add_argument("--scenes", type=int, default=16, help="generated scenes the images come from (default 16)")
    s.add_argument("--repeats", type=int, default=10, help="timed batches (default 10)")
    s.set_defaults(func=run_ca)


def run_ca(args: argparse.Namespace) -> int:
    import torch

    from cmrl_ti import runtime
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes

    for name in ("images", "scenes", "repeats"):
        if getattr(args, name) < 1:
            raise CommandError(f"--{name} must be >= 1, got {getattr(args, name)}")
    cfg = build_config(args, **{"scene.preset": args.preset})
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.represent.collision_aware import STAGES, CollisionAwareProcessor
    from cmrl_ti.sim.world import World

    world = World(cfg, pack_scenes(generate_pool(cfg, args.scenes, cfg.seed), rt.torch_device),
                  num_envs=args.images, device=rt.torch_device)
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
    for _ in range(args.repeats):
        processor(depth)
    sync()
    batch_s = (time.perf_counter() - t0) / args.repeats
    processor.timing = True
    stages = dict.fromkeys(STAGES, 0.0)
    for _ in range(args.repeats):
        processor(depth)
        for k, v in processor.last_timings_s.items():
            stages[k] += v / args.repeats
    points = processor.edge_points(depth)
    n = depth.shape[0]
    valid = depth > 0
    corr = (depth.clamp(max=cfg.camera.max_range_m) - 0.5 * cfg.represent.ca.d_uav_m).clamp(min=0.0)
    inflated = valid & (ca < corr - 1e-4)
    print_json({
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
    })
    return 0
