"""Representation sections: collision-aware preprocessing, the VAE and the LSTM memory."""

from __future__ import annotations

from dataclasses import dataclass, field

from .base import FitConfig, check


@dataclass(frozen=True, kw_only=True)
class CollisionAwareConfig:
    """Collision-aware (CA) preprocessing: edges -> back-projection -> inflation -> fusion with the raw depth."""

    d_uav_m: float = 0.3
    """Effective UAV size (twice the default body radius; the release used 0.2 m). Edge points grow into
    spheres of diameter d_uav and the raw depth is pulled in by d_uav / 2."""
    canny_low: int = 30
    """Lower Canny threshold on the depth image scaled to 0-255 over the max range (release: 30)."""
    canny_high: int = 50
    """Upper Canny threshold (release: 50)."""
    min_jump_ratio: float = 0.1
    """An edge pixel is kept only where depth jumps by more than this fraction within its 3 x 3 neighbourhood:
    a true discontinuity, not the smooth gradient of the floor at low resolution."""
    snap_radius_px: int = 2
    """Each edge pixel moves onto the obstacle side: to the pixel closest to it, within this radius, whose depth
    is within ``1 + min_jump_ratio`` of the window's minimum (``min_jump_ratio = 0``: the minimum itself)."""

    def __post_init__(self) -> None:
        check(self.d_uav_m > 0, "d_uav_m", f"must be positive, got {self.d_uav_m}")
        check(0 <= self.canny_low <= self.canny_high <= 255, "canny_low", "need 0 <= low <= high <= 255")
        check(self.min_jump_ratio >= 0, "min_jump_ratio", "must be >= 0")
        check(self.snap_radius_px >= 0, "snap_radius_px", "must be >= 0")


@dataclass(frozen=True, kw_only=True)
class VAEConfig(FitConfig):
    """VAE: six convolutions + two linear heads (mu, log-variance), six transposed convolutions + sigmoid.

    The fitting fields come from :class:`~.base.FitConfig`: Adam (learning rate halved on plateau), 64 images a
    batch, early stopping on the held-out loss or ``time_budget_s`` (about 60 s an epoch for 60 k frames at
    64 x 64 on one core).
    """

    latent_dim: int = 64
    """n_z."""
    lambda_kl: float = 1.0
    """Weight of the KL term; the reconstruction term is the per-image summed squared error (release: summed
    MSE with KL weight 1), so the two stay on the release's scale."""
    val_fraction: float = 0.1
    """Held-out fraction (split by episode)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check(self.latent_dim >= 1, "latent_dim", "must be >= 1")
        check(self.lambda_kl >= 0, "lambda_kl", "must be >= 0")
        check(0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)")


@dataclass(frozen=True, kw_only=True)
class MemoryConfig(FitConfig):
    """LSTM memory over VAE means, trained to reconstruct the frames at t - T and t.

    The fitting fields come from :class:`~.base.FitConfig`, with 32 sequences a batch (about 80 s an epoch for
    the default dataset on one core).
    """

    hidden_dim: int = 256
    """LSTM hidden units."""
    horizon_steps: int = 10
    """T: the past frame reconstructed, in control steps (1 s at 10 Hz)."""
    sequence_length: int = 32
    """Chunk (``carry_state``) or window length, in steps: gradients flow back this far."""
    carry_state: bool = True
    """Train the way the policy runs: whole episodes from their first step, in consecutive chunks with the
    LSTM state carried between them (truncated BPTT), so that step 500 of an episode is in the training
    distribution. ``False``: independent windows from a zero state (the release's way)."""
    batch_size: int = 32
    """Sequences per batch."""
    thin_weight: float = 0.0
    """Extra loss weight of thin near structures (a departure from the paper's plain squared error, off at 0):
    each target pixel that a grey closing of ``thin_width_px`` lifts by more than ``thin_step`` counts
    ``1 + thin_weight`` times, in training and in the held-out loss (``represent/memory.py``)."""
    thin_width_px: int = 5
    """Odd window of the thin-structure mask: structures narrower than this many pixels are marked."""
    thin_step: float = 0.05
    """Least depth step of the thin-structure mask, in units of the max range (0.05 = 0.5 m at 10 m)."""
    scan_bins: int = 0
    """Sectors of the scan head (a departure from the paper, off at 0): a second linear head on ``h_t`` learns the
    range scan around the drone (``sim/scan.py``), which stage 2 then records for every frame. The actor reads
    it with ``train.memory_features: latent_past_scan``."""
    scan_weight: float = 50.0
    """Weight of the scan head's squared error (summed over the sectors, in units of the camera range) in the loss."""
    latent_weight: float = 0.0
    """Weight of a latent-space term in the LSTM's loss (a departure from the paper, off at 0): the squared error
    of ``z~_{t-T}`` and ``z~_t`` against the VAE means of those frames, summed over the latent, next to the two
    image terms (``represent/memory.py:memory_loss``). The image loss alone leaves ``z~_{t-T}`` off the VAE's
    means (E24: error 0.33 against the past frame's mean, 0.05 with weight 1 in E56), and the actor reads it
    beside ``mu_t``."""
    ego_motion: bool = False
    """The LSTM also reads the drone's horizontal velocity (yaw frame) and yaw rate at each step
    (``represent/memory.py:ego_inputs``; a departure from the paper, whose LSTM reads the VAE means only)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check(self.hidden_dim >= 1, "hidden_dim", "must be >= 1")
        check(self.scan_bins >= 0, "scan_bins", "must be >= 0")
        check(self.scan_weight >= 0, "scan_weight", "must be >= 0")
        check(self.thin_weight >= 0, "thin_weight", "must be >= 0")
        check(self.latent_weight >= 0, "latent_weight", "must be >= 0")
        check(self.thin_width_px >= 1 and self.thin_width_px % 2 == 1, "thin_width_px", "must be a positive odd number")
        check(self.thin_step >= 0, "thin_step", "must be >= 0")
        check(self.horizon_steps >= 1, "horizon_steps", "must be >= 1")
        check(self.sequence_length > self.horizon_steps, "sequence_length", "must exceed horizon_steps")


@dataclass(frozen=True, kw_only=True)
class RepresentConfig:
    """Everything the representation stage needs."""

    ca: CollisionAwareConfig = field(default_factory=CollisionAwareConfig)
    """CA preprocessing."""
    vae: VAEConfig = field(default_factory=VAEConfig)
    """VAE."""
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    """LSTM memory."""
