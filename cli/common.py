"""Options shared by several ``cmrl`` subcommands, and the error type every command reports cleanly."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from cmrl_ti.config import Config
from cmrl_ti.config.io import load_config


class CommandError(RuntimeError):
    """A user-facing error: printed as ``cmrl: error: ...`` with exit status 2, no traceback."""


_created_dirs: list[Path] = []
"""Folders this command created (outermost first): removed again, if still empty, when it fails."""


def point3(text: str) -> tuple[float, float, float]:
    """Argparse type: ``x,y,z`` in metres, finite."""
    import math

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z in metres, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z, got {text!r}")
    return values  # type: ignore[return-value]


def positive_int(text: str) -> int:
    """Argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def port_number(text: str) -> int:
    """Argparse type: a TCP port, 1-65535."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535, got {value}")
    return value


def output_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Make sure the output folder ``path`` exists and is writable **before** any work starts (missing parents
    are created). A path that is a file, lies below a file or cannot be created is a :class:`CommandError`
    naming ``flag``; folders created here are removed again if the command then fails.
    """
    p = Path(path)
    for q in (p, *p.parents):
        if q.exists() and not q.is_dir():
            where = "is a file" if q == p else f"lies below the file {q}"
            raise CommandError(f"{flag} {p}: {where}, not a folder")
    missing = [q for q in (p, *p.parents) if not q.exists()][::-1]
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"{flag} {p}: cannot create the folder ({exc.strerror or exc})") from None
    _created_dirs.extend(missing)
    probe = p / f".cmrl-write-probe-{os.getpid()}"
    try:
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise CommandError(f"{flag} {p}: cannot write in this folder ({exc.strerror or exc})") from None
    return p


def new_dataset_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """:func:`output_dir` for a dataset about to be written: refused if it already holds one."""
    from cmrl_ti.represent.dataset import MANIFEST

    p = Path(path)
    if (p / MANIFEST).exists():
        raise CommandError(f"{flag} {p} already holds a dataset; choose another folder or remove it")
    return output_dir(p, flag)


def output_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Check an output file path before any work: not a folder, its folder writable (created if missing)."""
    p = Path(path)
    if p.is_dir():
        raise CommandError(f"{flag} {p}: is a folder; give a file name")
    output_dir(p.parent, flag=f"{flag} {p}: folder")
    return p


def input_file(path: str | os.PathLike, flag: str) -> Path:
    """An existing, readable regular file, or a :class:`CommandError` naming ``flag``."""
    p = Path(path)
    if p.is_dir():
        raise CommandError(f"{flag} {p}: is a folder, not a file")
    if not p.is_file():
        raise CommandError(f"{flag} {p}: no such file")
    if not os.access(p, os.R_OK):
        raise CommandError(f"{flag} {p}: not readable")
    return p


def remove_created_dirs() -> None:
    """Remove the folders :func:`output_dir` created, innermost first, where they are still empty."""
    for q in reversed(_created_dirs):
        try:
            q.rmdir()
        except OSError:
            pass
    _created_dirs.clear()


def config_options() -> argparse.ArgumentParser:
    """Parent parser: ``--config FILE``, ``--set KEY=VALUE`` (repeatable), ``--profile``, ``--device``."""
    parent = argparse.ArgumentParser(add_help=False)
    group = parent.add_argument_group("configuration")
    group.add_argument("--config", metavar="FILE", help="YAML file with configuration overrides")
    group.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                       help="override one field, e.g. --set camera.width_px=48 (repeatable)")
    group.add_argument("--profile", choices=("cpu", "paper"), default=None,
                       help="camera profile (default: cpu, or the config file's)")
    group.add_argument("--threads", type=positive_int, default=None, metavar="N",
                       help="CPU threads for Taichi and torch, >= 1 (default: all cores; 1 is faster on a busy "
                            "machine)")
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
