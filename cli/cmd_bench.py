"""``cmrl bench ...``: throughput figures printed as JSON (speed targets live here, not in tests)."""

from __future__ import annotations

import argparse
import platform
import time

from . import cmd_bench_ca
from .common import build_config, config_options, output_dir, print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON on stdout)")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    cmd_bench_ca.register_bench(bsub)
    e = bsub.add_parser("encoder", parents=[config_options()], help="frozen encoder env-steps/s (VAE mu + LSTM)",
                        description="Env-steps/s of the frozen encoder at the camera's resolution: VAE mean alone "
                                    "and VAE mean + one LSTM step, 512 environments by default.")
    e.add_argument("--envs", type=int, default=512, help="parallel environments (default 512)")
    e.add_argument("--steps", type=int, default=50, help="timed steps (default 50)")
    e.set_defaults(func=run_encoder)
    s = bsub.add_parser("sim", parents=[config_options()], help="simulator env-steps/s and render frames/s",
                        description="Times the full environment step (render + dynamics + collision + reward + "
                                    "observation, with auto-reset) and the renderer alone, and the same step with "
                                    "the brute-force torch reference renderer in the same run.")
    s.add_argument("--envs", type=int, default=512, help="parallel environments (default 512)")
    s.add_argument("--preset", default="nominal", help="scene preset (default nominal)")
    s.add_argument("--steps", type=int, default=60, help="timed environment steps (default 60)")
    s.add_argument("--reference-steps", type=int, default=2, help="timed steps with the reference renderer")
    s.add_argument("--pool", type=int, default=None, help="scene pool size (default: config scene.pool_size)")
    s.set_defaults(func=run_sim)
    d = bsub.add_parser("deploy", parents=[config_options()], help="deployment inference time and loopback latency",
                        description="Per-frame inference (encoder + LSTM + actor, batch 1, one thread; torch and "
                                    "onnxruntime) and depth-published -> command-received latency over zenoh on "
                                    "loopback with a policy node process, next to the transport floor (the "
                                    "same exchange with an echo node instead of the policy: zenoh and the "
                                    "processes alone).")
    d.add_argument("--policy", default="policies/cmrl", help="policy folder (default policies/cmrl)")
    d.add_argument("--frames", type=int, default=500, help="frames for the inference timing")
    d.add_argument("--loopback-frames", type=int, default=200, help="frames over loopback (10 Hz; 0 skips)")
    d.add_argument("--runtime", choices=("torch", "onnx"), default="onnx", help="policy node's engine")
    d.add_argument("--load", choices=("none", "eval", "busy"), default="none",
                   help="also measure the loopback under a stated competing load: a cmrl eval on every core, or "
                        "one busy loop per core (default none: idle figures only)")
    d.add_argument("--hil-scenes", type=int, default=0,
                   help="also fly this many nominal layouts in simulation and in HIL and compare (real time)")
    d.add_argument("--out", default="out/bench-deploy", help="folder for the HIL comparison's scenes and logs")
    d.set_defaults(func=run_deploy)
    t = bsub.add_parser("train", parents=[config_options()], help="end-to-end PPO env-steps/s (sim + encoder + update)",
                        description="PPO iterations on the real environment with the CMRL encoder (VAE mean + "
                                    "LSTM; random frozen weights cost the same as trained ones): rsl-rl's own "
                                    "steps/s figure (collection + update), no evaluations.")
    t.add_argument("--iterations", type=int, default=10, help="timed iterations (default 10, after 2 warm-up)")
    t.add_argument("--variant", choices=("cmrl", "carl"), default="cmrl", help="encoder with or without the LSTM")
    t.set_defaults(func=run_train)
    b = bsub.add_parser("dashboard", parents=[config_options()], help="dashboard update rate with N drones",
                        description="Run the dashboard loop (simulation + scene and panel updates) for a while, "
                                    "optionally with a headless Chromium showing the page, and report the "
                                    "achieved display rate and frame times.")
    b.add_argument("--drones", type=int, default=16, help="drones (default 16)")
    b.add_argument("--policy", default=None, help="policy (default policies/cmrl if shipped, else the baseline)")
    b.add_argument("--seconds", type=float, default=20.0, help="duration (default 20)")
    b.add_argument("--browser", action="store_true", help="keep a headless Chromium connected during the run")
    b.set_defaults(func=run_dashboard)


def _sync() -> None:
    """Wait for queued GPU work (Taichi and torch) so wall-clock timings mean something on CUDA."""
    import taichi as ti
    import torch

    ti.sync()
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _timed(fn, repeats: int) -> float:
    """Seconds per call of ``fn`` over ``repeats`` calls (after one warm-up call)."""
    fn()
    _sync()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    _sync()
    return (time.perf_counter() - t0) / repeats


def run_sim(args: argparse.Namespace) -> int:
    import torch

    from cmrl_ti import runtime
    from cmrl_ti.sim.reference import ReferenceRenderer
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes

    cfg = build_config(args, **{"scene.preset": args.preset, "num_envs": args.envs,
                                "scene.pool_size": args.pool})
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.task.vec_env import CmrlVecEnv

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
        step_s = _timed(step, args.steps)
        render_s = _timed(env.world.render, args.steps)
        reset_s = _timed(lambda: env.world.reset(), 5)
        resets = env.outcome_counts.copy()
        visible = float(env.world.renderer.vis_count.float().mean())
        env.world.renderer = ReferenceRenderer(cfg.camera, n, rt.torch_device)
        ref_step_s = _timed(step, args.reference_steps)
        ref_render_s = _timed(env.world.render, args.reference_steps)
    sim_rate = n / step_s
    ref_rate = n / ref_step_s
    print_json({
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
    })
    return 0


