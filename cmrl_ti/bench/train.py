"""``cmrl bench train``: end-to-end PPO env-steps per second (simulation + encoder + update), no evaluations."""

from __future__ import annotations

import platform
import tempfile
from dataclasses import replace
from typing import Any

import numpy as np

from ..config import Config
from ..runtime import Runtime


def bench_train(cfg: Config, rt: Runtime, iterations: int = 10, variant: str = "cmrl") -> dict[str, Any]:
    """rsl-rl's own steps/s over ``iterations`` PPO iterations (after 2 warm-up ones) with the ``cmrl`` (VAE
    mean + LSTM, read out as ``train.memory_features``, with ``train.memory_swap``) or ``carl`` (VAE mean) encoder;
    random frozen weights cost the same as trained ones.
    """
    from ..represent.encoder import FrozenEncoder
    from ..sim.scene import generate_pool
    from ..sim.scene_batch import pack_scenes
    from ..train.ppo import PPOTrainer

    cam = cfg.camera
    enc = FrozenEncoder.random(cam.height_px, cam.width_px, cam.max_range_m, seed=0, device=rt.torch_device)
    enc = enc.with_memory_features(cfg.train.memory_features)
    if variant == "carl":
        enc = FrozenEncoder(enc.vae, None, variant="carl", max_range_m=cam.max_range_m, device=rt.torch_device)
    pool = pack_scenes(generate_pool(cfg, cfg.scene.pool_size, cfg.seed), rt.torch_device)
    stage = replace(cfg.train.final, max_iterations=iterations + 2, checkpoint_every=10 ** 6)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = PPOTrainer(cfg, stage, pool, enc, tmp, device=rt.torch_device, eval_plan=None,
                             memory_swap=cfg.train.memory_swap, memory_hold=cfg.train.memory_hold)
        trainer.run()
    fps = np.array(trainer.fps[2:])
    swap = cfg.train.memory_swap if enc.memory is not None else 0.0
    hold = cfg.train.memory_hold if enc.memory is not None else 0.0
    return {"variant": variant, "features": enc.feature_dim, "memory_swap": swap, "memory_hold": hold,
            "num_envs": trainer.env.num_envs,
            "steps_per_iteration": trainer.steps_per_iteration, "iterations": int(fps.size), "threads": rt.cpu_threads,
            "env_steps_per_s_mean": float(fps.mean()), "env_steps_per_s_min": float(fps.min()),
            "s_per_iteration": float(trainer.steps_per_iteration / fps.mean()), "platform": platform.processor()}
