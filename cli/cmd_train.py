"""``cmrl train --variant V --out runs/NAME``: the six-stage pipeline; ``cmrl train vae|lstm``: one
representation stage on a recorded dataset; ``cmrl train calibrate``: the calibrate stage on an exported policy;
``cmrl train ensemble``: several seeds' policy folders joined into one.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from .common import CommandError, build_config, config_options, output_dir


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", parents=[config_options()], help="train a variant end to end (or one representation stage)",
        description="Run the paper's pipeline for one variant: initial policy (random frozen encoder), "
                    "collect, represent (VAE, LSTM), the optional refit round (train.refit.source: a "
                    "source run's flights fine-tune the VAE and LSTM), final policy, calibrate (the memory "
                    "variants' memory gain), export to policies/<variant>. Completed "
                    "stages are skipped and PPO resumes from its last checkpoint, so an interrupted run "
                    "continues when the same command is run again. Stages 1-3 are shared between variants "
                    "(see --shared).")
    p.add_argument("--variant", choices=("vanilla", "carl", "merl", "cmrl"), help="which policy to train")
    p.add_argument("--out", help="run folder, e.g. runs/cmrl")
    p.add_argument("--export", default=None, metavar="DIR", help="policy folder to write (default: policies/VARIANT)")
    p.add_argument("--shared", default=None, metavar="DIR",
                   help="folder of artifacts shared between variants (default: shared/ next to --out)")
    p.add_argument("--from-stage", choices=("initial", "collect", "represent", "refit", "final", "calibrate",
                                            "export"),
                   default=None,
                   help="redo this stage and every later one")
    p.add_argument("--encoder", default=None, metavar="DIR",
                   help="train only the final policy, on this saved encoder (e.g. policies/cmrl/encoder): "
                        "stages 1-3 and the refit round are skipped")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the configuration's, 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    p.set_defaults(func=run_pipeline)
    tsub = p.add_subparsers(dest="train_command", required=False, metavar="STAGE")
    v = tsub.add_parser("vae", parents=[config_options()], help="fit the VAE on a dataset",
                        description="Fit the VAE: raw depth in, the collision-aware image (--target ca, CaRL/CMRL) "
                                    "or the raw image itself (--target raw, VanillaRL/MeRL) reconstructed.")
    v.add_argument("--data", required=True, help="dataset folder (cmrl dataset collect)")
    v.add_argument("--target", required=True, choices=("ca", "raw"), help="reconstruction target")
    v.add_argument("--out", required=True, help="output folder, e.g. runs/NAME/vae")
    v.add_argument("--seed", type=int, default=0, help="seed (split, initialisation, shuffling)")
    v.set_defaults(func=run_vae)
    m = tsub.add_parser("lstm", parents=[config_options()], help="fit the LSTM memory on a frozen VAE",
                        description="Fit the LSTM on the frozen VAE's means to reconstruct the frames at t - T and "
                                    "t (the VAE's target kind) through the frozen decoder.")
    m.add_argument("--data", required=True, help="dataset folder")
    m.add_argument("--vae", required=True, help="folder with vae.pt (cmrl train vae --out)")
    m.add_argument("--out", required=True, help="output folder, e.g. runs/NAME/lstm")
    m.add_argument("--seed", type=int, default=0, help="seed (use the VAE's to hold out the same episodes)")
    m.set_defaults(func=run_lstm)
    f = tsub.add_parser("finetune", parents=[config_options()], help="adapt a policy's VAE + LSTM to recorded frames",
                        description="Sim-to-real fine-tuning (paper Section 5.7): continue training the policy's "
                                    "VAE and LSTM on a recorded dataset (cmrl deploy record) at a reduced learning "
                                    "rate, actor frozen, and export a new policy folder.")
    f.add_argument("--data", required=True, help="recorded dataset folder")
    f.add_argument("--policy", required=True, help="policy folder to start from, e.g. policies/cmrl")
    f.add_argument("--out", required=True, help="new policy folder, e.g. policies/cmrl-ft")
    f.add_argument("--lr-scale", type=float, default=0.1, help="learning rate factor (default 0.1)")
    f.add_argument("--epochs", type=int, default=None, help="epochs of each (default: the configuration's)")
    f.set_defaults(func=run_finetune)
    c = tsub.add_parser("calibrate", parents=[config_options()],
                        help="choose an exported policy's memory gain on nominal validation flights",
                        description="The calibrate stage on an exported, uncalibrated policy folder (one whose run "
                                    "folder is gone): fly the validation garages with the LSTM inputs at each gain "
                                    "of train.calibrate.gains, keep the largest gain within noise of the fewest "
                                    "failures, fold it into the actor and export a new folder. The settings come "
                                    "from the policy's config.yaml unless --config is given.")
    c.add_argument("--policy", required=True, help="policy folder, e.g. policies/cmrl")
    c.add_argument("--out", required=True, help="new policy folder (may be --policy itself: replaced whole)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=run_calibrate)
    e = tsub.add_parser("ensemble", parents=[config_options()],
                        help="join policy folders of one variant and one encoder into one (mean action)",
                        description="Average the actors of two or more exported policy folders that share one "
                                    "frozen encoder (PPO seeds trained with `cmrl train --encoder DIR --seed S`) "
                                    "into one actor, exactly, and export it as an ordinary policy folder. Each "
                                    "member keeps its own memory gain. The configuration recorded is the first "
                                    "member's config.yaml unless --config is given.")
    e.add_argument("--policy", required=True, nargs="+", help="two or more policy folders, e.g. runs/cmrl-s*/policy")
    e.add_argument("--out", required=True, help="new policy folder")
    e.set_defaults(func=run_ensemble)


def run_pipeline(args: argparse.Namespace) -> int:
    import torch

    from cmrl_ti import runtime
    from cmrl_ti.train import distributed
    from cmrl_ti.train.pipeline import Pipeline

    if args.variant is None or args.out is None:
        raise CommandError("cmrl train needs --variant and --out (or a stage: cmrl train vae|lstm ...)")
    cfg = build_config(args, seed=args.seed)
    from cmrl_ti.train.pipeline import STAGES

    if args.from_stage is not None and args.from_stage not in STAGES:
        raise CommandError(f"--from-stage must be one of {', '.join(STAGES)}, got {args.from_stage!r}")
    if args.encoder is not None and not Path(args.encoder).is_dir():
        raise CommandError(f"--encoder {args.encoder}: no such folder")
    for flag, path in (("--out", args.out), ("--export", args.export), ("--shared", args.shared)):
        if path is not None:
            output_dir(path, flag)
    ranks = distributed.setup(args.device)  # torchrun: join the job (and pin this rank's GPU) before CUDA starts
    threads = args.threads
    if threads is None and ranks.distributed:  # CPU ranks on one machine share its cores
        threads = max(1, (os.cpu_count() or 1) // int(os.environ.get("LOCAL_WORLD_SIZE", ranks.world_size)))
    rt = runtime.init(args.device, cpu_threads=threads)
    pipe = Pipeline(cfg, args.variant, args.out, export_dir=args.export, shared_dir=args.shared,
                    device=rt.torch_device, progress=not args.no_progress, encoder_from=args.encoder)
    try:
        run = pipe.run(from_stage=args.from_stage)
    finally:
        if ranks.distributed:
            torch.distributed.destroy_process_group()
    if not ranks.main:
        return 0
    final = run["stages"]["final"]
    print(json.dumps({"variant": args.variant, "out": args.out, "export": str(pipe.export_dir),
                      "wall_s": {k: v["wall_s"] for k, v in run["stages"].items()},
                      "final_success_mean": final.get("final_success_mean"),
                      "final_success_std": final.get("final_success_std"),
                      "mean_fps": final.get("mean_fps"),
                      "iterations_to_0.77": final.get("iterations_to_0.77"),
                      "iterations_to_0.90": final.get("iterations_to_0.90"),
                      "memory_gain": run["stages"]["calibrate"].get("gain")}, indent=2, default=float))
    return 0


def run_finetune(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.train.finetune import finetune

    cfg = build_config(args)
    output_dir(args.out)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    out = finetune(args.data, args.policy, args.out, cfg, lr_scale=args.lr_scale, epochs=args.epochs,
                   device=rt.torch_device)
    print(json.dumps({k: out[k] for k in ("finetuned_from", "data", "frames", "lr_scale", "onnx_max_abs_diff")},
                     indent=2))
    return 0


def _policy_config(args: argparse.Namespace, folder: str):
    """The configuration: ``--config`` if given, else the policy folder's ``config.yaml`` (with ``--set``)."""
    if args.config is None:
        args.config = str(Path(folder) / "config.yaml")
        if not Path(args.config).is_file():
            raise CommandError(f"--policy {folder}: not a policy folder with a config.yaml (or pass --config)")
    return build_config(args)


