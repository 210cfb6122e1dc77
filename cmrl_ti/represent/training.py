"""Fitting the VAE and the LSTM memory (paper Sections 3.2-3.3) from in-memory frame arrays.

Frames arrive as arrays (loading a dataset folder is ``represent/dataset.py``'s job): raw depth and its target
(CA or raw) in metres, Shape: (N, H, W), plus each frame's episode id and step within the episode. Both stages
hold out whole episodes (consecutive frames are nearly identical, so a frame-level split would leak), use Adam
with the learning rate halved on a validation plateau, stop early, and keep the best checkpoint. With the same
``seed`` and held-out fraction both stages hold out the same episodes, and a CPU run repeats bit for bit.

Checkpoints (written atomically: temporary file + ``os.replace``):

- ``vae.pt``: ``{"format": "cmrl-vae/1", "state_dict", "meta": {height_px, width_px, latent_dim, channels,
  layout, max_range_m, **meta_extra}, "config", "metrics"}``;
- ``memory.pt``: ``{"format": "cmrl-memory/1", "state_dict", "meta": {latent_dim, hidden_dim, horizon_steps,
  sequence_length, height_px, width_px, max_range_m, vae_sha256, vae_meta}, "config", "metrics"}``.

TensorBoard logs go to ``out_dir/tb`` (``vae/*`` and ``memory/*`` scalars, ``vae/input_target_recon`` grids).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.tensorboard import SummaryWriter

from ..config import FitConfig, MemoryConfig, VAEConfig
from ..config.io import to_dict
from ..fileio import atomic_save, load_checkpoint, sha256_file
from ..progress import progress_bar
from .checkpoint import with_hash
from .dataset import split_by_episode
from .memory import MEMORY_FORMAT, Memory, ego_inputs, memory_loss, mirror_ego, scan_loss
from .vae import VAE, VAE_FORMAT, load_vae, normalize_depth, vae_loss

GRID_IMAGES = 8
"""Validation frames shown in the TensorBoard image grid."""
EVAL_BATCH = 256


# ----------------------------------------------------------------------------------------------------------------------
# Data plumbing
# ----------------------------------------------------------------------------------------------------------------------


def _check_frames(raw_m: np.ndarray, target_m: np.ndarray, episode: np.ndarray,
                  step: np.ndarray | None = None) -> None:
    if raw_m.ndim != 3:
        raise ValueError(f"raw_m must have shape (N, H, W), got {raw_m.shape}")
    if target_m.shape != raw_m.shape:
        raise ValueError(f"target_m {target_m.shape} and raw_m {raw_m.shape} differ in shape")
    for name, a in (("episode", episode), ("step", step)):
        if a is not None and a.shape != (raw_m.shape[0],):
            raise ValueError(f"{name} must have shape ({raw_m.shape[0]},), got {a.shape}")


@dataclass(frozen=True)
class Windows:
    """Training sequences for the LSTM, as indices into the frame arrays. Shapes: (W, L) unless noted."""

    now_idx: np.ndarray
    """Frame of each window position (padding positions repeat the episode's last frame)."""
    past_idx: np.ndarray
    """Frame T steps earlier in the same episode (possibly before the window start); arbitrary where invalid."""
    past_valid: np.ndarray
    """True where the frame T steps earlier was seen in this window: position >= T (hence also step - T >= 0)."""
    now_valid: np.ndarray
    """False on the padding of episodes shorter than the window."""
    episode: np.ndarray
    """Shape: (W,), the episode of each window."""
    start_step: np.ndarray
    """Shape: (W,), absolute step of each window's first position."""


def cut_windows(episode: np.ndarray, step: np.ndarray, sequence_length: int, horizon_steps: int, *,
                stride: int | None = None) -> Windows:
    """Cut every episode into windows of ``sequence_length`` steps.

    Frames are ordered by episode, then step; steps within an episode must be consecutive. Windows start every
    ``stride`` steps (default ``sequence_length - T``: consecutive windows overlap by T so that every frame is a
    past target once), plus one window aligned to the episode's end so that no frame is left out; an episode
    shorter than a window gives one padded window. The LSTM starts each window from a zero state, so position
    k has a valid past only where the frame T steps earlier lies inside the window (``k >= T``) and, a fortiori,
    inside the episode (``s + k - T >= 0``): the memory is never asked to reconstruct a frame it has not seen,
    neither zero padding before the episode start (the release's bug) nor frames before the window start.
    """
    L, T = int(sequence_length), int(horizon_steps)
    stride = max(1, L - T) if stride is None else int(stride)
    if L < 1 or T < 1 or stride < 1:
        raise ValueError(f"sequence_length, horizon_steps and stride must be >= 1, got {L}, {T}, {stride}")
    order = np.lexsort((step, episode))
    ep_sorted, st_sorted = episode[order], step[order]
    cuts = np.flatnonzero(np.diff(ep_sorted)) + 1
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("now", "past", "pv", "nv", "ep", "start")}
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, ep_sorted.size]):
        steps = st_sorted[a:b]
        if np.any(np.diff(steps) != 1):
            raise ValueError(f"episode {ep_sorted[a]}: steps must be consecutive without duplicates "
                             f"(got {steps[:8].tolist()}...)")
        n = b - a
        starts = list(range(0, max(n - L, 0) + 1, stride))
        if starts[-1] + L < n:
            starts.append(n - L)
        pos = np.asarray(starts)[:, None] + np.arange(L)[None, :]
        past = pos - T
        out["now"].append(order[a + np.minimum(pos, n - 1)])
        out["past"].append(order[a + np.clip(past, 0, n - 1)])
        out["nv"].append(pos < n)
        out["pv"].append((past >= 0) & (pos < n) & (np.arange(L)[None, :] >= T))
        out["ep"].append(np.full(len(starts), ep_sorted[a]))
        out["start"].append(steps[0] + np.asarray(starts))
    cat = {k: np.concatenate(v) for k, v in out.items()}
    return Windows(now_idx=cat["now"], past_idx=cat["past"], past_valid=cat["pv"], now_valid=cat["nv"],
                   episode=cat["ep"], start_step=cat["start"])


