"""``cmrl eval``: the paper's evaluation protocol (or one scene file) for one or more policies."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

from cmrl_ti.progress import progress_bar

from .common import CommandError, build_config, config_options, output_dir, output_file

if TYPE_CHECKING:
    import torch

    from cmrl_ti.agent.base import Policy
    from cmrl_ti.config import Config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", parents=[config_options()], help="evaluate policies with the paper's protocol",
        description="Fly every policy through identical scenes, starts and goals: each preset, each of its "
                    "density radii, each repetition (a fresh layout), each flight. Writes results.json, "
                    "flights.csv, table.md, density.png and trajectories.png to --out.")
    p.add_argument("--policy", nargs="+", metavar="POLICY",
                   help="policy folders (policies/cmrl ...) or built-in names (baseline/reactive)")
    p.add_argument("--envs", default="all", help="all (the six test presets), nominal, or a comma list")
    p.add_argument("--protocol", default="quick",
                   choices=("quick", "full", "training", "validation", "single-obstacle"),
                   help="quick: 2 repetitions x 50 flights; full: 8 x 500; validation: nominal obstacles at "
                        "radii 2.0-3.5 m; single-obstacle: one cylinder on the start-goal line, 1 cm to 5 m "
                        "(--flights per diameter x distance x offset, default 2) (default quick)")
    p.add_argument("--seed", type=int, default=0, help="protocol seed (layouts and endpoints derive from it)")
    p.add_argument("--scene", help="fly this scene file instead of the protocol")
    p.add_argument("--flights", type=int, default=None,
                   help="flights per layout (default: the protocol's; with --scene: 1, its own start and goal)")
    p.add_argument("--repetitions", type=int, default=None, help="override the protocol's repetitions")
    p.add_argument("--batch-envs", type=int, default=4096, help="flights flown in parallel (default 4096)")
    p.add_argument("--plan-cache", default=None, metavar="DIR",
                   help="cache of layouts, endpoints and shortest paths (default ~/.cache/cmrl_ti/plans; 'off')")
    p.add_argument("--sampling", choices=("point", "footprint"), default=None,
                   help="render depth this way for every policy, also one trained with the other sampling (a "
                        "sensor stress test: with point, a pole thinner than a pixel shows in some frames only); "
                        "default: the configuration's, which each policy must match")
    p.add_argument("--out", help="output folder, e.g. results/NAME")
    p.add_argument("--plan-only", action="store_true",
                   help="only build the protocol's flight plan into --plan-cache (or find it there) and print its "
                        "key; flies nothing, needs no --policy or --out (e.g. ahead of several evaluations)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (results and tables only)")
    p.set_defaults(func=run)
    esub = p.add_subparsers(dest="eval_command", required=False, metavar="[repr|compare]")
    r = esub.add_parser("repr", parents=[config_options()], help="representation quality of trained VAEs",
                        description="Held-out reconstruction MSE and the thin-obstacle score (fraction of thin-pole "
                                    "pixels, rendered with ground-truth masks in ultra-small and small garages, "
                                    "whose reconstruction lies within d_uav of the CA target) for each VAE.")
    r.add_argument("--vae", nargs="+", required=True, help="folders with vae.pt (cmrl train vae --out)")
    r.add_argument("--data", help="dataset folder for the held-out MSE")
    r.add_argument("--frames", type=int, default=256, help="thin-obstacle frames per preset (default 256)")
    r.add_argument("--seed", type=int, default=0, help="seed of the thin-obstacle frames")
    r.add_argument("--out", help="also write the report as JSON here")
    r.set_defaults(func=run_repr)
    c = esub.add_parser("compare", help="variants over several training runs (seeds) on the same flights",
                        description="Group the success rates of several trained policies, each from a cmrl eval "
                                    "results folder, by a label (e.g. the variant), and give per preset each "
                                    "label's mean, sample std and range over its runs, and a Welch t-test of every "
                                    "label against the first. Every run of a preset must come from the same "
                                    "protocol, seed and camera. Prints the table; --out also writes compare.md, "
                                    "compare.json and compare.png.")
    c.add_argument("--run", action="append", required=True, metavar="LABEL=RESULTS_DIR[:POLICY]",
                   help="one run: its label and results folder (POLICY names one of several policies in it); "
                        "repeat for every run, the first label is the reference")
    c.add_argument("--envs", default=None, help="comma list of presets (default: every preset the results hold)")
    c.add_argument("--out", help="output folder for compare.md, compare.json and compare.png")
    c.set_defaults(func=run_compare)


def with_sampling(cfg: Config, sampling: str | None) -> Config:
    """``cfg`` with its camera's depth sampling set to ``sampling`` (unchanged for ``None``)."""
    from dataclasses import replace

    return cfg if sampling is None else replace(cfg, camera=replace(cfg.camera, sampling=sampling))


