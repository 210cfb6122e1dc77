"""``cmrl ca``: collision-aware depth images (paper Section 3.1) of a saved depth image or stack."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .common import CommandError, build_config, config_options, input_file, output_file


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ca", parents=[config_options()], help="collision-aware preprocessing of depth images",
                       description="Turn raw depth (metres; 0 or NaN = invalid) into collision-aware depth: "
                                   "obstacle edges inflated by the UAV size, everything else pulled in by half of "
                                   "it (cmrl_ti.represent.collision_aware). The images must have the camera's "
                                   "resolution (--profile / --set camera.width_px=...).")
    p.add_argument("--in", dest="input", required=True, metavar="DEPTH_NPY",
                   help="depth .npy: one (H, W) image or an (N, H, W) stack, float metres (e.g. from cmrl render)")
    p.add_argument("--out", required=True, help="output .npy, float32 metres, same shape as the input")
    p.add_argument("--png", help="also write raw and collision-aware side by side (first 8 images)")
    p.set_defaults(func=run)


def _load(path: Path, camera) -> np.ndarray:
    input_file(path, "--in")
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic != b"\x93NUMPY":
        raise CommandError(f"--in {path}: not a numpy .npy file (save depth with numpy.save or cmrl render)")
    try:
        depth = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise CommandError(f"--in {path}: cannot read this .npy file ({exc})") from None
    if depth.ndim not in (2, 3) or depth.size == 0:
        raise CommandError(f"--in {path}: expected one (H, W) image or an (N, H, W) stack, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise CommandError(f"--in {path}: expected float depth in metres, got dtype {depth.dtype}")
    h, w = depth.shape[-2:]
    if (h, w) != (camera.height_px, camera.width_px):
        raise CommandError(f"--in {path}: images are {h}x{w} (H x W) but camera profile {camera.profile!r} is "
                           f"{camera.height_px}x{camera.width_px}; choose --profile or "
                           f"--set camera.height_px={h} --set camera.width_px={w}")
    return np.ascontiguousarray(depth, dtype=np.float32)


def run(args: argparse.Namespace) -> int:
    import torch

    from cmrl_ti import runtime

    cfg = build_config(args)
    cam = cfg.camera
    depth = _load(Path(args.input), cam)
    out = Path(args.out) if args.out.endswith(".npy") else Path(args.out + ".npy")  # what np.save writes
    output_file(out)
    if args.png:
        output_file(args.png, "--png")
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.represent.collision_aware import CollisionAwareProcessor

    processor = CollisionAwareProcessor(cam, cfg.represent.ca, rt.torch_device)
    ca = processor(torch.from_numpy(depth).to(rt.torch_device)).cpu().numpy()
    np.save(out, ca)
    if args.png:
        from cmrl_ti.viz import save_depth_pairs_png

        d_uav = cfg.represent.ca.d_uav_m
        save_depth_pairs_png(depth, ca, args.png, cam.max_range_m, columns=("raw", f"CA, d_uav {d_uav:g} m"))
    count = 1 if depth.ndim == 2 else depth.shape[0]
    h, w = depth.shape[-2:]
    valid = depth > 0  # NaN compares False
    means = f"mean valid depth raw {depth[valid].mean():.3f} m, CA {ca[valid].mean():.3f} m" if valid.any() else \
        "no valid pixel"
    print(f"collision-aware: {count} image(s) {h}x{w} -> {out}  ({means})")
    return 0