@dataclass(frozen=True)
class EpisodeChunks:
    """Whole episodes cut into consecutive chunks, for truncated BPTT with the LSTM state carried from one
    chunk to the next. Index arrays have Shape: (E, C, L) (episode, chunk, position) unless noted.
    """

    now_idx: np.ndarray
    """Frame of each position (padding repeats the episode's last frame)."""
    past_idx: np.ndarray
    """Frame T steps earlier in the same episode; arbitrary where invalid."""
    past_valid: np.ndarray
    """True where the frame T steps earlier exists (absolute step >= T): the carried state has seen it."""
    now_valid: np.ndarray
    """False on the padding after an episode's end."""
    episode: np.ndarray
    """Shape: (E,), the episode id of each row."""


def cut_episode_chunks(episode: np.ndarray, step: np.ndarray, chunk_length: int, horizon_steps: int) -> EpisodeChunks:
    """Cut every episode into ``ceil(max_len / chunk_length)`` consecutive chunks (shorter episodes padded).

    Run through a row's chunks in order with the LSTM state carried, this is the whole episode from its first
    step, as the policy runs it: step 500 sees the state of steps 0-499, and the past target at step k is
    valid wherever ``k >= T`` in the episode, not only inside one window.
    """
    L, T = int(chunk_length), int(horizon_steps)
    if L < 1 or T < 1:
        raise ValueError(f"chunk_length and horizon_steps must be >= 1, got {L}, {T}")
    order = np.lexsort((step, episode))
    ep_sorted, st_sorted = episode[order], step[order]
    cuts = np.flatnonzero(np.diff(ep_sorted)) + 1
    bounds = list(zip(np.r_[0, cuts], np.r_[cuts, ep_sorted.size]))
    longest = max(b - a for a, b in bounds)
    c = -(-longest // L)
    pos = np.arange(c * L)
    rows = {k: [] for k in ("now", "past", "pv", "nv")}
    for a, b in bounds:
        if np.any(np.diff(st_sorted[a:b]) != 1):
            raise ValueError(f"episode {ep_sorted[a]}: steps must be consecutive without duplicates")
        n = b - a
        rows["now"].append(order[a + np.minimum(pos, n - 1)])
        rows["past"].append(order[a + np.clip(pos - T, 0, n - 1)])
        rows["nv"].append(pos < n)
        rows["pv"].append((pos >= T) & (pos < n))
    shape = (len(bounds), c, L)
    return EpisodeChunks(now_idx=np.stack(rows["now"]).reshape(shape), past_idx=np.stack(rows["past"]).reshape(shape),
                         past_valid=np.stack(rows["pv"]).reshape(shape), now_valid=np.stack(rows["nv"]).reshape(shape),
                         episode=np.array([ep_sorted[a] for a, _ in bounds]))


def _frames(depth: torch.Tensor, idx: torch.Tensor, max_range_m: float, flip: torch.Tensor | None,
            device: torch.device) -> torch.Tensor:
    """Normalised frames ``depth[idx]`` with an optional per-leading-row horizontal flip. Shape: idx.shape + (H, W)."""
    x = normalize_depth(depth[idx].to(device), max_range_m)
    if flip is not None:
        f = flip.to(device).view(flip.shape + (1,) * (x.dim() - flip.dim()))
        x = torch.where(f, x.flip(-1), x)
    return x


@contextmanager
def _seeded(seed: int, device: torch.device) -> Iterator[torch.Generator]:
    """Seed torch inside a forked RNG (the caller's global RNG is untouched); yields a CPU generator."""
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        yield torch.Generator().manual_seed(seed)



def _idx(episode: np.ndarray, ids: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.flatnonzero(np.isin(episode, ids)))


# ----------------------------------------------------------------------------------------------------------------------
# Resuming a fit after a kill
# ----------------------------------------------------------------------------------------------------------------------


RESUME_FILE = "resume.pt"
"""Per-epoch state of a fit in progress (model, optimiser, scheduler, random states, loop counters); removed
when the fit ends."""


class _Resume:
    """``out_dir/resume.pt``: written after every epoch, so a killed fit continues at its next epoch with the
    same random streams (a resumed CPU fit equals an uninterrupted one). ``key`` identifies the fit (settings
    and data); a file of another fit is ignored.
    """

    def __init__(self, out_dir: Path, key: str, device: torch.device) -> None:
        self.path, self.key, self.device = out_dir / RESUME_FILE, key, device

    def load(self, model: torch.nn.Module, opt, sched, gen: torch.Generator) -> dict[str, Any] | None:
        if not self.path.is_file():
            return None
        st = load_checkpoint(self.path)
        if st.get("key") != self.key:
            return None
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        gen.set_state(st["gen"])
        torch.set_rng_state(st["torch"])
        if "cuda" in st:
            torch.cuda.set_rng_state(st["cuda"], self.device)
        return st["loop"]

    def save(self, model: torch.nn.Module, opt, sched, gen: torch.Generator, loop: dict[str, Any]) -> None:
        st = {"key": self.key, "model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
              "gen": gen.get_state(), "torch": torch.get_rng_state(), "loop": loop}
        if self.device.type == "cuda":
            st["cuda"] = torch.cuda.get_rng_state(self.device)
        atomic_save(st, self.path)

    def clear(self) -> None:
        self.path.unlink(missing_ok=True)


def _ended(stale: int, elapsed_s: float, cfg: Any) -> str | None:
    """Why a fit with these counters is over (``patience`` or ``time_budget``), or None."""
    if stale >= cfg.patience:
        return "patience"
    return "time_budget" if elapsed_s > cfg.time_budget_s else None


def _fit_key(kind: str, cfg: Any, seed: int, *arrays: np.ndarray) -> str:
    """Identity of a fit: its kind, settings, seed and a sample of its data (shapes + every 64th row)."""
    digest = hashlib.sha256(json.dumps([kind, to_dict(cfg), seed], sort_keys=True, default=str).encode())
    for a in arrays:
        digest.update(str(a.shape).encode())
        digest.update(np.ascontiguousarray(a[:: max(1, len(a) // 64)]).tobytes())
    return digest.hexdigest()


# ----------------------------------------------------------------------------------------------------------------------
# VAE
# ----------------------------------------------------------------------------------------------------------------------


def _vae_eval(vae: VAE, raw: torch.Tensor, tgt: torch.Tensor, idx: torch.Tensor, max_range_m: float,
              lambda_kl: float, device: torch.device) -> dict[str, float]:
    vae.eval()
    sums = np.zeros(3)
    with torch.inference_mode():
        for i in range(0, len(idx), EVAL_BATCH):
            b = idx[i:i + EVAL_BATCH]
            x, y = (_frames(a, b, max_range_m, None, device)[:, None] for a in (raw, tgt))
            x_hat, mu, logvar = vae(x)
            sums += len(b) * np.array([float(v) for v in vae_loss(x_hat, y, mu, logvar, lambda_kl)])
    total, recon, kl = (float(v) for v in sums / max(len(idx), 1))
    return {"loss": total, "recon": recon, "kl": kl}


def _image_grid(vae: VAE, raw: torch.Tensor, tgt: torch.Tensor, idx: torch.Tensor, max_range_m: float,
                device: torch.device) -> torch.Tensor:
    """Rows of ``input | target | reconstruction``. Shape: (1, rows * H, 3 * W)."""
    vae.eval()
    with torch.inference_mode():
        x, y = (_frames(a, idx, max_range_m, None, device)[:, None] for a in (raw, tgt))
        grid = torch.cat([x, y, vae(x)[0]], dim=-1)
    n, _, h, w3 = grid.shape
    return grid.permute(1, 0, 2, 3).reshape(1, n * h, w3).cpu()


@dataclass
class _FitResult:
    best: dict[str, Any]
    epochs: int
    wall_s: float
    stopped_by: str


def _fit(label: str, prefix: str, build: Callable[[], nn.Module], cfg: FitConfig, out_dir: Path, key: str, *,
         seed: int, device: torch.device, progress: bool, t0: float, best: dict[str, Any],
         train_epoch: Callable[[nn.Module, torch.optim.Optimizer, torch.Generator], dict[str, float]],
         validate: Callable[[nn.Module], dict[str, float]], save_best: Callable[[nn.Module, dict, int], None],
         log_extra: Callable[[SummaryWriter, nn.Module, int], None] | None = None) -> _FitResult:
    """The fitting loop the VAE and the LSTM share: Adam with the rate halved on plateau, one held-out pass an
    epoch, the best checkpoint kept, early stopping on ``patience`` or ``time_budget_s``, and a resume file after
    every epoch (:class:`_Resume`, keyed by ``key``).

    ``build()`` makes the model inside the seeded RNG; ``train_epoch(model, opt, gen)`` runs one epoch and returns
    its mean losses (``loss`` and parts); ``validate(model)`` the held-out ones; ``save_best(model, val, epoch)``
    writes the checkpoint. TensorBoard gets ``{prefix}/train_*``, ``{prefix}/val_*`` and ``{prefix}/lr``.
    """
    stopped_by = "max_epochs"
    with _seeded(seed, device) as gen, SummaryWriter(str(out_dir / "tb")) as writer, progress_bar(progress) as bar:
        model = build()
        opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
        # Halve the rate well before early stopping gives up (release: halve on plateau).
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=max(1, cfg.patience // 3))
        task = bar.add_task(label, total=cfg.max_epochs, info="")
        resume = _Resume(out_dir, key, device)
        loop = resume.load(model, opt, sched, gen) or {"epoch": -1, "best": best, "stale": 0, "elapsed_s": 0.0}
        best, stale, done, elapsed0 = loop["best"], loop["stale"], loop["epoch"], loop["elapsed_s"]
        bar.update(task, completed=done + 1)
        stopped_by = _ended(stale, elapsed0, cfg) or stopped_by  # killed between its last epoch and the end
        epoch = done
        for epoch in range(done + 1, cfg.max_epochs if stopped_by == "max_epochs" else 0):
            model.train()
            train = train_epoch(model, opt, gen)
            model.eval()
            val = validate(model)
            lr = opt.param_groups[0]["lr"]
            for k in train:
                writer.add_scalar(f"{prefix}/train_{k}", train[k], epoch)
                writer.add_scalar(f"{prefix}/val_{k}", val[k], epoch)
            writer.add_scalar(f"{prefix}/lr", lr, epoch)
            if log_extra is not None:
                log_extra(writer, model, epoch)
            sched.step(val["loss"])
            if val["loss"] < best["loss"]:
                best = {**val, "epoch": epoch}
                stale = 0
                save_best(model, val, epoch)
            else:
                stale += 1
            bar.update(task, advance=1, info=f"train {train['loss']:.1f}  val {val['loss']:.1f}  lr {lr:.1e}")
            elapsed = elapsed0 + time.perf_counter() - t0
            resume.save(model, opt, sched, gen, {"epoch": epoch, "best": best, "stale": stale, "elapsed_s": elapsed})
            if (ended := _ended(stale, elapsed, cfg)) is not None:
                stopped_by = ended
                break
        resume.clear()
    return _FitResult(best=best, epochs=epoch + 1, wall_s=elapsed0 + time.perf_counter() - t0, stopped_by=stopped_by)


def train_vae(raw_m: np.ndarray, target_m: np.ndarray, episode: np.ndarray, max_range_m: float, cfg: VAEConfig,
              out_dir: str | Path, *, device: torch.device | str = "cpu", seed: int = 0, progress: bool = True,
              log_images_every: int = 1, meta_extra: dict[str, Any] | None = None,
              init_state_dict: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """Fit the VAE: raw depth in, ``target_m`` (CA or raw) reconstructed; writes ``out_dir/vae.pt``.

    Args:
        raw_m: Raw depth, metres. Shape: (N, H, W) float32 (0 = invalid).
        target_m: Reconstruction target (CA or raw), metres, same shape.
        episode: Episode id of each frame. Shape: (N,).
        max_range_m: Camera range; depth is divided by it and clipped to [0, 1].
        cfg: VAE hyperparameters (latent size, KL weight, Adam, batch, epochs, patience, held-out fraction).
        out_dir: Output folder (``vae.pt``, ``tb/``).
        device: Torch device.
        seed: Seed for initialisation, split, shuffling, flips and the reparameterisation noise.
        progress: Show a rich progress bar.
        log_images_every: Epochs between TensorBoard image grids (0: none).
        meta_extra: Merged into the checkpoint's ``meta`` (e.g. ``{"target": "ca"}``).
        init_state_dict: Start from these weights instead of a fresh initialisation (fine-tuning).

    Returns:
        Metrics: ``best_val_loss``, ``best_epoch``, ``val_recon``, ``val_kl``, ``val_recon_mse_m2`` (per-pixel
        squared error of the best checkpoint, metres^2), ``epochs``, ``wall_s``, frame and episode counts, ``path``.
    """
    _check_frames(raw_m, target_m, episode)
    t0 = time.perf_counter()
    device, out_dir = torch.device(device), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _, h, w = raw_m.shape
    raw = torch.from_numpy(np.ascontiguousarray(raw_m, dtype=np.float32))
    tgt = torch.from_numpy(np.ascontiguousarray(target_m, dtype=np.float32))
    train_ep, val_ep = split_by_episode(episode, cfg.val_fraction, seed)
    train_idx, val_idx = _idx(episode, train_ep), _idx(episode, val_ep)
    path = out_dir / "vae.pt"
    meta = {"height_px": h, "width_px": w, "latent_dim": cfg.latent_dim, "max_range_m": float(max_range_m),
            **(meta_extra or {})}
    def build() -> VAE:
        vae = VAE(h, w, cfg.latent_dim)
        if init_state_dict is not None:
            vae.load_state_dict(init_state_dict)
        meta.update(channels=list(vae.channels), layout=vae.layout)
        return vae.to(device)

    def train_epoch(vae: VAE, opt: torch.optim.Optimizer, gen: torch.Generator) -> dict[str, float]:
        perm = train_idx[torch.randperm(len(train_idx), generator=gen)]
        sums = np.zeros(3)
        for i in range(0, len(perm), cfg.batch_size):
            b = perm[i:i + cfg.batch_size]
            flip = torch.rand(len(b), generator=gen) < 0.5  # same flip on input and target
            x, y = (_frames(a, b, max_range_m, flip, device)[:, None] for a in (raw, tgt))
            x_hat, mu, logvar = vae(x)
            total, recon, kl = vae_loss(x_hat, y, mu, logvar, cfg.lambda_kl)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            sums += len(b) * np.array([total.item(), recon.item(), kl.item()])
        return dict(zip(("loss", "recon", "kl"), (float(v) for v in sums / len(perm))))

    def save_best(vae: VAE, val: dict, epoch: int) -> None:
        atomic_save(with_hash({"format": VAE_FORMAT, "state_dict": vae.state_dict(), "meta": meta,
                               "config": to_dict(cfg), "metrics": {"val": val, "epoch": epoch}}, "vae"), path)

    def log_images(writer: SummaryWriter, vae: VAE, epoch: int) -> None:
        if log_images_every > 0 and epoch % log_images_every == 0:
            writer.add_image("vae/input_target_recon",
                             _image_grid(vae, raw, tgt, val_idx[:GRID_IMAGES], max_range_m, device), epoch)

    fit = _fit("VAE", "vae", build, cfg, out_dir, _fit_key("vae", cfg, seed, raw_m, target_m, episode), seed=seed,
               device=device, progress=progress, t0=t0, best={"loss": float("inf"), "epoch": -1},
               train_epoch=train_epoch,
               validate=lambda vae: _vae_eval(vae, raw, tgt, val_idx, max_range_m, cfg.lambda_kl, device),
               save_best=save_best, log_extra=log_images)
    best = fit.best
    return {"best_val_loss": best["loss"], "best_epoch": best["epoch"], "val_recon": best["recon"],
            "val_kl": best["kl"], "val_recon_mse_m2": best["recon"] / (h * w) * max_range_m ** 2,
            "epochs": fit.epochs, "wall_s": fit.wall_s, "stopped_by": fit.stopped_by,
            "train_frames": len(train_idx),
            "val_frames": len(val_idx), "train_episodes": len(train_ep), "val_episodes": len(val_ep),
            "path": str(path)}


# ----------------------------------------------------------------------------------------------------------------------
# LSTM memory
# ----------------------------------------------------------------------------------------------------------------------


def _encode_all(vae: VAE, depth: torch.Tensor, max_range_m: float, flip: bool, device: torch.device) -> torch.Tensor:
    """VAE means of every frame (optionally mirrored). Shape: (N, n_z), on ``device``."""
    out = []
    with torch.inference_mode():
        for i in range(0, depth.shape[0], EVAL_BATCH):
            x = normalize_depth(depth[i:i + EVAL_BATCH].to(device), max_range_m)
            out.append(vae.encode_mu((x.flip(-1) if flip else x)[:, None]))
    return torch.cat(out).clone()  # clone: a normal tensor, usable outside inference mode


@dataclass(frozen=True)
class _MemoryExtras:
    """Per-frame inputs and targets beyond the frames, each with its left-right mirror for the flip augmentation."""

    scan: tuple[torch.Tensor, torch.Tensor] | None = None
    """Scans over the camera range and their mirrors (:func:`~cmrl_ti.sim.scan.mirror_scan`). Shape: (N, bins)."""
    scan_weight: float = 0.0
    ego: tuple[torch.Tensor, torch.Tensor] | None = None
    """:func:`~.memory.ego_inputs` of every frame and their mirrors. Shape: (N, 3)."""

    @staticmethod
    def pick(pair: tuple[torch.Tensor, torch.Tensor] | None, idx: torch.Tensor, flip: torch.Tensor | None,
             device: torch.device) -> torch.Tensor | None:
        """``pair[0][idx]``, or the mirrored ``pair[1][idx]`` in the sequences where ``flip`` (B,) is set."""
        if pair is None:
            return None
        if flip is None:
            return pair[0][idx].to(device)
        return torch.where(flip[:, None, None], pair[1][idx], pair[0][idx]).to(device)


def _memory_batch(model: Memory, vae: VAE, mu: torch.Tensor, mu_flip: torch.Tensor, tgt: torch.Tensor,
                  now_idx: torch.Tensor, past_idx: torch.Tensor, past_valid: torch.Tensor, now_valid: torch.Tensor,
                  flip: torch.Tensor | None, max_range_m: float, device: torch.device, state=None,
                  loss_kw: Mapping[str, Any] | None = None, extras: _MemoryExtras | None = None):
    """Loss of one batch of sequences (index arrays Shape: (B, L)) from ``state``:
    ``(total, past, now, scan_term, state)``.

    ``loss_kw``: keyword options of :func:`memory_loss` (the thin-structure weighting). ``extras``: the LSTM's
    ego-motion inputs and the scan head's targets; ``total`` adds ``scan_weight x scan_term`` (``scan_term`` 0
    without a scan).
    """
    extras = extras or _MemoryExtras()

    def means(idx: torch.Tensor) -> torch.Tensor:  # VAE means of frames idx (B, L), mirrored where flip is set
        return mu[idx] if flip is None else torch.where(flip.to(device)[:, None, None], mu_flip[idx], mu[idx])

    mu_seq = means(now_idx)
    h_seq, z_past, z_now, state = model(mu_seq, state, _MemoryExtras.pick(extras.ego, now_idx, flip, device))
    t_now = _frames(tgt, now_idx, max_range_m, flip, device)
    t_past = _frames(tgt, past_idx, max_range_m, flip, device)
    kw = dict(loss_kw or {})
    if kw.get("latent_weight", 0.0) > 0:
        kw["mu_targets"] = (means(past_idx), mu_seq)
    total, past, now = memory_loss(vae.decode, z_past, z_now, t_past, t_now, past_valid.to(device),
                                   now_valid_mask=now_valid.to(device), **kw)
    scan_term = torch.zeros((), device=total.device)
    if extras.scan is not None:
        target = _MemoryExtras.pick(extras.scan, now_idx, flip, device)
        scan_term = scan_loss(model.scan(h_seq), target, now_valid.to(device))
        total = total + extras.scan_weight * scan_term
    return total, past, now, scan_term, state


def _episode_pass(model: Memory, vae: VAE, mu: torch.Tensor, mu_flip: torch.Tensor, tgt: torch.Tensor,
                  ch: dict[str, torch.Tensor], rows: torch.Tensor, flip: torch.Tensor | None, max_range_m: float,
                  device: torch.device, opt: torch.optim.Optimizer | None = None,
                  loss_kw: Mapping[str, Any] | None = None, extras: _MemoryExtras | None = None) -> np.ndarray:
    """Run episodes ``rows`` of ``ch`` through their chunks in order, the LSTM state carried (detached between
    chunks: truncated BPTT); with ``opt``, one update per chunk. Returns the sums ``[past SSE, past steps,
    now SSE, now steps, scan SSE]`` (frames summed over pixels, scans over sectors, normalised units; the scan's
    steps are the current frame's).
    """
    sums, state = np.zeros(5), None
    for c in range(ch["now"].shape[1]):
        nv = ch["nv"][rows, c]
        if not bool(nv.any()):
            break
        pv = ch["pv"][rows, c] & nv
        total, past, now, scan_term, state = _memory_batch(model, vae, mu, mu_flip, tgt, ch["now"][rows, c],
                                                           ch["past"][rows, c], pv, nv, flip, max_range_m, device,
                                                           state, loss_kw, extras)
        if opt is not None:
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
        state = tuple(x.detach() for x in state)
        n_past, n_now = int(pv.sum()), int(nv.sum())
        sums += np.array([past.item() * n_past, n_past, now.item() * n_now, n_now, scan_term.item() * n_now])
    return sums


def _episode_losses(sums: np.ndarray, scan_weight: float = 0.0) -> dict[str, float]:
    """Per-frame losses from :func:`_episode_pass` sums; ``loss`` adds the weighted scan term."""
    past, now, scan = (float(sums[i] / max(sums[n], 1)) for i, n in ((0, 1), (2, 3), (4, 3)))
    return {"loss": past + now + scan_weight * scan, "past": past, "now": now, "scan": scan}


def train_memory(raw_m: np.ndarray, target_m: np.ndarray, episode: np.ndarray, step: np.ndarray,
                 vae_path: str | Path, max_range_m: float, cfg: MemoryConfig, out_dir: str | Path, *,
                 device: torch.device | str = "cpu", seed: int = 0, progress: bool = True,
                 val_fraction: float = 0.1, init_state_dict: dict[str, torch.Tensor] | None = None,
                 scan_m: np.ndarray | None = None, state: np.ndarray | None = None) -> dict[str, Any]:
    """Fit the LSTM memory on the frozen VAE: writes ``out_dir/memory.pt``.

    Every frame is encoded once to its VAE mean (and once mirrored, for the flip augmentation, applied to a
    whole window at a time); windows come from :func:`cut_windows`; the loss is :func:`memory_loss` with the
    frozen decoder. Arguments as :func:`train_vae`, plus ``step`` (N,) (step of each frame within its episode)
    and ``vae_path`` (the ``vae.pt`` to build on; its resolution and range must match the data). Pass the
    VAE's ``val_fraction`` and ``seed`` to hold out the same episodes as the VAE did. ``init_state_dict``
    starts from existing LSTM weights (fine-tuning; a scan head they lack starts fresh). ``scan_m`` (N, bins)
    metres: the range scans the scan head learns (required when ``cfg.scan_bins`` > 0, and only then).
    ``state`` (N, 14): each frame's ``s_t``, whose ego-motion a ``cfg.ego_motion`` LSTM reads (required then).

    Returns:
        Metrics: ``best_val_loss``, ``best_epoch``, ``val_past``, ``val_now`` (summed squared error per frame,
        normalised units), ``epochs``, ``wall_s``, window counts, ``path``.
    """
    _check_frames(raw_m, target_m, episode, step)
    t0 = time.perf_counter()
    device, out_dir = torch.device(device), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vae, vmeta = load_vae(vae_path, device)
    _, h, w = raw_m.shape
    if (vmeta["height_px"], vmeta["width_px"]) != (h, w) or float(vmeta["max_range_m"]) != float(max_range_m):
        raise ValueError(f"{vae_path} was trained on {vmeta['width_px']}x{vmeta['height_px']} at "
                         f"{vmeta['max_range_m']} m; the data is {w}x{h} at {max_range_m} m")
    if (scan_m is not None) != (cfg.scan_bins > 0) or (
            scan_m is not None and scan_m.shape != (len(raw_m), cfg.scan_bins)):
        raise ValueError(f"represent.memory.scan_bins = {cfg.scan_bins} needs one scan of that many sectors per frame, "
                         f"got {None if scan_m is None else tuple(scan_m.shape)} for {len(raw_m)} frames (a dataset "
                         f"collected with scan_bins records them)")
    if cfg.ego_motion and (state is None or state.shape != (len(raw_m), 14)):
        raise ValueError(f"represent.memory.ego_motion needs the state of every frame, got "
                         f"{None if state is None else tuple(state.shape)} for {len(raw_m)} frames")
    scan = ego = None
    if scan_m is not None:
        from ..sim.scan import mirror_scan
        now = torch.from_numpy(np.ascontiguousarray(scan_m, dtype=np.float32)) / float(max_range_m)
        scan = (now, mirror_scan(now))
    if cfg.ego_motion:
        e = ego_inputs(torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32)))
        ego = (e, mirror_ego(e))
    extras = _MemoryExtras(scan=scan, scan_weight=float(cfg.scan_weight), ego=ego)
    vae.requires_grad_(False)
    raw = torch.from_numpy(np.ascontiguousarray(raw_m, dtype=np.float32))
    tgt = torch.from_numpy(np.ascontiguousarray(target_m, dtype=np.float32))
    mu, mu_flip = (_encode_all(vae, raw, max_range_m, f, device) for f in (False, True))
    chunks = cut_episode_chunks(episode, step, cfg.sequence_length, cfg.horizon_steps)
    ch = {"now": torch.from_numpy(chunks.now_idx), "past": torch.from_numpy(chunks.past_idx),
          "pv": torch.from_numpy(chunks.past_valid), "nv": torch.from_numpy(chunks.now_valid)}
    train_ep, val_ep = split_by_episode(episode, val_fraction, seed)
    train_rows, val_rows = _idx(chunks.episode, train_ep), _idx(chunks.episode, val_ep)
    win: dict[str, torch.Tensor] = {}
    train_w = torch.zeros(0, dtype=torch.long)
    if not cfg.carry_state:  # windows only for the release's way of training; held out is always whole episodes
        windows = cut_windows(episode, step, cfg.sequence_length, cfg.horizon_steps)
        win = {"now": torch.from_numpy(windows.now_idx), "past": torch.from_numpy(windows.past_idx),
               "pv": torch.from_numpy(windows.past_valid), "nv": torch.from_numpy(windows.now_valid)}
        train_w = _idx(windows.episode, train_ep)
    loss_kw = {"thin_weight": cfg.thin_weight, "thin_width_px": cfg.thin_width_px, "thin_step": cfg.thin_step,
               "latent_weight": cfg.latent_weight}
    path = out_dir / "memory.pt"
    meta = {"latent_dim": vae.latent_dim, "hidden_dim": cfg.hidden_dim, "horizon_steps": cfg.horizon_steps,
            "sequence_length": cfg.sequence_length, "carry_state": cfg.carry_state, "height_px": h, "width_px": w,
            "max_range_m": float(max_range_m), "vae_sha256": sha256_file(vae_path), "vae_meta": vmeta,
            **({"scan_bins": cfg.scan_bins} if cfg.scan_bins else {}),
            **({"ego_motion": True} if cfg.ego_motion else {})}

    def build() -> Memory:
        model = Memory(vae.latent_dim, cfg.hidden_dim, cfg.scan_bins, cfg.ego_motion)
        if init_state_dict is not None:
            missing, unexpected = model.load_state_dict(init_state_dict, strict=False)
            if unexpected or any(not k.startswith("scan_head.") for k in missing):
                raise ValueError(f"init_state_dict does not fit this memory: missing {missing}, "
                                 f"unexpected {unexpected}")
        return model.to(device)

    def train_epoch(model: Memory, opt: torch.optim.Optimizer, gen: torch.Generator) -> dict[str, float]:
        if cfg.carry_state:  # truncated BPTT through whole episodes, batch_size episodes at a time
            perm = train_rows[torch.randperm(len(train_rows), generator=gen)]
            sums = np.zeros(5)
            for i in range(0, len(perm), cfg.batch_size):
                b = perm[i:i + cfg.batch_size]
                flip = torch.rand(len(b), generator=gen) < 0.5  # a whole episode mirrored
                sums += _episode_pass(model, vae, mu, mu_flip, tgt, ch, b, flip, max_range_m, device, opt, loss_kw,
                                      extras)
            return _episode_losses(sums, extras.scan_weight if scan is not None else 0.0)
        perm = train_w[torch.randperm(len(train_w), generator=gen)]  # independent windows (the release's way)
        wsums = np.zeros(4)
        for i in range(0, len(perm), cfg.batch_size):
            b = perm[i:i + cfg.batch_size]
            flip = torch.rand(len(b), generator=gen) < 0.5
            total, past, now, scan_term, _ = _memory_batch(
                model, vae, mu, mu_flip, tgt, win["now"][b], win["past"][b], win["pv"][b], win["nv"][b], flip,
                max_range_m, device, loss_kw=loss_kw, extras=extras)
            opt.zero_grad(set_to_none=True)
            total.backward()
            opt.step()
            wsums += len(b) * np.array([total.item(), past.item(), now.item(), scan_term.item()])
        return dict(zip(("loss", "past", "now", "scan"), (float(v) for v in wsums / len(perm))))

    def validate(model: Memory) -> dict[str, float]:
        # Held out as the policy runs it: whole episodes from their first step, the state carried throughout.
        with torch.inference_mode():
            vsums = sum((_episode_pass(model, vae, mu, mu_flip, tgt, ch, val_rows[i:i + cfg.batch_size], None,
                                       max_range_m, device, loss_kw=loss_kw, extras=extras)
                         for i in range(0, len(val_rows), cfg.batch_size)),
                        np.zeros(5))
        return _episode_losses(vsums, extras.scan_weight if scan is not None else 0.0)

    def save_best(model: Memory, val: dict, epoch: int) -> None:
        atomic_save(with_hash({"format": MEMORY_FORMAT, "state_dict": model.state_dict(), "meta": meta,
                               "config": to_dict(cfg), "metrics": {"val": val, "epoch": epoch}}, "memory"), path)

    key_arrays = ((raw_m, target_m, episode, step) + (() if scan_m is None else (scan_m,))
                  + (() if not cfg.ego_motion else (state,)))
    fit = _fit("LSTM", "memory", build, cfg, out_dir, _fit_key("memory", cfg, seed, *key_arrays),
               seed=seed, device=device, progress=progress, t0=t0,
               best={"loss": float("inf"), "epoch": -1, "past": float("nan"), "now": float("nan"),
                     "scan": float("nan")},
               train_epoch=train_epoch, validate=validate, save_best=save_best)
    best = fit.best
    return {"best_val_loss": best["loss"], "best_epoch": best["epoch"], "val_past": best["past"],
            "val_now": best["now"], **({"val_scan": best["scan"]} if scan is not None else {}),
            "epochs": fit.epochs, "wall_s": fit.wall_s, "stopped_by": fit.stopped_by,
            "carry_state": cfg.carry_state, "train_episodes": len(train_rows), "val_episodes": len(val_rows),
            "train_windows": len(train_w), "path": str(path)}
