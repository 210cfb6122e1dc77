"""Wall-clock timing that means something on CUDA too, and latency percentiles."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def sync() -> None:
    """Wait for queued GPU work (Taichi and torch), so that a wall-clock timing covers it."""
    import taichi as ti
    import torch

    ti.sync()
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def timed(fn: Callable[[], object], repeats: int) -> float:
    """Seconds per call of ``fn`` over ``repeats`` calls, after one warm-up call."""
    fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync()
    return (time.perf_counter() - t0) / repeats


def latency_stats(ms: list[float]) -> dict[str, float]:
    """p50, p99, max and mean of millisecond samples, and their count."""
    a = np.asarray(ms)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()), "mean_ms": float(a.mean()), "samples": int(a.size)}
