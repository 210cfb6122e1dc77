"""``cmrl demo``: the main job on the shipped defaults.

Until a trained policy ships, it generates a mixed-scale garage, renders what the drone sees at the start
(PNG), flies the depth-reactive baseline from start to goal in a few parallel copies of that scene, and prints
the outcome with a top view of the flights.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .common import build_config, config_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", parents=[config_options()], help="render a mixed-scale scene and fly the baseline",
                       description=__doc__)
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--preset", default="mixed", help="scene preset (default mixed)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--flights", type=int, default=8, help="parallel flights with randomised starts and goals")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch
    from rich.console import Console
    from rich.table import Table

    from cmrl_ti import runtime
    from cmrl_ti.sim.scene import generate_scene
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.viz import plot_top_view, save_depth_png

    console = Console()
    cfg = build_config(args, **{"scene.preset": args.preset, "num_envs": args.flights, "seed": args.seed})
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.baselines.reactive import ReactiveController
    from cmrl_ti.evaluate.flights import fly
    from cmrl_ti.sim.world import World

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with console.status(f"generating a {args.preset} garage (seed {args.seed})"):
        scene = generate_scene(cfg.scene.preset, cfg.scene.resolved_radius_m, args.seed, arena=cfg.arena,
                               body_radius_m=cfg.airframe.body_radius_m)
    scene.save(out / "scene.json")
    diam = scene.cylinders_m[:, 2] * 200.0
    console.print(f"scene: {len(scene.cylinders_m)} cylinders, diameters {diam.min():.1f}-{diam.max():.1f} cm, "
                  f"shortest path {scene.shortest_path_m:.1f} m -> {out / 'scene.json'}")

    world = World(cfg, pack_scenes([scene], rt.torch_device), device=rt.torch_device)
    world.reset(scene_ids=torch.zeros(world.num_envs, dtype=torch.long))
    depth = world.render()[0].cpu().numpy()
    np.save(out / "depth_start.npy", depth)
    save_depth_png(depth, out / "depth_start.png", cfg.camera.max_range_m,
                   title=f"start view, {cfg.camera.profile} profile {depth.shape[1]}x{depth.shape[0]}")

    controller = ReactiveController(cfg)
    with console.status(f"flying {world.num_envs} flights with {controller.name}"):
        record = fly(world, controller, scene_ids=torch.zeros(world.num_envs, dtype=torch.long),
                     record=range(world.num_envs))
    flights = [record.trajectories[e] for e in range(world.num_envs)]
    plot_top_view(scene, out / "flights.png", trajectories=[p for p, _ in flights], speeds=[s for _, s in flights],
                  failures=[not s for s in record.success], starts=record.start_m,
                  goals=record.goal_m,
                  title=f"{controller.name} in {args.preset} (seed {args.seed})")

    table = Table(title=f"{controller.name}: {world.num_envs} flights in one {args.preset} garage")
    for col in ("flight", "outcome", "time [s]", "path [m]", "mean speed [m/s]"):
        table.add_column(col, justify="right")
    for e in range(world.num_envs):
        table.add_row(str(e), record.outcome[e], f"{record.time_s[e]:.1f}", f"{record.path_m[e]:.1f}",
                      f"{record.path_m[e] / max(record.time_s[e], 1e-6):.2f}")
    console.print(table)
    summary = {"preset": args.preset, "seed": args.seed, "controller": controller.name, "flights": world.num_envs,
               "success_rate": float(record.success.mean()),
               "outcomes": {o: record.outcome.count(o) for o in sorted(set(record.outcome))}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    console.print(f"success rate {summary['success_rate']:.2f}  outcomes {summary['outcomes']}")
    console.print(f"wrote {out}/scene.json, depth_start.png, flights.png, summary.json")
    return 0