def run_encoder(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime

    cfg = build_config(args)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.represent.encoder import bench_encoder

    result = bench_encoder(args.envs, cfg.camera.height_px, cfg.camera.width_px, args.steps,
                           max_range_m=cfg.camera.max_range_m, device=rt.torch_device)
    print_json({"benchmark": "encoder", "device": rt.device, "threads": rt.cpu_threads, "profile": cfg.camera.profile,
                **result})
    return 0


def run_deploy(args: argparse.Namespace) -> int:
    import tempfile

    from cmrl_ti import runtime
    from cmrl_ti.agent.manifest import read_manifest
    from cmrl_ti.deploy.bench import bench_hil, bench_inference, bench_loopback

    read_manifest(args.policy)
    cfg = build_config(args)
    if args.hil_scenes > 0:
        output_dir(args.out)
    runtime.init("cpu", cpu_threads=1)
    out = {"policy": args.policy, "inference": bench_inference(args.policy, cfg, frames=args.frames)}
    if args.loopback_frames > 0:
        passthrough = [a for o in args.overrides for a in ("--set", o)]
        out["loopback"] = bench_loopback(args.policy, cfg, frames=args.loopback_frames, runtime=args.runtime,
                                         config_args=passthrough)
        out["transport_floor"] = bench_loopback(args.policy, cfg, frames=args.loopback_frames, echo=True)
        if args.load != "none":
            from cmrl_ti.deploy.bench import CompetingLoad

            with tempfile.TemporaryDirectory() as tmp, CompetingLoad(args.load, args.policy, tmp) as load:
                out["loopback_under_load"] = {"load": load.description, **bench_loopback(
                    args.policy, cfg, frames=args.loopback_frames, runtime=args.runtime, config_args=passthrough)}
    if args.hil_scenes > 0:
        out["hil"] = bench_hil(args.policy, cfg, args.out, scenes=args.hil_scenes,
                               config_args=[a for o in args.overrides for a in ("--set", o)])
    print_json(out)
    return 0


def run_dashboard(args: argparse.Namespace) -> int:
    import shutil
    import socket
    import subprocess
    import threading
    from pathlib import Path

    import numpy as np
    from cmrl_ti.dashboard.app import Dashboard, make_settings

    from cmrl_ti import runtime

    cfg = build_config(args)
    policy = args.policy or ("policies/cmrl" if Path("policies/cmrl/manifest.json").is_file() else "baseline/reactive")
    runtime.init(args.device, cpu_threads=args.threads)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dash = Dashboard(cfg, make_settings("mixed", 0, policy, args.drones), port=port)
    frame_ms: list[float] = []
    last = [time.perf_counter()]

    def on_frame(d) -> None:
        now = time.perf_counter()
        frame_ms.append(1e3 * (now - last[0]))
        last[0] = now

    browser = None
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if args.browser:
        if chromium is None:
            raise SystemExit("cmrl: error: --browser needs Debian's chromium")

        def open_page() -> None:
            nonlocal browser
            time.sleep(1.0)
            browser = subprocess.Popen([chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                                        "--enable-unsafe-swiftshader", "--window-size=1280,800",
                                        "--remote-debugging-port=0", f"http://127.0.0.1:{port}/"],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        threading.Thread(target=open_page, daemon=True).start()
    try:
        dash.run(duration_s=args.seconds, on_frame=on_frame)
    finally:
        if browser is not None:
            browser.kill()
    ms = np.array(frame_ms[5:])
    print_json({"drones": args.drones, "policy": policy, "seconds": args.seconds, "browser": bool(args.browser),
                "target_hz": dash.rate_hz, "achieved_hz": float(1e3 / ms.mean()), "frame_ms_p50": float(np.percentile(ms, 50)),
                "frame_ms_p99": float(np.percentile(ms, 99)), "sim_time_s": dash.sim.sim_time_s,
                "flights": dash.sim.counters.flights})
    return 0


def run_train(args: argparse.Namespace) -> int:
    import tempfile
    from dataclasses import replace

    import numpy as np

    from cmrl_ti import runtime
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.train.ppo import PPOTrainer

    cfg = build_config(args)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    cam = cfg.camera
    enc = FrozenEncoder.random(cam.height_px, cam.width_px, cam.max_range_m, seed=0, device=rt.torch_device)
    if args.variant == "carl":
        enc = FrozenEncoder(enc.vae, None, variant="carl", max_range_m=cam.max_range_m, device=rt.torch_device)
    pool = pack_scenes(generate_pool(cfg, cfg.scene.pool_size, cfg.seed), rt.torch_device)
    stage = replace(cfg.train.final, max_iterations=args.iterations + 2, checkpoint_every=10 ** 6)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = PPOTrainer(cfg, stage, pool, enc, tmp, device=rt.torch_device, eval_plan=None)
        trainer.run()
    fps = np.array(trainer.fps[2:])
    print_json({"variant": args.variant, "num_envs": trainer.env.num_envs, "steps_per_iteration":
                trainer.steps_per_iteration, "iterations": int(fps.size), "threads": rt.cpu_threads,
                "env_steps_per_s_mean": float(fps.mean()), "env_steps_per_s_min": float(fps.min()),
                "s_per_iteration": float(trainer.steps_per_iteration / fps.mean()), "platform": platform.processor()})
    return 0
