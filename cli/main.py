"""Entry point of the ``cmrl`` command.

Each subcommand lives in its own module with ``register(subparsers)`` that adds its parser and sets
``func``; this module only assembles them and turns user errors into one clean line.
"""

from __future__ import annotations

import argparse
import os
import sys

from cmrl_ti.config import ConfigError

from . import (
    cmd_bench,
    cmd_ca,
    cmd_dashboard,
    cmd_dataset,
    cmd_demo,
    cmd_deploy,
    cmd_eval,
    cmd_plot,
    cmd_render,
    cmd_scene,
    cmd_train,
)
from .common import CommandError, remove_created_dirs

COMMANDS = (cmd_demo, cmd_train, cmd_eval, cmd_deploy, cmd_dashboard, cmd_plot, cmd_scene, cmd_render, cmd_ca,
            cmd_dataset, cmd_bench)


class Parser(argparse.ArgumentParser):
    """argparse with usage errors as the same one line as every other user error."""

    def error(self, message: str):  # type: ignore[override]
        """Exit with status 2 and one line naming the problem and the help to read."""
        self.exit(2, f"cmrl: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    """The full ``cmrl`` argument parser."""
    parser = Parser(prog="cmrl", description="CMRL quadrotor navigation on Taichi.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def user_error(exc: BaseException) -> str | None:
    """The one-line message for a failure the user caused (bad input, a path that cannot be used), or None for
    anything else: a real bug keeps its traceback.
    """
    if isinstance(exc, (CommandError, ConfigError, ValueError)):  # ValueError: validation of inputs and files
        return str(exc)
    if isinstance(exc, OSError) and exc.filename is not None:  # a path given by the user: missing, a folder...
        other = f" -> {exc.filename2}" if exc.filename2 else ""
        return f"{exc.strerror or type(exc).__name__}: {exc.filename}{other}"
    return None


def main(argv: list[str] | None = None) -> int:
    """Run ``cmrl``; returns the process exit status. User errors print one line (``CMRL_DEBUG=1``: traceback)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already printed as one line
        return int(exc.code or 0)
    try:
        result = args.func(args)
    except KeyboardInterrupt:
        print("cmrl: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        message = user_error(exc)
        if message is None or os.environ.get("CMRL_DEBUG"):
            raise
        remove_created_dirs()
        print(f"cmrl: error: {message}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
