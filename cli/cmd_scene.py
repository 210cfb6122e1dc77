"""``cmrl scene``: generate a garage scene to JSON, or draw an existing one.

    cmrl scene generate --preset nominal --radius 3.5 --seed 7 --out scene.json --png top.png
    cmrl scene show --scene scene.json --png top.png

Heavy imports (numpy, scipy, matplotlib) happen inside the handlers so ``cmrl --help`` stays fast.
"""

from __future__ import annotations

import argparse
from typing import Any

from .common import CommandError, build_config, config_options, output_file


def register(subparsers: Any) -> None:
    """Add ``scene`` with its ``generate`` and ``show`` subcommands."""
    parser = subparsers.add_parser("scene", help="generate or draw garage scenes",
                                   description="Generate a garage scene (JSON) or draw one (PNG top view).")
    sub = parser.add_subparsers(dest="scene_command", required=True, metavar="SUBCOMMAND")

    gen = sub.add_parser("generate", parents=[config_options()], help="generate one scene to a JSON file",
                         description="Generate one solvable scene deterministically from preset, radius and seed.")
    gen.add_argument("--preset", default=None,
                     help="scene preset: nominal, ultra-small, small, medium, large, extra-large, mixed "
                          "(default: the config's scene.preset)")
    gen.add_argument("--radius", type=float, default=None, metavar="M",
                     help="Poisson-disk radius in metres (default: the preset's default radius)")
    gen.add_argument("--seed", type=int, default=None, help="scene seed (default: the config's seed)")
    gen.add_argument("--out", required=True, metavar="FILE", help="output scene JSON")
    gen.add_argument("--png", default=None, metavar="FILE", help="also write a top-view PNG")
    gen.set_defaults(func=run_generate)

    show = sub.add_parser("show", help="summarise a scene file and draw its top view",
                          description="Validate a scene JSON file, print a summary and optionally draw it.")
    show.add_argument("--scene", required=True, metavar="FILE", help="scene JSON file")
    show.add_argument("--png", default=None, metavar="FILE", help="write a top-view PNG")
    show.set_defaults(func=run_show)


def run_generate(args: argparse.Namespace) -> int:
    """Handler of ``cmrl scene generate``."""
    from cmrl_ti.config import scene_preset
    from cmrl_ti.sim.scene import generate_scene

    if args.preset is not None:
        scene_preset(args.preset)  # clean "unknown preset" ConfigError before the config is assembled
    if args.radius is not None and not args.radius > 0:
        raise CommandError(f"--radius must be positive, got {args.radius}")
    if args.seed is not None and args.seed < 0:
        raise CommandError(f"--seed must be >= 0, got {args.seed}")
    cfg = build_config(args, **{"scene.preset": args.preset, "scene.radius_m": args.radius, "seed": args.seed})
    output_file(args.out)
    if args.png:
        output_file(args.png, "--png")
    try:
        scene = generate_scene(cfg.scene.preset, cfg.scene.resolved_radius_m, cfg.seed, arena=cfg.arena,
                               body_radius_m=cfg.airframe.body_radius_m, max_attempts=cfg.scene.max_attempts)
    except RuntimeError as exc:
        raise CommandError(str(exc)) from None
    scene.save(args.out)
    _report(scene, args.out, args.png, cfg.arena)
    return 0


def run_show(args: argparse.Namespace) -> int:
    """Handler of ``cmrl scene show``."""
    from cmrl_ti.sim.scene import Scene

    if args.png:
        output_file(args.png, "--png")
    scene = Scene.load(args.scene)
    _report(scene, args.scene, args.png, None)
    return 0


def _report(scene: Any, json_path: str, png: str | None, arena: Any) -> None:
    print(f"{json_path}: {scene.preset} (radius {scene.radius_m:g} m, seed {scene.seed}): "
          f"{scene.num_cylinders} cylinders, shortest path {scene.shortest_path_m:.2f} m "
          f"(straight line {scene.straight_line_m:.2f} m)" + (f", top view {png}" if png else ""))
    if png:
        import dataclasses

        from cmrl_ti.config import ArenaConfig
        from cmrl_ti.sim.paths import shortest_path
        from cmrl_ti.viz import plot_top_view

        arena = arena or dataclasses.replace(ArenaConfig(), room_min_m=scene.room_min_m, room_max_m=scene.room_max_m)
        result = shortest_path(scene.cylinders_m, scene.start_m, scene.goal_m, arena=arena,
                               body_radius_m=scene.body_radius_m)
        plot_top_view(scene, png, polyline=None if result is None else result[1],
                      path_label=None if result is None else f"shortest path {result[0]:.1f} m")