def run_calibrate(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.train.calibrate import calibrate_policy

    cfg = _policy_config(args, args.policy)
    output_dir(args.out)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    out = calibrate_policy(args.policy, args.out, cfg, device=rt.torch_device, progress=not args.no_progress)
    print(json.dumps(out, indent=2, default=float))
    return 0


def run_ensemble(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.train.ensemble import check_members, ensemble_policy

    check_members(args.policy)  # before any work: refuses what cannot be averaged
    cfg = _policy_config(args, args.policy[0])
    output_dir(args.out)
    runtime.init(args.device, cpu_threads=args.threads)
    out = ensemble_policy(args.policy, args.out, cfg)
    print(json.dumps(out, indent=2, default=float))
    return 0


def _dataset_and_config(args: argparse.Namespace):
    from cmrl_ti.represent.dataset import load_dataset

    ds = load_dataset(args.data)
    cfg = build_config(args)
    cam = ds.manifest["camera"]
    if (cam["height_px"], cam["width_px"]) != (cfg.camera.height_px, cfg.camera.width_px):
        raise CommandError(f"{args.data} holds {cam['height_px']}x{cam['width_px']} images, the camera is "
                           f"{cfg.camera.height_px}x{cfg.camera.width_px} (profile {cfg.camera.profile!r}); "
                           f"pass --profile {cam.get('profile', 'cpu')}")
    return ds, cfg, float(cam["max_range_m"])


def run_vae(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.represent.training import train_vae

    ds, cfg, max_range = _dataset_and_config(args)
    output_dir(args.out)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    target = ds.ca_m if args.target == "ca" else ds.raw_m
    metrics = train_vae(ds.raw_m, target, ds.episode, max_range, cfg.represent.vae, Path(args.out),
                        device=rt.torch_device, seed=args.seed,
                        meta_extra={"target": args.target, "dataset": str(args.data), "seed": args.seed,
                                    "val_fraction": cfg.represent.vae.val_fraction,
                                    "camera_profile": ds.manifest["camera"].get("profile")})
    print(json.dumps(metrics, indent=2, default=float))
    return 0


def run_lstm(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.represent.training import train_memory
    from cmrl_ti.represent.vae import load_vae

    ds, cfg, max_range = _dataset_and_config(args)
    vae_path = Path(args.vae) / "vae.pt"
    if not vae_path.is_file():
        raise CommandError(f"{args.vae} has no vae.pt (train one with `cmrl train vae`)")
    output_dir(args.out)
    rt = runtime.init(args.device, cpu_threads=args.threads)
    _, meta = load_vae(vae_path)
    target = ds.ca_m if meta.get("target") == "ca" else ds.raw_m
    metrics = train_memory(ds.raw_m, target, ds.episode, ds.step, vae_path, max_range, cfg.represent.memory,
                           Path(args.out), device=rt.torch_device, seed=args.seed,
                           val_fraction=cfg.represent.vae.val_fraction)
    print(json.dumps(metrics, indent=2, default=float))
    return 0
