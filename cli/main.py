"""Entry point of the ``cmrl`` command.

Each subcommand lives in its own module with ``register(subparsers)`` that adds its parser and sets
``func``; this module only assembles them and turns user errors into one clean line.
"""

from __future__ import annotations

import argparse
import os
import sys

from cmrl_ti.config import ConfigError

from . import cmd_bench, cmd_ca, cmd_dashboard, cmd_dataset, cmd_demo, cmd_deploy, cmd_eval, cmd_plot, cmd_render, cmd_scene, cmd_train
from .common import CommandError

COMMANDS = (cmd_demo, cmd_train, cmd_eval, cmd_deploy, cmd_dashboard, cmd_plot, cmd_scene, cmd_render, cmd_ca, cmd_dataset, cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    """The full ``cmrl`` argument parser."""
    parser = argparse.ArgumentParser(prog="cmrl", description="CMRL quadrotor navigation on Taichi.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cmrl``; returns the process exit status. User errors print one line (``CMRL_DEBUG=1``: traceback)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except (CommandError, ConfigError, FileNotFoundError, ValueError) as exc:
        if os.environ.get("CMRL_DEBUG"):
            raise
        print(f"cmrl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cmrl: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
