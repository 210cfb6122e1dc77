"""The depth VAE of CMRL (paper Section 3.2): six convolutions + two linear heads, six transposed convolutions.

The encoder maps a normalised depth image ``x = depth / max_range`` in [0, 1] (Shape: (B, 1, H, W)) to the mean
and log-variance of a Gaussian over ``n_z`` latents; the decoder maps a latent back to an image through a
sigmoid. Training reconstructs the collision-aware (CA) image from the raw one (or the raw image itself for the
ablations); at policy time only the mean is used (:meth:`VAE.encode_mu`).

Layer layouts (chosen by :func:`conv_plan` from the resolution alone, so a checkpoint's height and width rebuild
its network):

``release`` (both sides >= 190 px, e.g. the ``paper`` profile, 256 x 256): the official release exactly. Six 4 x 4
convolutions, stride 2, no padding, ReLU; channels 1-8-16-32-64-128-256; spatial 256 -> 127 -> 62 -> 30 -> 14
-> 6 -> 2, flatten 256 * 2 * 2 = 1024; linear heads 1024 -> 64 (mu) and 1024 -> 64 (log-variance). Decoder:
linear 64 -> 1024, six 4 x 4 stride-2 transposed convolutions 2 -> 6 -> 14 -> 30 -> 62 -> 127 -> 256 (output
padding 1 on the 62 -> 127 layer, 0 elsewhere), ReLU between, sigmoid out.

``compact`` (smaller inputs, any side >= 32 px): padding 1; a layer halves a side with a 4 x 4 stride-2 kernel
while that side is >= 4 px and keeps it with a 3 x 3 stride-1 kernel once it is down to 2-3 px. For the ``cpu``
profile (64 x 64): 64 -> 32 -> 16 -> 8 -> 4 -> 2 -> 2 (five 4 x 4 stride-2 layers, then one 3 x 3 stride-1),
channels :data:`COMPACT_CHANNELS` = 1-8-16-32-64-64-128, flatten 128 * 2 * 2 = 512; for 32 x 32:
32 -> 16 -> 8 -> 4 -> 2 -> 2 -> 2. The channel ladder is the release's up to 64 and then narrower, because
the encoder's mean path must run >= 8,000 images/s on a 2-core CPU (512 images at 64 x 64, see
``bench/encoder.py:bench_encoder``). The decoder mirrors the encoder layer by layer, output padding chosen
so that every transposed convolution lands exactly on the size its convolution started from; construction
checks that the decoder's output shape equals the input shape.

:func:`vae_loss` is the release's objective: summed squared error per image + ``lambda_kl`` * KL.
:func:`normalize_depth` is the one depth preprocessing of training and inference; :func:`load_vae` rebuilds a
``vae.pt`` checkpoint (written with :func:`cmrl_ti.fileio.atomic_save`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .checkpoint import read_checkpoint

VAE_FORMAT = "cmrl-vae/1"
"""``format`` of ``vae.pt`` (written by ``represent/training.py:train_vae``)."""

RELEASE_CHANNELS: tuple[int, ...] = (1, 8, 16, 32, 64, 128, 256)
"""Channel ladder of the official release (input channel first)."""
COMPACT_CHANNELS: tuple[int, ...] = (1, 8, 16, 32, 64, 64, 128)
"""Channel ladder of the compact layout (CPU speed: see the module docstring)."""
RELEASE_MIN_SIDE_PX = 190
"""Smallest side for which six unpadded 4 x 4 stride-2 convolutions leave at least one pixel."""
MIN_SIDE_PX = 32
"""Smallest side the compact layout accepts."""
NUM_LAYERS = 6


@dataclass(frozen=True)
class ConvSpec:
    """One encoder convolution and the transposed convolution that inverts it (per axis: (height, width))."""

    kernel: tuple[int, int]
    stride: tuple[int, int]
    padding: tuple[int, int]
    size_in: tuple[int, int]
    """Spatial size entering the convolution (and leaving the matching transposed convolution)."""
    size_out: tuple[int, int]
    """Spatial size leaving the convolution."""
    output_padding: tuple[int, int]
    """Output padding of the transposed convolution so that it returns exactly ``size_in``."""


def _axis(n: int, k: int, s: int, p: int) -> tuple[int, int]:
    out = (n + 2 * p - k) // s + 1
    op = n - ((out - 1) * s - 2 * p + k)
    return out, op


def conv_plan(height_px: int, width_px: int) -> tuple[str, list[ConvSpec]]:
    """The layout name (``release`` or ``compact``) and the six layer specs for an input of this size.

    Raises:
        ValueError: if a side is below 32 px.
    """
    if min(height_px, width_px) < MIN_SIDE_PX:
        raise ValueError(f"the VAE needs images of at least {MIN_SIDE_PX} x {MIN_SIDE_PX} px, got "
                         f"{width_px} x {height_px} (width x height)")
    layout = "release" if min(height_px, width_px) >= RELEASE_MIN_SIDE_PX else "compact"
    size = (height_px, width_px)
    specs = []
    for _ in range(NUM_LAYERS):
        if layout == "release":
            ksp = [(4, 2, 0), (4, 2, 0)]
        else:
            ksp = [(4, 2, 1) if n >= 4 else (3, 1, 1) for n in size]
        (oh, oph), (ow, opw) = (_axis(n, *a) for n, a in zip(size, ksp))
        specs.append(ConvSpec(kernel=(ksp[0][0], ksp[1][0]), stride=(ksp[0][1], ksp[1][1]),
                              padding=(ksp[0][2], ksp[1][2]), size_in=size, size_out=(oh, ow),
                              output_padding=(oph, opw)))
        size = (oh, ow)
    return layout, specs


def normalize_depth(depth_m: torch.Tensor, max_range_m: float) -> torch.Tensor:
    """Metres -> [0, 1]: divide by the max range and clip; invalid readings (0, NaN, +-inf) become 0.

    The one preprocessing path of VAE training, the LSTM and the frozen encoder. Same shape as the input.
    """
    x = depth_m.to(torch.float32) * (1.0 / max_range_m)  # a new tensor; the rest is in place
    return x.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0).clamp_(0.0, 1.0)


class VAE(nn.Module):
    """Convolutional VAE for one depth resolution.

    Args:
        height_px: Image height H.
        width_px: Image width W.
        latent_dim: n_z (paper: 64).
        channels: Channel ladder, 7 values starting with 1; default :data:`RELEASE_CHANNELS` for the release
            layout and :data:`COMPACT_CHANNELS` for the compact one (checkpoints store it).
    """

    def __init__(self, height_px: int, width_px: int, latent_dim: int = 64, *,
                 channels: tuple[int, ...] | None = None) -> None:
        super().__init__()
        self.layout, self.plan = conv_plan(height_px, width_px)
        if channels is None:
            channels = RELEASE_CHANNELS if self.layout == "release" else COMPACT_CHANNELS
        channels = tuple(int(c) for c in channels)
        if len(channels) != NUM_LAYERS + 1 or channels[0] != 1 or min(channels) < 1:
            raise ValueError(f"channels must be {NUM_LAYERS + 1} positive values starting with 1, got {channels}")
        if latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {latent_dim}")
        self.height_px, self.width_px, self.latent_dim, self.channels = height_px, width_px, latent_dim, channels
        grid = self.plan[-1].size_out
        self.grid = grid
        """Spatial size after the last convolution."""
        self.flat_dim = channels[-1] * grid[0] * grid[1]
        """Length of the flattened encoder output (1024 for the release at 256 x 256)."""

        enc: list[nn.Module] = []
        for i, s in enumerate(self.plan):
            enc += [nn.Conv2d(channels[i], channels[i + 1], s.kernel, s.stride, s.padding), nn.ReLU(inplace=True)]
        self.encoder = nn.Sequential(*enc, nn.Flatten())
        self.fc_mu = nn.Linear(self.flat_dim, latent_dim)
        self.fc_logvar = nn.Linear(self.flat_dim, latent_dim)

        self.fc_dec = nn.Linear(latent_dim, self.flat_dim)
        dec: list[nn.Module] = []
        for i in reversed(range(NUM_LAYERS)):
            s = self.plan[i]
            dec.append(nn.ConvTranspose2d(channels[i + 1], channels[i], s.kernel, s.stride, s.padding,
                                          output_padding=s.output_padding))
            dec.append(nn.ReLU(inplace=True) if i > 0 else nn.Sigmoid())
        self.decoder = nn.Sequential(*dec)

        with torch.no_grad():
            out = self.decoder(torch.zeros(1, channels[-1], *grid))
        if tuple(out.shape[-2:]) != (height_px, width_px):  # a bug in conv_plan, not user input
            raise RuntimeError(f"decoder returns {tuple(out.shape[-2:])}, expected {(height_px, width_px)}")

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance. ``x`` Shape: (B, 1, H, W) in [0, 1]; returns two (B, n_z)."""
        h = self.encoder(x)
        return self.fc_mu(h), self.fc_logvar(h)

    def encode_mu(self, x: torch.Tensor) -> torch.Tensor:
        """The mean alone (policy time). Shape: (B, 1, H, W) -> (B, n_z)."""
        return self.fc_mu(self.encoder(x))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Image in [0, 1] from latents. Shape: (B, n_z) -> (B, 1, H, W)."""
        return self.decoder(self.fc_dec(z).view(z.shape[0], self.channels[-1], *self.grid))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(x_hat, mu, logvar)``: decodes a reparameterised sample in training mode, the mean in eval mode."""
        mu, logvar = self.encode(x)
        if self.training:
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            z = mu
        return self.decode(z), mu, logvar

    def intermediate_sizes(self) -> list[tuple[int, int]]:
        """Spatial size after each encoder convolution (for checks and docs)."""
        return [s.size_out for s in self.plan]


