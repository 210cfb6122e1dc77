"""``cmrl bench sim``: the full environment step and the renderer alone, against the reference renderer."""

from __future__ import annotations

import platform
import time
from typing import Any

import torch

from ..config import Config
from ..runtime import Runtime
from .timing import timed


def bench_sim(cfg: Config, rt: Runtime, steps: int = 60, reference_steps: int = 2) -> dict[str, Any]:
    """Env-steps/s of render + dynamics + collision + reward + observation (with auto-reset), render frames/s,
    a full reset, and the same step with the brute-force torch reference renderer, in one run.
    """
    from ..sim.reference import ReferenceRenderer
    from ..sim.scene import generate_pool
    from ..sim.scene_batch import pack_scenes
    from ..task.vec_env import CmrlVecEnv

    t0 = time.perf_counter()
    scenes = generate_pool(cfg, cfg.scene.pool_size, cfg.seed)
    pool_s = time.perf_counter() - t0
    batch = pack_scenes(scenes, rt.torch_device)
    t0 = time.perf_counter()
    env = CmrlVecEnv(cfg, batch, device=rt.torch_device)  # compiles kernels on first use
    setup_s = time.perf_counter() - t0
    gen = torch.Generator(device=rt.torch_device).manual_seed(0)
    n = env.num_envs

    def step():
        actions = torch.rand((n, 4), generator=gen, device=rt.torch_device) * 2.0 - 1.0
        actions[:, 0] = actions[:, 0].abs()  # mostly forward, so episodes end and auto-reset is exercised
        env.step(actions)

    with torch.inference_mode():
        step_s = timed(step, steps)
        render_s = timed(env.world.render, steps)
        reset_s = timed(lambda: env.world.reset(), 5)
        resets = env.outcome_counts.copy()
        visible = float(env.world.renderer.vis_count.float().mean())
        env.world.renderer = ReferenceRenderer(cfg.camera, n, rt.torch_device)
        ref_step_s = timed(step, reference_steps)
        ref_render_s = timed(env.world.render, reference_steps)
    sim_rate = n / step_s
    ref_rate = n / ref_step_s
    return {
        "benchmark": "sim",
        "device": rt.device,
        "machine": f"{platform.machine()} {rt.cpu_threads} threads",
        "envs": n,
        "profile": cfg.camera.profile,
        "resolution": [cfg.camera.height_px, cfg.camera.width_px],
        "sampling": cfg.camera.sampling,
        "preset": cfg.scene.preset,
        "mean_cylinders_per_scene": float(batch.counts.float().mean()),
        "mean_visible_cylinders": round(visible, 2),
        "env_steps_per_s": round(sim_rate, 1),
        "render_frames_per_s": round(n / render_s, 1),
        "reset_all_envs_ms": round(reset_s * 1e3, 2),
        "episodes_ended_during_timing": resets,
        "reference_env_steps_per_s": round(ref_rate, 1),
        "reference_render_frames_per_s": round(n / ref_render_s, 1),
        "speedup_vs_reference": round(sim_rate / ref_rate, 1),
        "scene_pool": {"scenes": len(scenes), "generate_s": round(pool_s, 3),
                       "ms_per_scene": round(pool_s / len(scenes) * 1e3, 2)},
        "setup_s_incl_kernel_compile": round(setup_s, 2),
    }
