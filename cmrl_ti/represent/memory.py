"""The LSTM memory of CMRL (paper Section 3.3): VAE means in, a 256-unit hidden state out.

A one-layer LSTM runs over the sequence of VAE means ``mu_t``; a linear head maps each hidden state ``h_t`` to
two predicted latents, ``z~_{t-T}`` (the frame T steps ago) and ``z~_t`` (the current frame). Both are decoded
by the frozen VAE decoder and compared with the corresponding (CA) target images (:func:`memory_loss`). The
release's head had a third, untrained "future" output; it is left out. At policy time only ``h_t`` is used,
carried from step to step and zeroed at episode start (:meth:`Memory.step`).

Optionally (``scan_bins > 0``, a departure from the paper) a second linear head maps ``h_t`` to the range scan
around the drone (``sim/scan.py``, normalised by the camera range): what is beside and behind it now, most of
which the 70-degree camera saw only earlier. It is trained next to the two reconstructions
(:func:`scan_loss`) and read by the actor with the ``latent_past_scan`` features.

Optionally (``ego_motion``, a departure from the paper) the LSTM also reads the drone's own motion at each
step (:func:`ego_inputs`: horizontal velocity in the yaw frame and yaw rate, from the state ``s_t`` the actor
gets anyway), so that it can carry what it saw into the current body frame (dead reckoning) instead of guessing
the motion from the images.

Optionally (``thin_weight > 0``, a departure from the paper's plain sum of squared errors) the pixels of thin
near structures weigh more in that loss (:func:`thin_obstacle_mask`): a far 1 cm pole is a few pixels of a
64 x 64 frame even after the CA inflation, so it barely moves the summed error of a frame.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .checkpoint import read_checkpoint

MEMORY_FORMAT = "cmrl-memory/1"
"""``format`` of ``memory.pt`` (written by ``represent/training.py:train_memory``)."""

State = tuple[torch.Tensor, torch.Tensor]
"""LSTM state ``(h, c)``, each Shape: (1, N, hidden_dim) (the ``nn.LSTM`` layout)."""

EGO_DIM = 3
"""Inputs of :func:`ego_inputs`."""
_EGO_SCALE = (4.0, 4.0, 0.6)
"""m/s, m/s, rad/s: about the largest speeds the policies fly and the yaw-rate limit (inputs of order 1)."""


def ego_inputs(state: torch.Tensor) -> torch.Tensor:
    """The drone's own motion from ``s_t`` (``task/navigation.py:state_vector``, Shape: (..., 14)): forward and
    leftward velocity in the yaw frame and the body yaw rate, each over :data:`_EGO_SCALE`. Shape: (..., 3).

    Left-right mirroring negates the last two (:func:`mirror_ego`).
    """
    vel_w, yaw, rate = state[..., 5:7], state[..., 10], state[..., 13]
    c, s = torch.cos(yaw), torch.sin(yaw)
    fwd = c * vel_w[..., 0] + s * vel_w[..., 1]
    left = -s * vel_w[..., 0] + c * vel_w[..., 1]
    return torch.stack([fwd / _EGO_SCALE[0], left / _EGO_SCALE[1], rate / _EGO_SCALE[2]], dim=-1)


def mirror_ego(ego: torch.Tensor) -> torch.Tensor:
    """:func:`ego_inputs` of the left-right mirrored flight. Shape: (..., 3)."""
    return ego * torch.tensor([1.0, -1.0, -1.0], dtype=ego.dtype, device=ego.device)


class Memory(nn.Module):
    """LSTM over VAE means with a past/current latent prediction head.

    Args:
        latent_dim: n_z, the VAE latent size (input size).
        hidden_dim: LSTM hidden units (paper: 256).
        scan_bins: Sectors of the optional scan head (0: none, the paper's memory).
        ego_motion: Also read :func:`ego_inputs` at every step (False: the paper's VAE means only).
    """

    def __init__(self, latent_dim: int = 64, hidden_dim: int = 256, scan_bins: int = 0,
                 ego_motion: bool = False) -> None:
        super().__init__()
        if latent_dim < 1 or hidden_dim < 1 or scan_bins < 0:
            raise ValueError(f"latent_dim and hidden_dim must be >= 1 and scan_bins >= 0, got {latent_dim}, "
                             f"{hidden_dim}, {scan_bins}")
        self.latent_dim, self.hidden_dim, self.scan_bins = latent_dim, hidden_dim, scan_bins
        self.ego_motion = bool(ego_motion)
        self.lstm = nn.LSTM(latent_dim + (EGO_DIM if ego_motion else 0), hidden_dim, num_layers=1, batch_first=True)
        self.head = nn.Linear(hidden_dim, 2 * latent_dim)
        self.scan_head = nn.Linear(hidden_dim, scan_bins) if scan_bins else None

    def scan(self, h: torch.Tensor) -> torch.Tensor:
        """Predicted range scan over ``max_range``, from hidden states ``h`` (..., hidden). Shape: (..., bins)."""
        if self.scan_head is None:
            raise ValueError("this memory has no scan head (scan_bins = 0)")
        return self.scan_head(h)

    def inputs(self, mu: torch.Tensor, ego: torch.Tensor | None) -> torch.Tensor:
        """The LSTM's input: ``mu`` (..., n_z), with ``ego`` (..., 3) appended when the memory reads it."""
        if self.ego_motion != (ego is not None):
            raise ValueError("this memory reads the drone's ego-motion: pass the state" if self.ego_motion
                             else "this memory reads VAE means only, got ego-motion inputs")
        return mu if ego is None else torch.cat([mu, ego.to(mu.dtype)], dim=-1)

    def forward(self, mu_seq: torch.Tensor, state: State | None = None, ego_seq: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, State]:
        """Run over a batch of sequences.

        Args:
            mu_seq: VAE means. Shape: (B, L, n_z).
            state: Initial ``(h, c)``, each (1, B, hidden); ``None`` starts from zeros.
            ego_seq: :func:`ego_inputs` of each step, Shape: (B, L, 3), for a memory with ``ego_motion`` only.

        Returns:
            ``(h_seq (B, L, hidden), z_past (B, L, n_z), z_now (B, L, n_z), state)``: ``z_past[:, k]`` predicts
            the latent of the frame T steps before step k, ``z_now[:, k]`` that of step k.
        """
        if mu_seq.dim() != 3 or mu_seq.shape[-1] != self.latent_dim:
            raise ValueError(f"mu_seq must have shape (B, L, {self.latent_dim}), got {tuple(mu_seq.shape)}")
        h_seq, state = self.lstm(self.inputs(mu_seq, ego_seq), state)
        z_past, z_now = self.head(h_seq).split(self.latent_dim, dim=-1)
        return h_seq, z_past, z_now, state

    def step(self, mu: torch.Tensor, state: State | None, ego: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, State]:
        """One online step: ``mu`` Shape: (N, n_z), ``ego`` (N, 3) or None as in :meth:`inputs`.

        Returns ``h`` (N, hidden) and the new state.
        """
        out, state = self.lstm(self.inputs(mu, ego).unsqueeze(1), state)
        return out.squeeze(1), state

    def zero_state(self, n: int, device: torch.device | str | None = None) -> State:
        """A zero ``(h, c)`` for ``n`` sequences."""
        device = device if device is not None else self.head.weight.device
        z = torch.zeros(1, n, self.hidden_dim, device=device)
        return z, z.clone()


def _check_frozen(decoder: Callable[[torch.Tensor], torch.Tensor]) -> None:
    owner = decoder if isinstance(decoder, nn.Module) else getattr(decoder, "__self__", None)
    if isinstance(owner, nn.Module) and any(p.requires_grad for p in owner.parameters()):
        raise ValueError("memory_loss needs the frozen VAE decoder: call vae.requires_grad_(False) first "
                         "(the paper trains the LSTM against a fixed decoder)")


def thin_obstacle_mask(target: torch.Tensor, width_px: int, min_step: float) -> torch.Tensor:
    """Pixels of near structures narrower than ``width_px``: a black top-hat of normalised depth.

    A grey closing (a ``width_px`` square max filter, then a min filter of the same size, on the image with its
    border replicated) fills every valley of depth narrower than the window, that is, every nearer structure
    that is thinner than ``width_px`` pixels in some direction; a pixel is marked where the closing lifts it by
    more than ``min_step``. Wide obstacles, walls and the floor's smooth gradient are left unmarked.

    Args:
        target: Normalised depth (near = small). Shape: (..., H, W).
        width_px: Odd window size in pixels.
        min_step: Least depth step to count, in normalised units (0.05 = 0.5 m at a 10 m range).

    Returns:
        Bool mask of the same shape.
    """
    if width_px < 1 or width_px % 2 == 0:
        raise ValueError(f"width_px must be a positive odd number, got {width_px}")
    h, w = target.shape[-2:]
    x = target.reshape(-1, 1, h, w)
    r2 = 2 * (width_px // 2)  # the closing reads this far: pad once, so the border is not a valley
    dilated = F.max_pool2d(F.pad(x, (r2, r2, r2, r2), mode="replicate"), width_px, stride=1)
    closed = -F.max_pool2d(-dilated, width_px, stride=1)
    return ((closed - x) > min_step).reshape(target.shape)


def _masked_sse(x_hat: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                weight: torch.Tensor | None = None) -> torch.Tensor:
    err = (x_hat - target).pow(2)
    sse = (err if weight is None else err * weight).reshape(mask.shape[0], -1).sum(1)
    return (sse * mask).sum() / mask.sum().clamp_min(1)


def memory_loss(decoder: Callable[[torch.Tensor], torch.Tensor], z_past: torch.Tensor, z_now: torch.Tensor,
                target_past: torch.Tensor, target_now: torch.Tensor, past_valid_mask: torch.Tensor, *,
                now_valid_mask: torch.Tensor | None = None, thin_weight: float = 0.0, thin_width_px: int = 5,
                thin_step: float = 0.05, latent_weight: float = 0.0,
                mu_targets: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """L_LSTM = SSE(I_t, I^_t) + SSE(I_{t-T}, I^_{t-T}) (paper eq. for L_LSTM), with the past term masked.

    Both predicted latents are decoded by ``decoder`` (the VAE's ``decode``), whose parameters must be frozen:
    no gradient reaches the decoder, but gradients flow through it into the latents and the LSTM. Each term is
    the squared error summed over the pixels of a frame and averaged over the valid steps. The past term counts
    only steps whose frame T steps earlier exists (``past_valid_mask``): the release trained on zero padding
    before the episode start, which teaches the LSTM to "remember" blank frames; here those steps are skipped.

    Args:
        decoder: Latents (M, n_z) -> images (M, 1, H, W).
        z_past: Predicted past latents. Shape: (B, L, n_z).
        z_now: Predicted current latents. Shape: (B, L, n_z).
        target_past: Target images of step t - T. Shape: (B, L, H, W) or (B, L, 1, H, W), in [0, 1].
        target_now: Target images of step t, same shape.
        past_valid_mask: True where t - T lies inside the episode. Shape: (B, L) bool.
        now_valid_mask: True where step t exists (False on padding of short episodes); default all True.
        thin_weight: Extra weight of the target's thin-structure pixels (:func:`thin_obstacle_mask` with
            ``thin_width_px``, ``thin_step``): each such pixel's squared error counts ``1 + thin_weight`` times.
            0 (the default) is the paper's loss.
        latent_weight: Weight of a latent-space term (a departure from the paper, off at 0): each step's
            squared error between the predicted latents and the VAE means ``mu_targets`` = ``(mu_past, mu_now)``
            (each (B, L, n_z), the frames at t - T and t), summed over the n_z values, is added to its image
            term times this weight, so that ``z~_{t-T}`` lies on the VAE mean of the past frame and not only
            decodes near it.

    Returns:
        ``(total, past_term, now_term)``, scalars; ``total = past_term + now_term``.
    """
    _check_frozen(decoder)
    b, L, nz = z_now.shape
    if z_past.shape != z_now.shape:
        raise ValueError(f"z_past {tuple(z_past.shape)} and z_now {tuple(z_now.shape)} differ in shape")
    if past_valid_mask.shape != (b, L):
        raise ValueError(f"past_valid_mask must have shape {(b, L)}, got {tuple(past_valid_mask.shape)}")
    if target_now.shape[:2] != (b, L) or target_past.shape != target_now.shape:
        raise ValueError(f"targets must have shape ({b}, {L}, [1,] H, W), got {tuple(target_past.shape)} and "
                         f"{tuple(target_now.shape)}")
    now_mask = torch.ones_like(past_valid_mask) if now_valid_mask is None else now_valid_mask
    h, w = target_now.shape[-2:]
    x_hat = decoder(torch.cat([z_past, z_now], 0).reshape(2 * b * L, nz)).reshape(2, b * L, h, w)
    t_past, t_now = target_past.reshape(b * L, h, w), target_now.reshape(b * L, h, w)
    w_past = w_now = None
    if thin_weight > 0:
        w_past, w_now = (1.0 + thin_weight * thin_obstacle_mask(t, thin_width_px, thin_step).to(x_hat.dtype)
                         for t in (t_past, t_now))
    past_m, now_m = (past_valid_mask & now_mask).reshape(-1).to(x_hat.dtype), now_mask.reshape(-1).to(x_hat.dtype)
    past = _masked_sse(x_hat[0], t_past, past_m, w_past)
    now = _masked_sse(x_hat[1], t_now, now_m, w_now)
    if latent_weight > 0:
        if mu_targets is None or any(m.shape != z_now.shape for m in mu_targets):
            raise ValueError(f"latent_weight needs mu_targets (mu_past, mu_now) of shape {tuple(z_now.shape)}")
        past = past + latent_weight * _masked_sse(z_past.reshape(b * L, nz), mu_targets[0].reshape(b * L, nz), past_m)
        now = now + latent_weight * _masked_sse(z_now.reshape(b * L, nz), mu_targets[1].reshape(b * L, nz), now_m)
    return past + now, past, now


def scan_loss(scan_pred: torch.Tensor, scan_target: torch.Tensor, valid_mask: torch.Tensor) -> torch.Tensor:
    """Squared error of the scan head summed over the sectors, averaged over valid steps.

    Shapes: ``scan_pred`` and ``scan_target`` (B, L, bins), in units of the camera range; ``valid_mask`` (B, L) bool.
    """
    if scan_pred.shape != scan_target.shape or scan_pred.shape[:2] != valid_mask.shape:
        raise ValueError(f"scan prediction {tuple(scan_pred.shape)}, target {tuple(scan_target.shape)} and mask "
                         f"{tuple(valid_mask.shape)} disagree")
    b, L, bins = scan_pred.shape
    return _masked_sse(scan_pred.reshape(b * L, bins), scan_target.reshape(b * L, bins),
                       valid_mask.reshape(-1).to(scan_pred.dtype))


def load_memory(path: str | Path, device: torch.device | str = "cpu") -> tuple[Memory, dict[str, Any]]:
    """Rebuild the LSTM memory from ``memory.pt``; returns ``(memory in eval mode, meta)``."""
    ckpt = read_checkpoint(path, MEMORY_FORMAT, "memory", device)
    meta = ckpt["meta"]
    memory = Memory(meta["latent_dim"], meta["hidden_dim"], int(meta.get("scan_bins", 0)),
                    bool(meta.get("ego_motion", False)))
    memory.load_state_dict(ckpt["state_dict"])
    return memory.to(device).eval(), meta