def vae_loss(x_hat: torch.Tensor, target: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             lambda_kl: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The CA-VAE objective (paper eq. for L_CA; release: summed MSE + KL with weight 1).

    ``recon`` is the squared error summed over the pixels of an image and averaged over the batch (the release's
    ``reduction="sum"`` MSE, divided by the batch size so the scale does not depend on it); ``kl`` is
    ``-0.5 * sum_i (1 + logvar_i - mu_i^2 - exp(logvar_i))`` per image, averaged over the batch.

    Args:
        x_hat: Reconstruction. Shape: (B, 1, H, W) (or any shape matching ``target``).
        target: Target image in [0, 1], same shape.
        mu: Latent means. Shape: (B, n_z).
        logvar: Latent log-variances. Shape: (B, n_z).
        lambda_kl: KL weight.

    Returns:
        ``(total, recon, kl)``, scalars; ``total = recon + lambda_kl * kl``.
    """
    if x_hat.shape != target.shape:
        raise ValueError(f"reconstruction {tuple(x_hat.shape)} and target {tuple(target.shape)} differ in shape")
    b = x_hat.shape[0]
    recon = (x_hat - target).pow(2).reshape(b, -1).sum(1).mean()
    kl = (-0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp()).sum(1)).mean()
    return recon + lambda_kl * kl, recon, kl


def load_vae(path: str | Path, device: torch.device | str = "cpu") -> tuple[VAE, dict[str, Any]]:
    """Rebuild a VAE from ``vae.pt``; returns ``(vae in eval mode, meta)``. Raises ``ValueError`` on another format."""
    ckpt = read_checkpoint(path, VAE_FORMAT, "vae", device)
    meta = ckpt["meta"]
    vae = VAE(meta["height_px"], meta["width_px"], meta["latent_dim"], channels=tuple(meta["channels"]))
    vae.load_state_dict(ckpt["state_dict"])
    return vae.to(device).eval(), meta
