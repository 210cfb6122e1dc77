"""``cmrl bench encoder``: env-steps per second of the frozen encoder (VAE mean, and VAE mean + one LSTM step)."""

from __future__ import annotations

import time
from typing import Any

import torch

from ..represent.encoder import FrozenEncoder


def bench_encoder(num_envs: int = 512, height: int = 64, width: int = 64, steps: int = 50, *,
                  max_range_m: float = 10.0, warmup: int = 5, threads: int | None = None,
                  device: torch.device | str = "cpu") -> dict[str, Any]:
    """Env-steps per second of the frozen encoder: VAE mean alone and VAE mean + LSTM step.

    Random weights (speed does not depend on them) and random depth; about 1 % of the environments reset per
    step, as in training. ``threads`` sets torch's intra-op threads for the run (restored afterwards). Returns
    counts, rates (``mu_steps_per_s``, ``mu_lstm_steps_per_s``) and milliseconds per batched step.

    On a 2-core CPU shared with other busy processes, two OpenMP threads can be several times slower than one
    (each parallel region waits for a descheduled thread): compare ``threads=1`` and ``threads=2``.
    """
    if threads is None:
        return _bench(num_envs, height, width, steps, max_range_m, warmup, device)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _bench(num_envs, height, width, steps, max_range_m, warmup, device)
    finally:
        torch.set_num_threads(before)


def _bench(num_envs: int, height: int, width: int, steps: int, max_range_m: float, warmup: int,
           device: torch.device | str) -> dict[str, Any]:
    gen = torch.Generator().manual_seed(0)
    full = FrozenEncoder.random(height, width, max_range_m, seed=0, device=device)
    mu_only = FrozenEncoder(full.vae, None, variant="carl", max_range_m=max_range_m, device=device)
    depth = (torch.rand(steps + warmup, num_envs, height, width, generator=gen) * max_range_m).to(device)
    resets = (torch.rand(steps + warmup, num_envs, generator=gen) < 0.01).to(device)
    out: dict[str, Any] = {"num_envs": num_envs, "height_px": height, "width_px": width, "steps": steps,
                           "threads": torch.get_num_threads(), "device": str(device)}
    for name, enc in (("mu", mu_only), ("mu_lstm", full)):
        for i in range(warmup):
            enc(depth[i], resets[i])
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for i in range(warmup, warmup + steps):
            enc(depth[i], resets[i])
        if torch.device(device).type == "cuda":
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        out[f"{name}_steps_per_s"] = num_envs * steps / dt
        out[f"{name}_ms_per_step"] = 1e3 * dt / steps
    return out
