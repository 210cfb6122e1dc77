"""Sim-to-real fine-tuning (paper Section 5.7): the VAE and LSTM adapted to recorded real frames, actor frozen.

The recorded dataset (``cmrl deploy record``) holds real depth frames after the deployment preprocessing and
their CA targets. The policy folder's VAE is trained further on them from its current weights at a reduced
learning rate, then its LSTM on the fine-tuned VAE; the actor is copied unchanged. The result is exported as
a new policy folder with the same checks (hashes, ONNX replay).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import torch

from ..agent.actor import Actor
from ..agent.manifest import check_camera, read_manifest
from ..config import Config
from ..represent.encoder import FrozenEncoder
from .export import export_policy


def finetune(data_dir: str | Path, policy_dir: str | Path, out_dir: str | Path, cfg: Config, *,
             lr_scale: float = 0.1, epochs: int | None = None, device: torch.device | str = "cpu",
             progress: bool = True) -> dict[str, Any]:
    """Fine-tune ``policy_dir``'s encoder on ``data_dir`` and export the result to ``out_dir``."""
    from ..represent.dataset import load_dataset
    from ..represent.training import train_memory, train_vae

    if not 0 < lr_scale <= 1:
        raise ValueError(f"--lr-scale must be in (0, 1], got {lr_scale}")
    policy_dir, out_dir = Path(policy_dir), Path(out_dir)
    manifest = read_manifest(policy_dir)
    check_camera(manifest, cfg.camera, str(policy_dir))
    if manifest["kind"] != "actor":
        raise ValueError(f"{policy_dir} is a {manifest['kind']!r} policy; only trained (actor) policies fine-tune")
    ds = load_dataset(data_dir)
    cam = ds.manifest["camera"]
    if (cam["height_px"], cam["width_px"]) != (cfg.camera.height_px, cfg.camera.width_px):
        raise ValueError(f"{data_dir} holds {cam['width_px']}x{cam['height_px']} frames; the policy needs "
                         f"{cfg.camera.width_px}x{cfg.camera.height_px}")
    enc = FrozenEncoder.load(policy_dir / "encoder", camera=cfg.camera)
    actor = Actor.load(policy_dir / "actor.pt", policy_dir / "actor.json")
    target = ds.ca_m if enc.target == "ca" else ds.raw_m
    vcfg, mcfg = cfg.represent.vae, cfg.represent.memory
    vcfg = vcfg.finetuning(lr_scale, epochs)
    scan_bins = enc.memory.scan_bins if enc.memory is not None else 0
    if scan_bins and ds.scan_m is None:
        raise ValueError(f"{policy_dir}'s memory has a scan head; {data_dir} records no range scans to fine-tune it "
                         f"on (collect with scan_bins)")
    mcfg = dataclasses.replace(mcfg.finetuning(lr_scale, epochs),
                               hidden_dim=enc.memory.hidden_dim if enc.memory is not None else mcfg.hidden_dim,
                               horizon_steps=enc.horizon_steps or mcfg.horizon_steps, scan_bins=scan_bins,
                               ego_motion=bool(enc.memory is not None and enc.memory.ego_motion))
    work = out_dir.parent / f".{out_dir.name}-work"
    shutil.rmtree(work, ignore_errors=True)
    try:
        vae_state = {k: v.contiguous() for k, v in enc.vae.state_dict().items()}
        vm = train_vae(ds.raw_m, target, ds.episode, enc.max_range_m, vcfg, work / "vae", device=device,
                       progress=progress, init_state_dict=vae_state, meta_extra={"target": enc.target})
        mm = None
        if enc.memory is not None:
            mm = train_memory(ds.raw_m, target, ds.episode, ds.step, work / "vae" / "vae.pt", enc.max_range_m, mcfg,
                              work / "lstm", device=device, progress=progress,
                              init_state_dict=enc.memory.state_dict(), scan_m=ds.scan_m if scan_bins else None,
                              state=ds.state if mcfg.ego_motion else None)
        new = FrozenEncoder.from_checkpoints(work / "vae" / "vae.pt",
                                             work / "lstm" / "memory.pt" if enc.memory is not None else None,
                                             variant=enc.variant).with_memory_features(enc.memory_features)
        summary = {"finetuned_from": str(policy_dir), "data": str(data_dir), "frames": ds.frames,
                   "lr_scale": lr_scale, "vae": vm, "memory": mm}
        report = export_policy(out_dir, new, actor, cfg, variant=manifest.get("variant", enc.variant),
                               curve=policy_dir / "curve.csv", stage_wall_s=manifest.get("stage_wall_s", {}),
                               summary=json.loads(json.dumps(summary, default=str)),
                               calibration=manifest.get("calibration"))  # the gain stays folded in the actor
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {**summary, **report}
