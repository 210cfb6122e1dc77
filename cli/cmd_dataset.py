"""``cmrl dataset collect`` and ``cmrl dataset inspect``: depth-sequence datasets for representation learning."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import build_config, config_options, new_dataset_dir, output_file, point3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="record or inspect depth-sequence datasets")
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="SUBCOMMAND")
    c = dsub.add_parser("collect", parents=[config_options()], help="record episodes with a policy",
                        description="Fly a policy in parallel environments and record whole episodes: raw and "
                                    "collision-aware depth, state, action, done flags, episode ids, scene seeds.")
    c.add_argument("--policy", required=True, help="policy folder or built-in name (e.g. baseline/reactive)")
    c.add_argument("--episodes", type=int, default=200, help="episodes to record (default 200)")
    c.add_argument("--envs", type=int, default=32, help="parallel environments (default 32)")
    c.add_argument("--preset", default=None, help="scene preset (default: the config's, nominal)")
    c.add_argument("--pool", type=int, default=32, help="scenes in the pool episodes draw from (default 32)")
    c.add_argument("--seed", type=int, default=0, help="seed of scenes and endpoints")
    c.add_argument("--coverage", action="store_true",
                   help="fly stage 2's mix of episode kinds (train.coverage: action noise, yaw offsets, wall "
                        "flights) instead of the policy's own flights only")
    c.add_argument("--frames-per-shard", type=int, default=2000, help="frames per shard file (default 2000)")
    c.add_argument("--out", required=True, help="dataset folder, e.g. data/NAME (must not hold a dataset)")
    c.set_defaults(func=run_collect)
    b = dsub.add_parser("import-bag", parents=[config_options()], help="a ROS 2 bag's depth + odometry -> dataset",
                        description="Read a ROS 2 bag (sqlite3 or mcap, with rosbags: no ROS needed): "
                                    "sensor_msgs/Image depth (16UC1 mm or 32FC1 m) matched by stamp to "
                                    "nav_msgs/Odometry, through the deployment depth adapter, written as a "
                                    "representation dataset that `cmrl train finetune` takes.")
    b.add_argument("bag", help="bag folder (or .mcap / .db3 file)")
    b.add_argument("--depth-topic", required=True, help="sensor_msgs/msg/Image topic")
    b.add_argument("--odom-topic", required=True, help="nav_msgs/msg/Odometry topic")
    b.add_argument("--goal", type=point3, default=None, metavar="X,Y,Z",
                   help="goal in the odometry's frame (default: where each episode ends)")
    b.add_argument("--max-odom-gap", type=float, default=0.1, metavar="S",
                   help="largest stamp difference between a frame and its odometry (default 0.1 s)")
    b.add_argument("--out", required=True, help="dataset folder to create")
    b.set_defaults(func=run_import_bag)
    i = dsub.add_parser("inspect", parents=[config_options()], help="print counts and draw raw / CA pairs")
    i.add_argument("data", help="dataset folder")
    i.add_argument("--png", default=None, help="PNG grid of raw / CA pairs (default: DATA/inspect.png)")
    i.set_defaults(func=run_inspect)


def run_collect(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from cmrl_ti import runtime
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.manifest import camera_signature
    from cmrl_ti.config.io import to_dict
    from cmrl_ti.represent.dataset import DatasetWriter, collect
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes

    from .common import CommandError

    if args.episodes < 1 or args.envs < 1:
        raise CommandError("--episodes and --envs must be >= 1")
    cfg = build_config(args, **{"scene.preset": args.preset, "num_envs": args.envs, "seed": args.seed,
                                "scene.pool_size": args.pool})
    policy = load_policy(args.policy, cfg)  # validate before any work
    new_dataset_dir(args.out)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.represent.collision_aware import CollisionAwareProcessor
    from cmrl_ti.sim.world import World

    scenes = pack_scenes(generate_pool(cfg, cfg.scene.pool_size, cfg.seed), rt.torch_device)
    world = World(cfg, scenes, device=rt.torch_device)
    ca = CollisionAwareProcessor(cfg.camera, cfg.represent.ca, rt.torch_device)
    writer = DatasetWriter(args.out, frames_per_shard=args.frames_per_shard, manifest_extra={
        "camera": camera_signature(cfg.camera), "config": to_dict(cfg), "policy": args.policy,
        "collect": {"envs": args.envs, "pool": args.pool, "seed": args.seed, "preset": cfg.scene.preset,
                    "coverage": args.coverage,
                    "scene_seeds": [s.seed for s in scenes.scenes]}})
    with Progress() as bar:
        task = bar.add_task(f"recording episodes with {args.policy}", total=args.episodes)
        manifest = collect(world, policy, ca, episodes=args.episodes, writer=writer,
                           progress=lambda k: bar.advance(task, k),
                           coverage=cfg.train.coverage if args.coverage else None, seed=args.seed)
    kinds = ", ".join(f"{k} {n}" for k, n in manifest["kinds"].items() if n)
    print(f"{manifest['episodes']} episodes ({kinds}), {manifest['frames']} frames in {len(manifest['shards'])} "
          f"shards -> {args.out}")
    return 0


def run_import_bag(args: argparse.Namespace) -> int:
    from cmrl_ti.deploy.bag import import_bag

    from .common import CommandError

    cfg = build_config(args)
    if not args.max_odom_gap > 0:
        raise CommandError(f"--max-odom-gap must be positive, got {args.max_odom_gap}")
    if not Path(args.bag).exists():
        raise CommandError(f"{args.bag}: no such bag")
    new_dataset_dir(args.out)
    manifest = import_bag(args.bag, args.out, cfg, depth_topic=args.depth_topic, odom_topic=args.odom_topic,
                          goal_m=args.goal, max_odom_gap_s=args.max_odom_gap)
    skipped = manifest.get("bag", {}).get("skipped", {})
    print(f"{manifest['episodes']} episodes, {manifest['frames']} frames -> {args.out}"
          + (f" (skipped: {', '.join(f'{k} {v}' for k, v in skipped.items() if v)})" if any(skipped.values()) else ""))
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    import numpy as np

    from cmrl_ti.represent.dataset import load_dataset
    from cmrl_ti.viz import save_depth_pairs_png

    ds = load_dataset(args.data)
    png = Path(args.png) if args.png else Path(args.data) / "inspect.png"
    output_file(png, "--png")
    lengths = np.bincount(ds.episode)
    lengths = lengths[lengths > 0]
    m = ds.manifest
    print(f"{args.data}: {ds.frames} frames, {ds.episodes} episodes in {len(m['shards'])} shards; "
          f"episode length {lengths.min()}-{lengths.max()} (mean {lengths.mean():.1f}) steps; "
          f"camera {m['camera']['profile']} {m['camera']['width_px']}x{m['camera']['height_px']}; policy {m['policy']}")
    valid = ds.raw_m > 0
    print(f"raw depth: {valid.mean():.3f} valid, mean {ds.raw_m[valid].mean():.2f} m; "
          f"CA depth mean {ds.ca_m[valid].mean():.2f} m")
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(ds.frames, size=min(8, ds.frames), replace=False))
    save_depth_pairs_png(ds.raw_m[idx], ds.ca_m[idx], png, m["camera"]["max_range_m"],
                         titles=[f"ep {ds.episode[i]} step {ds.step[i]}" for i in idx])
    print(f"raw / CA pairs -> {png}")
    return 0
