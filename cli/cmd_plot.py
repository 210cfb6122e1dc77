"""``cmrl plot curves RUN...``: the paper's training-curve figure from run (or policy) folders."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="figures from training runs")
    psub = p.add_subparsers(dest="plot_command", required=True, metavar="FIGURE")
    c = psub.add_parser("curves", help="success rate vs environment steps (mean line, std band) per run",
                        description="Draw the evaluated success rate of each run (its curve.csv: run folders "
                                    "runs/NAME or policy folders policies/NAME) against environment steps.")
    c.add_argument("runs", nargs="+", help="run folders, policy folders or curve.csv files")
    c.add_argument("--labels", default=None, help="comma-separated legend labels (default: folder names)")
    c.add_argument("--x", choices=("env_steps", "iteration", "wall_s"), default="env_steps", help="x axis")
    c.add_argument("--out", default="curves.png", help="PNG to write (default: curves.png)")
    c.set_defaults(func=run_curves)


def run_curves(args: argparse.Namespace) -> int:
    from cmrl_ti.train.curves import plot_curves

    from .common import CommandError

    labels = [s.strip() for s in args.labels.split(",")] if args.labels else None
    if labels is not None and len(labels) != len(args.runs):
        raise CommandError(f"--labels has {len(labels)} names for {len(args.runs)} runs")
    path = plot_curves(args.runs, args.out, labels=labels, x=args.x)
    print(f"training curves of {len(args.runs)} run(s) -> {path}")
    return 0
