"""``cmrl render``: one depth image of a scene file from a given camera pose."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .common import CommandError, build_config, config_options, output_file


def _pose(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"pose must be 6 comma-separated numbers x,y,z,roll,pitch,yaw; got {text!r}") \
            from None
    if len(values) != 6 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"pose must be 6 finite numbers x,y,z,roll,pitch,yaw; got {text!r}")
    return values


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", parents=[config_options()], help="render a depth image of a scene file",
                       description="Render the float32 (H, W) depth image (metres) seen from a camera pose. Pose: "
                                   "x,y,z in metres and roll,pitch,yaw in radians (write --pose=-3,5,... when it "
                                   "starts with a minus sign).")
    p.add_argument("--scene", required=True, help="scene JSON (cmrl scene generate)")
    p.add_argument("--pose", required=True, type=_pose, help="x,y,z,roll,pitch,yaw (m, rad)")
    p.add_argument("--out", required=True, help="output .npy file (.npy is appended when missing)")
    p.add_argument("--png", help="also write a colour-mapped PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from cmrl_ti import runtime
    from cmrl_ti.sim.scene import Scene
    from cmrl_ti.sim.scene_batch import pack_scenes

    cfg = build_config(args)
    scene = Scene.load(args.scene)
    out = Path(args.out) if args.out.endswith(".npy") else Path(args.out + ".npy")  # what np.save writes
    output_file(out)
    if args.png:
        output_file(args.png, "--png")
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.sim.render import DepthRenderer

    x, y, z, roll, pitch, yaw = args.pose
    lo, hi = scene.room_min_m, scene.room_max_m
    if not all(lo[i] < v < hi[i] for i, v in enumerate((x, y, z))):
        raise CommandError(f"pose position {(x, y, z)} is outside the room {lo} - {hi}")
    batch = pack_scenes([scene], rt.torch_device)
    renderer = DepthRenderer(cfg.camera, 1, rt.torch_device)
    f32 = dict(dtype=torch.float32, device=rt.torch_device)
    depth = renderer.render(torch.tensor([[x, y, z]], **f32), torch.tensor([[roll, pitch, yaw]], **f32), batch,
                            torch.zeros(1, dtype=torch.int32, device=rt.torch_device))[0].cpu().numpy()
    np.save(out, depth.astype(np.float32))
    if args.png:
        from cmrl_ti.viz import save_depth_png

        save_depth_png(depth, args.png, cfg.camera.max_range_m,
                       title=f"{cfg.camera.profile} {depth.shape[1]}x{depth.shape[0]}, {cfg.camera.sampling}")
    print(f"depth {depth.shape[0]}x{depth.shape[1]} -> {out}  (min {depth.min():.3f} m, max {depth.max():.3f} m)")
    return 0