def policies_for(args: argparse.Namespace, cfg: Config, device: torch.device) -> list[str | tuple[str, Policy]]:
    """The policies to fly: their names, or, under ``--sampling``, loaded with the sampling check off."""
    if args.sampling is None:
        return list(args.policy)
    from cmrl_ti.agent.loading import load_policy

    return [(spec, load_policy(spec, cfg, device, check_sampling=False)) for spec in args.policy]


def check_counts(args: argparse.Namespace) -> None:
    """Refuse a count option below 1 before any work."""
    for name, value in (("--flights", args.flights), ("--repetitions", args.repetitions),
                        ("--batch-envs", args.batch_envs)):
        if value is not None and value < 1:
            raise CommandError(f"{name} must be >= 1, got {value}")


def protocol_plan(spec, cfg: Config, cache: Path | None, bar):
    """The protocol's flight plan from ``cache``, or built (and stored there) with a progress task on ``bar``."""
    from cmrl_ti.evaluate.plan_cache import cached_plan
    from cmrl_ti.evaluate.protocol import build_plan

    task = bar.add_task("layouts and shortest paths", total=None)
    return cached_plan(spec, cfg, cache, lambda: build_plan(
        spec, cfg, progress=lambda done, total: bar.update(task, completed=done, total=total)))


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from cmrl_ti import runtime
    from cmrl_ti.agent.manifest import camera_signature, check_camera, read_manifest
    from cmrl_ti.evaluate.metrics import summarize
    from cmrl_ti.evaluate.protocol import make_protocol, parse_presets
    from cmrl_ti.sim.plans import plan_for_scene
    from cmrl_ti.sim.scene import Scene

    if args.plan_only:
        return run_plan_only(args)
    if not args.policy or not args.out:
        raise CommandError("cmrl eval needs --policy and --out (or the subcommand: cmrl eval repr ...)")
    check_counts(args)
    cfg = with_sampling(build_config(args), args.sampling)
    for spec in args.policy:  # fail before any work (layouts can take minutes) on a bad policy folder
        if "/" in spec and not spec.startswith("baseline/"):
            check_camera(read_manifest(spec), cfg.camera, spec, check_sampling=args.sampling is None)
    scene = Scene.load(args.scene) if args.scene else None
    protocol = scene is None and args.protocol != "single-obstacle"  # a named protocol's layouts, cached
    spec = make_protocol(args.protocol, parse_presets(args.envs), args.seed, repetitions=args.repetitions,
                         flights=args.flights) if protocol else None
    from cmrl_ti.evaluate.plan_cache import default_cache_dir

    cache = output_dir(args.plan_cache or default_cache_dir(), "--plan-cache") \
        if protocol and args.plan_cache != "off" else None
    output_dir(args.out)  # every input checked above: nothing is created for a bad one
    console = Console(stderr=True)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    if args.protocol == "single-obstacle" and not args.scene:
        return run_single_obstacle(args, cfg, rt, console)
    t0 = time.perf_counter()
    with progress_bar(not args.no_progress, console=console, info=False) as bar:
        if scene is not None:
            plan = plan_for_scene(scene, cfg, flights=args.flights or 1, seed=args.seed)
        else:
            plan = protocol_plan(spec, cfg, cache, bar)
        tasks = {p: bar.add_task(f"flying {p}", total=plan.size) for p in args.policy}
        from cmrl_ti.evaluate.runner import evaluate

        rows, samples, timing = evaluate(policies_for(args, cfg, rt.torch_device), plan, cfg, rt.torch_device,
                                         batch_envs=args.batch_envs,
                                         progress=lambda p, k: bar.advance(tasks[p], k))
    timing.update(plan.timing_s)
    timing["wall_s"] = time.perf_counter() - t0
    summary = summarize(plan, rows, args.policy, camera_signature(cfg.camera))
    from cmrl_ti.evaluate.report import format_table, write_report

    paths = write_report(Path(args.out), summary, rows, samples)
    paths["timing"] = Path(args.out) / "timing.json"
    paths["timing"].write_text(json.dumps({k: round(v, 3) for k, v in timing.items()}, indent=2) + "\n")
    print(format_table(summary))
    print(f"\n{plan.size} flights x {len(args.policy)} policies in {timing['wall_s']:.1f} s -> "
          + ", ".join(str(p) for p in paths.values()))
    return 0


