"""``cmrl bench ...``: throughput figures printed as JSON (speed targets live here, not in tests).

This module parses arguments and prints; the measurements are in :mod:`cmrl_ti.bench`.
"""

from __future__ import annotations

import argparse

from .common import CommandError, build_config, config_options, output_dir, positive_int, print_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON on stdout)")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    c = bsub.add_parser("ca", parents=[config_options()], help="collision-aware preprocessing images/s",
                        description="Renders a batch of depth images from random starts in generated garages, then "
                                    "times CollisionAwareProcessor on it: images/s and milliseconds per batch for "
                                    "each stage.")
    c.add_argument("--images", type=positive_int, default=512, help="images per batch (default 512)")
    c.add_argument("--preset", default="nominal", help="scene preset (default nominal)")
    c.add_argument("--scenes", type=positive_int, default=16, help="generated scenes the images come from (default 16)")
    c.add_argument("--repeats", type=positive_int, default=10, help="timed batches (default 10)")
    c.set_defaults(func=run_ca)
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


def run_sim(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.bench.sim import bench_sim

    cfg = build_config(args, **{"scene.preset": args.preset, "num_envs": args.envs,
                                "scene.pool_size": args.pool})
    rt = runtime.init(args.device, cpu_threads=args.threads)
    print_json(bench_sim(cfg, rt, steps=args.steps, reference_steps=args.reference_steps))
    return 0


def run_ca(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.bench.ca import bench_ca

    cfg = build_config(args, **{"scene.preset": args.preset})
    rt = runtime.init(args.device, cpu_threads=args.threads)
    print_json(bench_ca(cfg, rt, images=args.images, scenes=args.scenes, repeats=args.repeats))
    return 0


def run_encoder(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.bench.encoder import bench_encoder

    cfg = build_config(args)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    result = bench_encoder(args.envs, cfg.camera.height_px, cfg.camera.width_px, args.steps,
                           max_range_m=cfg.camera.max_range_m, device=rt.torch_device)
    print_json({"benchmark": "encoder", "device": rt.device, "threads": rt.cpu_threads, "profile": cfg.camera.profile,
                **result})
    return 0


def run_deploy(args: argparse.Namespace) -> int:
    import tempfile

    from cmrl_ti import runtime
    from cmrl_ti.agent.manifest import read_manifest
    from cmrl_ti.bench.deploy import CompetingLoad, bench_hil, bench_inference, bench_loopback

    read_manifest(args.policy)
    cfg = build_config(args)
    if args.hil_scenes > 0:
        output_dir(args.out)
    runtime.init("cpu", cpu_threads=1)
    passthrough = [a for o in args.overrides for a in ("--set", o)]
    out = {"policy": args.policy, "inference": bench_inference(args.policy, cfg, frames=args.frames)}
    if args.loopback_frames > 0:
        out["loopback"] = bench_loopback(args.policy, cfg, frames=args.loopback_frames, runtime=args.runtime,
                                         config_args=passthrough)
        out["transport_floor"] = bench_loopback(args.policy, cfg, frames=args.loopback_frames, echo=True)
        if args.load != "none":
            with tempfile.TemporaryDirectory() as tmp, CompetingLoad(args.load, args.policy, tmp) as load:
                out["loopback_under_load"] = {"load": load.description, **bench_loopback(
                    args.policy, cfg, frames=args.loopback_frames, runtime=args.runtime, config_args=passthrough)}
    if args.hil_scenes > 0:
        out["hil"] = bench_hil(args.policy, cfg, args.out, scenes=args.hil_scenes, config_args=passthrough)
    print_json(out)
    return 0


def run_dashboard(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cmrl_ti import runtime
    from cmrl_ti.bench.dashboard import bench_dashboard

    cfg = build_config(args)
    policy = args.policy or ("policies/cmrl" if Path("policies/cmrl/manifest.json").is_file() else "baseline/reactive")
    runtime.init(args.device, cpu_threads=args.threads)
    try:
        result = bench_dashboard(cfg, policy, drones=args.drones, seconds=args.seconds, browser=args.browser)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    print_json(result)
    return 0


def run_train(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.bench.train import bench_train

    cfg = build_config(args)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    print_json(bench_train(cfg, rt, iterations=args.iterations, variant=args.variant))
    return 0
