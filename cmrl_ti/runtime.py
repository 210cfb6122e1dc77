"""The one place that initialises Taichi and picks the torch device.

``init("cpu")`` or ``init("cuda")`` selects both the Taichi arch and the torch device, so rendering kernels
write straight into torch tensors on the same device (zero-copy ``ti.types.ndarray`` arguments). Taichi can be
initialised once per process; a second call with the same device is a no-op, a call with another device is
an error rather than a silent re-init that would invalidate every compiled kernel.
"""

from __future__ import annotations

import contextlib
import os
import random
import sys
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

import cmrl_ti  # noqa: F401  (sets TI_SKIP_VERSION_CHECK before taichi is imported)

DEVICES = ("cpu", "cuda")


@dataclass(frozen=True)
class Runtime:
    """What :func:`init` chose."""

    device: str
    """``cpu`` or ``cuda``."""
    torch_device: torch.device
    """Device for every tensor the simulator and the learner share."""
    cpu_threads: int
    """Threads Taichi's CPU backend and torch use."""


_RUNTIME: Runtime | None = None


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Send everything written to stdout, by Python or by native code, to stderr inside the block: Taichi prints
    its banner on stdout, which must hold only a command's output (a benchmark's JSON).
    """
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no file descriptor 1 (embedded interpreters)
        yield
        return
    try:
        os.dup2(2, 1)
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def init(device: str = "cpu", *, cpu_threads: int | None = None, debug: bool = False) -> Runtime:
    """Initialise Taichi and torch for ``device`` (idempotent for the same device).

    Args:
        device: ``cpu`` or ``cuda``.
        cpu_threads: Threads for the CPU backends; defaults to all cores.
        debug: Taichi debug mode (bounds checks in kernels; slow).

    Raises:
        ValueError: unknown device, CUDA requested but unavailable, or a second init with another device.
    """
    global _RUNTIME
    if device not in DEVICES:
        raise ValueError(f"--device must be one of {DEVICES}, got {device!r}")
    if _RUNTIME is not None:
        if _RUNTIME.device != device:
            raise ValueError(f"runtime already initialised for {_RUNTIME.device!r}; cannot switch to {device!r}")
        return _RUNTIME
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but torch sees no CUDA device (CPU build or no GPU)")

    threads = cpu_threads or os.cpu_count() or 1
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    with stdout_to_stderr():
        import taichi as ti

        arch = ti.cuda if device == "cuda" else ti.cpu
        ti.init(arch=arch, cpu_max_num_threads=threads, offline_cache=True, debug=debug, log_level=ti.WARN,
                default_fp=ti.f32, default_ip=ti.i32)
    _RUNTIME = Runtime(device=device, torch_device=torch.device(device), cpu_threads=threads)
    return _RUNTIME


def current() -> Runtime:
    """The initialised runtime; initialises for CPU when nothing chose a device yet."""
    return _RUNTIME if _RUNTIME is not None else init("cpu")


def seed_everything(seed: int) -> None:
    """Seed Python, numpy and torch global generators (library code uses explicit generators)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