def run_plan_only(args: argparse.Namespace) -> int:
    """``--plan-only``: build the named protocol's plan into the plan cache (a no-op when it is there)."""
    from rich.console import Console

    from cmrl_ti import runtime
    from cmrl_ti.evaluate.plan_cache import default_cache_dir, plan_key
    from cmrl_ti.evaluate.protocol import make_protocol, parse_presets

    if args.scene or args.protocol == "single-obstacle":
        raise CommandError("--plan-only builds a named protocol's plan (quick, full, training, validation); "
                           "a --scene or the single-obstacle protocol has nothing to cache")
    if args.plan_cache == "off":
        raise CommandError("--plan-only writes into the plan cache: give --plan-cache DIR, not 'off'")
    check_counts(args)
    cfg = build_config(args)
    spec = make_protocol(args.protocol, parse_presets(args.envs), args.seed, repetitions=args.repetitions,
                         flights=args.flights)
    cache = output_dir(args.plan_cache or default_cache_dir(), "--plan-cache")
    runtime.init(args.device, cpu_threads=args.threads)
    t0 = time.perf_counter()
    with progress_bar(not args.no_progress, console=Console(stderr=True), info=False) as bar:
        plan = protocol_plan(spec, cfg, cache, bar)
    state = "found in the cache" if plan.timing_s.get("plan_cached") else "built"
    print(f"plan {plan_key(spec, cfg)} ({args.protocol}, {', '.join(spec.presets)}, seed {args.seed}): "
          f"{plan.size} flights in {len(plan.scenes)} layouts, {state} in {time.perf_counter() - t0:.1f} s "
          f"-> {cache}")
    return 0


def run_single_obstacle(args: argparse.Namespace, cfg, rt, console) -> int:

    from cmrl_ti.evaluate.runner import evaluate
    from cmrl_ti.evaluate.single_obstacle import (
        build_single_obstacle_plan,
        format_single_obstacle,
        summarize_single_obstacle,
        write_single_obstacle,
    )

    t0 = time.perf_counter()
    sop = build_single_obstacle_plan(cfg, flights=args.flights or 2, seed=args.seed)
    with progress_bar(not args.no_progress, console=console, info=False) as bar:
        tasks = {p: bar.add_task(f"flying {p}", total=sop.plan.size) for p in args.policy}
        rows, _, _ = evaluate(policies_for(args, cfg, rt.torch_device), sop.plan, cfg, rt.torch_device,
                              batch_envs=args.batch_envs,
                              samples_per_preset=0, progress=lambda p, k: bar.advance(tasks[p], k))
    summary = summarize_single_obstacle(sop, rows, args.policy)
    paths = write_single_obstacle(Path(args.out), summary, rows)
    print(format_single_obstacle(summary))
    print(f"\n{sop.plan.size} flights x {len(args.policy)} policies in {time.perf_counter() - t0:.1f} s -> "
          + ", ".join(str(p) for p in paths.values()))
    return 0


def run_repr(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.evaluate.representation import evaluate_vae, thin_obstacle_frames
    from cmrl_ti.represent.dataset import load_dataset

    cfg = build_config(args)
    if args.out:
        output_file(args.out)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    from cmrl_ti.represent.collision_aware import collision_aware

    data = load_dataset(args.data) if args.data else None
    depth, mask = thin_obstacle_frames(cfg, frames_per_preset=args.frames, seed=args.seed, device=rt.torch_device)
    ca = collision_aware(depth, cfg.camera, cfg.represent.ca)
    report = [evaluate_vae(v, cfg, data=data, thin=(depth, mask), ca_target=ca, device=rt.torch_device)
              for v in args.vae]
    for r in report:
        mse = f"{r['heldout_mse_m2']:.4f} m^2" if "heldout_mse_m2" in r else "-"
        print(f"{r['vae']} (target {r['target']}): held-out MSE {mse}, thin-obstacle score "
              f"{r['thin_obstacle_score']:.3f} over {r['thin_pixels']} pixels")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from cmrl_ti.evaluate.compare import compare, format_compare_table, load_scores, plot_compare
    from cmrl_ti.fileio import atomic_write_text

    presets = [p.strip() for p in args.envs.split(",") if p.strip()] if args.envs else None
    comparison = compare(load_scores(args.run), presets)  # every input read and checked before --out is made
    out = output_dir(args.out) if args.out else None
    table = format_compare_table(comparison)
    print(table)
    if out is not None:
        atomic_write_text(out / "compare.md", table)
        atomic_write_text(out / "compare.json", json.dumps(comparison, indent=2) + "\n")
        plot_compare(comparison, out / "compare.png")
        print(f"-> {out / 'compare.md'}, {out / 'compare.json'}, {out / 'compare.png'}")
    return 0
