"""Representation quality (paper Section 3.2): does a VAE keep thin obstacles?

Two numbers per VAE:

- held-out reconstruction MSE (m^2 per pixel) against the VAE's own target, on the dataset's held-out
  episodes (the same split as training);
- thin-obstacle score: on frames rendered in ``ultra-small`` and ``small`` garages, with a ground-truth mask of
  the pixels where a cylinder is the first surface hit (render once with and once without the cylinders), the
  fraction of those pixels whose reconstructed depth lies within ``d_uav`` of the collision-aware target.
  Every cylinder of these presets is 1-30 cm wide, so the mask is the thin-obstacle mask.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import Config, SceneConfig

THIN_PRESETS = ("ultra-small", "small")


def thin_obstacle_frames(cfg: Config, *, frames_per_preset: int = 256, seed: int = 0, device="cpu"
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth frames from thin-obstacle garages and their obstacle masks.

    Cameras are placed uniformly in the start half of the obstacle field at 1-5 m height, yaw within 45 degrees
    of the goal direction, small roll and pitch, so that the view is full of poles.

    Returns:
        depth_m (F, H, W) float32 and mask (F, H, W) bool (pixel's first hit is a cylinder).
    """
    from ..sim.render import DepthRenderer
    from ..sim.scene import generate_pool
    from ..sim.scene_batch import pack_scenes

    g = torch.Generator().manual_seed(seed)
    depths, masks = [], []
    for k, preset in enumerate(THIN_PRESETS):
        pcfg = dataclasses.replace(cfg, scene=SceneConfig(preset=preset))
        scenes = generate_pool(pcfg, 8, seed + 1000 * k)
        full = pack_scenes(scenes, device)
        empty = dataclasses.replace(full, counts=torch.zeros_like(full.counts))
        n = frames_per_preset
        u = torch.rand((n, 6), generator=g)
        pos = torch.stack([-8 + 16 * u[:, 0], 1 + 20 * u[:, 1], 1 + 4 * u[:, 2]], -1).contiguous().to(device)
        euler = torch.stack([(u[:, 3] - 0.5) * 0.3, (u[:, 4] - 0.5) * 0.3,
                             math.pi / 2 + (u[:, 5] - 0.5) * math.pi / 2], -1).contiguous().to(device)
        idx = torch.randint(0, len(scenes), (n,), generator=g, dtype=torch.int32).to(device)
        renderer = DepthRenderer(cfg.camera, n, device)
        with_cyl = renderer.render(pos, euler, full, idx).clone()
        without = renderer.render(pos, euler, empty, idx).clone()
        depths.append(with_cyl)
        masks.append(with_cyl < without - 1e-3)
    return torch.cat(depths), torch.cat(masks)


@torch.inference_mode()
def reconstruct(vae, depth_m: torch.Tensor, max_range_m: float, batch: int = 256) -> torch.Tensor:
    """VAE reconstruction from the mean (no sampling), in metres. Shape: (F, H, W)."""
    from ..represent.vae import normalize_depth

    out = []
    for a in range(0, len(depth_m), batch):
        x = normalize_depth(depth_m[a:a + batch], max_range_m)[:, None]
        out.append(vae.decode(vae.encode_mu(x))[:, 0] * max_range_m)
    return torch.cat(out)


def evaluate_vae(vae_dir: str | Path, cfg: Config, *, data=None, thin: tuple[torch.Tensor, torch.Tensor] | None = None,
                 ca_target: torch.Tensor | None = None, device="cpu") -> dict[str, Any]:
    """Both quality numbers for the VAE in ``vae_dir`` (``vae.pt``).

    Args:
        vae_dir: Folder written by ``cmrl train vae``.
        cfg: Configuration (camera, CA settings).
        data: A loaded :class:`~cmrl_ti.represent.dataset.DepthDataset` for the held-out MSE (skipped if None).
        thin: Pre-rendered ``(depth, mask)`` from :func:`thin_obstacle_frames` (shared across VAEs).
        ca_target: CA images of ``thin``'s depth (shared across VAEs).
    """
    from ..represent.dataset import split_by_episode
    from ..represent.vae import load_vae

    vae, meta = load_vae(Path(vae_dir) / "vae.pt", device)
    max_range = float(meta["max_range_m"])
    out: dict[str, Any] = {"vae": str(vae_dir), "target": meta.get("target"),
                           "resolution": [meta["height_px"], meta["width_px"]]}
    if data is not None:
        # The split the VAE was trained with (recorded by `cmrl train vae`), so no training frame counts as held out.
        val_fraction = float(meta.get("val_fraction", cfg.represent.vae.val_fraction))
        _, val_eps = split_by_episode(data.episode, val_fraction, int(meta.get("seed", 0)))
        sel = np.isin(data.episode, val_eps)
        target = data.ca_m if meta.get("target") == "ca" else data.raw_m
        recon = reconstruct(vae, torch.as_tensor(data.raw_m[sel], device=device), max_range)
        tgt = torch.as_tensor(np.clip(target[sel], 0.0, max_range), device=device)
        out["heldout_frames"] = int(sel.sum())
        out["heldout_mse_m2"] = float(((recon - tgt) ** 2).mean())
    if thin is not None:
        depth, mask = thin
        recon = reconstruct(vae, depth, max_range)
        close = (recon - ca_target).abs() <= cfg.represent.ca.d_uav_m
        out["thin_pixels"] = int(mask.sum())
        out["thin_obstacle_score"] = float(close[mask].float().mean())
    return out
