"""Options shared by several ``cmrl`` subcommands, and the error type every command reports cleanly."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from cmrl_ti.config import Config
from cmrl_ti.config_io import load_config


class CommandError(RuntimeError):
    """A user-facing error: printed as ``cmrl: error: ...`` with exit status 2, no traceback."""


def config_options() -> argparse.ArgumentParser:
    """Parent parser: ``--config FILE``, ``--set KEY=VALUE`` (repeatable), ``--profile``, ``--device``."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("configuration")
    group.add_argument("--config", metavar="FILE", help="YAML file with configuration overrides")
    group.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                       help="override one field, e.g. --set camera.width_px=48 (repeatable)")
    group.add_argument("--profile", choices=("cpu", "paper"), default=None,
                       help="camera profile (default: cpu, or the config file's)")
    group.add_argument("--threads", type=int, default=None, metavar="N",
                       help="CPU threads for Taichi and torch (default: all cores; 1 is faster on a busy machine)")
    group.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                       help="Taichi arch and torch device (default: cpu)")
    return parent


def build_config(args: argparse.Namespace, **extra_overrides: Any) -> Config:
    """The configuration a command runs with: defaults, file, profile, ``--set``, then command options."""
    overrides = list(args.overrides) + [f"{k}={json.dumps(v)}" for k, v in extra_overrides.items() if v is not None]
    return load_config(args.config, overrides, profile=args.profile)


def print_json(payload: Any) -> None:
    """Print a JSON document on stdout (benchmarks and machine-readable summaries)."""
    json.dump(payload, sys.stdout, indent=2)
    sys.stdout.write("\n")
