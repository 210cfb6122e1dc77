"""Typed, frozen configuration: the one source of truth for every number the simulator uses.

Every section is a frozen keyword-only dataclass with a docstring under each field, validated in
``__post_init__``; invalid values raise :class:`ConfigError` naming the key. Conversion to and from nested dicts
and YAML, and command-line overrides, live in :mod:`cmrl_ti.config_io`.

Units are in the names (``_m``, ``_s``, ``_mps2``, ``_radps``, ``_deg``); frames follow the world frame
of the garage: x across the room, y along it (start near y = 0, goal near y = 30), z up.
"""

from __future__ import annotations

import dataclasses
import math
import types
from dataclasses import dataclass, field
from typing import Mapping

from .train.settings import TrainConfig


class ConfigError(ValueError):
    """A configuration key is unknown or its value is invalid; the message names the dotted key."""


MAX_IMAGE_SIDE_PX = 2048
"""Largest accepted depth image side (the paper's camera is 256 x 256)."""
MAX_ENVS = 65536
"""Largest accepted number of parallel environments."""
MAX_BATCH_PIXELS = 1 << 28
"""Largest accepted environments x image pixels (1 GiB of float32 depth per step)."""


def _check(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{key}: {message}")


# ----------------------------------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ScenePreset:
    """A family of garages: cylinder diameters drawn uniformly from a range, density set by a Poisson radius."""

    name: str
    """Preset name as used on the command line (``nominal``, ``ultra-small``, ...)."""
    diameter_range_m: tuple[float, float]
    """Cylinder diameters are drawn uniformly from ``[low, high]`` metres."""
    density_radii_m: tuple[float, ...]
    """Poisson-disk radii (minimum centre spacing) for evaluation, from dense to sparse."""
    default_radius_m: float
    """Radius used when none is given (training uses 3.5 m on ``nominal``)."""

    def __post_init__(self) -> None:
        low, high = self.diameter_range_m
        _check(low > 0.0, "diameter_range_m", f"diameters must be positive, got {self.diameter_range_m}")
        _check(low <= high, "diameter_range_m", f"range is upside down: {self.diameter_range_m}")
        _check(len(self.density_radii_m) > 0, "density_radii_m", "needs at least one radius")
        _check(all(r > 0 for r in self.density_radii_m), "density_radii_m", "radii must be positive")
        _check(list(self.density_radii_m) == sorted(self.density_radii_m), "density_radii_m",
               "must be listed from dense (small radius) to sparse (large radius)")
        _check(self.default_radius_m > 0, "default_radius_m", "must be positive")


# The paper's seven environments (Section 5.1). Radii scale with the diameter so that traversable gaps remain:
# the release's comments give 1.8-2.2 m for 1-5 cm, 1.9-2.5 m for 10-30 cm, and the paper's density figure
# uses 6.0-7.0 m for 400-500 cm; the others are interpolated so that the smallest centre spacing minus the
# largest diameter stays above one metre (a gap of more than three drone widths).
SCENE_PRESETS: Mapping[str, ScenePreset] = types.MappingProxyType({
    p.name: p for p in (
        ScenePreset(name="nominal", diameter_range_m=(0.10, 0.50), density_radii_m=(3.0, 3.5, 4.0),
                    default_radius_m=3.5),
        ScenePreset(name="ultra-small", diameter_range_m=(0.01, 0.05), density_radii_m=(1.8, 2.0, 2.2, 2.4),
                    default_radius_m=2.0),
        ScenePreset(name="small", diameter_range_m=(0.10, 0.30), density_radii_m=(1.9, 2.2, 2.5, 2.8),
                    default_radius_m=2.2),
        ScenePreset(name="medium", diameter_range_m=(0.40, 0.80), density_radii_m=(2.4, 2.8, 3.2, 3.6),
                    default_radius_m=2.8),
        ScenePreset(name="large", diameter_range_m=(1.00, 2.00), density_radii_m=(3.5, 4.0, 4.5, 5.0),
                    default_radius_m=4.0),
        ScenePreset(name="extra-large", diameter_range_m=(4.00, 5.00), density_radii_m=(6.0, 6.33, 6.67, 7.0),
                    default_radius_m=6.5),
        ScenePreset(name="mixed", diameter_range_m=(0.01, 5.00), density_radii_m=(4.0, 4.5, 5.0, 5.5),
                    default_radius_m=4.5),
    )
})
TEST_PRESETS: tuple[str, ...] = ("ultra-small", "small", "medium", "large", "extra-large", "mixed")
"""The six test environments of the paper, in table order."""


def scene_preset(name: str) -> ScenePreset:
    """Return the preset called ``name`` or raise :class:`ConfigError` listing the known ones."""
    if name not in SCENE_PRESETS:
        raise ConfigError(f"scene.preset: unknown preset {name!r}; known: {', '.join(SCENE_PRESETS)}")
    return SCENE_PRESETS[name]


@dataclass(frozen=True, kw_only=True)
class ArenaConfig:
    """The garage (official release geometry): room box, obstacle field, start and goal areas."""

    room_min_m: tuple[float, float, float] = (-10.0, -2.0, 0.0)
    """Lower corner of the rendered room (walls, floor) in world metres."""
    room_max_m: tuple[float, float, float] = (10.0, 38.0, 6.0)
    """Upper corner of the rendered room (walls, ceiling) in world metres."""
    obstacle_min_m: tuple[float, float] = (-10.0, 3.0)
    """Lower (x, y) corner of the area cylinder centres are drawn in."""
    obstacle_max_m: tuple[float, float] = (10.0, 33.0)
    """Upper (x, y) corner of the area cylinder centres are drawn in."""
    start_min_m: tuple[float, float, float] = (-8.0, 0.0, 3.0)
    """Lower corner of the start area."""
    start_max_m: tuple[float, float, float] = (8.0, 2.6, 3.0)
    """Upper corner of the start area."""
    goal_min_m: tuple[float, float, float] = (-8.0, 27.4, 3.0)
    """Lower corner of the goal area."""
    goal_max_m: tuple[float, float, float] = (8.0, 30.0, 4.0)
    """Upper corner of the goal area."""
    min_altitude_m: float = 0.4
    """Flying below this altitude counts as leaving the flight region ("exceed")."""
    endpoint_clearance_m: float = 1.5
    """No cylinder surface may come closer than this to the start or the goal."""
    min_gap_m: float = 1.0
    """Smallest free gap between two cylinder surfaces (keeps every layout traversable)."""
    path_grid_m: float = 0.1
    """Cell size of the occupancy grid used for the shortest-path check."""

    def __post_init__(self) -> None:
        for name in ("room", "obstacle", "start", "goal"):
            lo, hi = getattr(self, f"{name}_min_m"), getattr(self, f"{name}_max_m")
            _check(all(a <= b for a, b in zip(lo, hi)), f"{name}_min_m",
                   f"lower corner {lo} is not below upper corner {hi}")
        _check(self.min_altitude_m >= 0, "min_altitude_m", "must be >= 0")
        _check(self.endpoint_clearance_m >= 0, "endpoint_clearance_m", "must be >= 0")
        _check(self.min_gap_m > 0, "min_gap_m", "must be positive")
        _check(self.path_grid_m > 0, "path_grid_m", "must be positive")


@dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """Which garage family to generate and how."""

    preset: str = "nominal"
    """Scene preset name (see ``SCENE_PRESETS``)."""
    radius_m: float | None = None
    """Poisson-disk radius (minimum centre spacing); ``None`` takes the preset's default."""
    radius_range_m: tuple[float, float] | None = (2.0, 4.0)
    """Density range of the ``nominal`` (training) preset's pools: each pool scene draws its Poisson radius
    uniformly from ``[low, high]`` metres. It applies only to ``preset: nominal`` with ``radius_m`` unset; other
    presets, an explicit ``radius_m`` or ``None`` put every pool scene at ``resolved_radius_m`` (``None``: the
    paper's single 3.5 m, ``assets/configs/paper.yaml``). Departure from the paper: the test presets' free
    gaps go down to about 2 m, the single radius leaves about 3.5 m; measured in ``docs/experiments.md``."""
    pool_size: int = 128
    """Number of pre-generated scenes environments draw from at reset (generation is off the hot path)."""
    max_attempts: int = 50
    """Regenerations allowed before giving up on a layout that has no collision-free path."""
    randomize_endpoints: bool = True
    """Draw a fresh start and goal (clear of cylinders) at every reset; ``False`` flies each scene's own start
    and goal, as evaluation does (the path-excess metric needs the stored shortest path)."""

    def __post_init__(self) -> None:
        _check(self.preset in SCENE_PRESETS, "preset",
               f"unknown preset {self.preset!r}; known: {', '.join(SCENE_PRESETS)}")
        _check(self.radius_m is None or self.radius_m > 0, "radius_m", f"must be positive, got {self.radius_m}")
        if self.radius_range_m is not None:
            _check(len(self.radius_range_m) == 2, "radius_range_m", f"needs [low, high], got {self.radius_range_m}")
            lo, hi = self.radius_range_m
            _check(0 < lo <= hi, "radius_range_m", f"need 0 < low <= high, got {self.radius_range_m}")
        _check(1 <= self.pool_size <= 100_000, "pool_size", f"must be in [1, 100000], got {self.pool_size}")
        _check(1 <= self.max_attempts <= 10_000, "max_attempts", f"must be in [1, 10000], got {self.max_attempts}")

    @property
    def resolved_radius_m(self) -> float:
        """The Poisson radius actually used."""
        return self.radius_m if self.radius_m is not None else scene_preset(self.preset).default_radius_m


# ----------------------------------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class DepthNoiseConfig:
    """Optional depth noise for domain randomisation (off by default)."""

    enabled: bool = False
    """Apply the noise model to rendered depth."""
    sigma_base_m: float = 0.005
    """Standard deviation of the Gaussian noise at zero range."""
    sigma_quadratic_per_m: float = 0.002
    """Range-dependent part: sigma = base + quadratic * depth^2 (stereo-like error growth)."""
    dropout_prob: float = 0.01
    """Probability that a pixel is dropped (set to 0, the invalid value of real depth cameras)."""

    def __post_init__(self) -> None:
        _check(self.sigma_base_m >= 0, "sigma_base_m", "must be >= 0")
        _check(self.sigma_quadratic_per_m >= 0, "sigma_quadratic_per_m", "must be >= 0")
        _check(0.0 <= self.dropout_prob <= 1.0, "dropout_prob", "must be in [0, 1]")


SAMPLING_MODES = ("point", "footprint")


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """Pinhole depth camera fixed to the body (x forward, y left, z up), see ``sim/render.py``."""

    profile: str = "cpu"
    """Name of the profile these values came from (recorded in artifacts)."""
    width_px: int = 64
    """Image width in pixels."""
    height_px: int = 64
    """Image height in pixels."""
    hfov_deg: float = 70.0
    """Horizontal field of view; fx = fy = (W/2) / tan(hfov/2)."""
    max_range_m: float = 10.0
    """Depth is clipped to this range; rays that hit nothing read this value."""
    sampling: str = "footprint"
    """``point``: one ray through each pixel centre. ``footprint``: conservative, a cylinder that overlaps the
    pixel's horizontal footprint at all is drawn into it (keeps centimetre poles visible at low resolution)."""
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    """Depth noise model (off by default)."""

    def __post_init__(self) -> None:
        _check(2 <= self.width_px <= MAX_IMAGE_SIDE_PX, "width_px",
               f"must be in [2, {MAX_IMAGE_SIDE_PX}], got {self.width_px}")
        _check(2 <= self.height_px <= MAX_IMAGE_SIDE_PX, "height_px",
               f"must be in [2, {MAX_IMAGE_SIDE_PX}], got {self.height_px}")
        _check(0.0 < self.hfov_deg < 179.0, "hfov_deg", f"must be in (0, 179), got {self.hfov_deg}")
        _check(self.max_range_m > 0, "max_range_m", "must be positive")
        _check(self.sampling in SAMPLING_MODES, "sampling", f"must be one of {SAMPLING_MODES}, got {self.sampling!r}")

    @property
    def focal_px(self) -> float:
        """fx = fy in pixels."""
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view implied by the square-pixel pinhole model."""
        return math.degrees(2.0 * math.atan((self.height_px / 2.0) / self.focal_px))


CAMERA_PROFILES: Mapping[str, CameraConfig] = types.MappingProxyType({
    # The paper's camera: 256 x 256, 70 degrees, one ray per pixel centre.
    "paper": CameraConfig(profile="paper", width_px=256, height_px=256, sampling="point"),
    # CPU training: 64 x 64 keeps the VAE encoder near 16 k images/s on 2 cores; footprint sampling keeps
    # 1-2 cm poles visible although a pixel spans 1.9 cm at 1 m.
    "cpu": CameraConfig(profile="cpu", width_px=64, height_px=64, sampling="footprint"),
})


def camera_profile(name: str) -> CameraConfig:
    """Return the camera profile called ``name`` or raise :class:`ConfigError`."""
    if name not in CAMERA_PROFILES:
        raise ConfigError(f"camera.profile: unknown profile {name!r}; known: {', '.join(CAMERA_PROFILES)}")
    return CAMERA_PROFILES[name]


# ----------------------------------------------------------------------------------------------------------------------
# Vehicle
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class AirframeConfig:
    """The physical vehicle (250 mm class quadrotor of the paper's real-world tests)."""

    body_radius_m: float = 0.15
    """Radius of the collision sphere around the body centre."""
    mass_kg: float = 0.72
    """Mass, used only for thrust setpoints in deployment."""
    motor_time_constant_s: float = 0.05
    """Motor time constant of the real vehicle (deployment MPC)."""
    max_jerk_mps3: float = 20.0
    """Jerk limit used when shaping commands for the real vehicle."""

    def __post_init__(self) -> None:
        _check(self.body_radius_m > 0, "body_radius_m", f"must be positive, got {self.body_radius_m}")
        _check(self.mass_kg > 0, "mass_kg", "must be positive")
        _check(self.motor_time_constant_s >= 0, "motor_time_constant_s", "must be >= 0")
        _check(self.max_jerk_mps3 > 0, "max_jerk_mps3", "must be positive")


@dataclass(frozen=True, kw_only=True)
class DynamicsConfig:
    """Point-mass quadrotor: yaw-frame acceleration commands through a first-order lag."""

    control_hz: float = 10.0
    """Policy / command rate (paper: 10 Hz)."""
    substeps: int = 10
    """Physics substeps per control step (10 at 10 Hz = 100 Hz integration and collision checks)."""
    accel_limit_mps2: tuple[float, float, float] = (4.0, 4.0, 1.0)
    """Action 1.0 maps to these accelerations along yaw-frame x (forward), y (left), z (up)."""
    yaw_rate_limit_radps: float = 0.6
    """Action 1.0 maps to this yaw rate."""
    lag_time_constant_range_s: tuple[float, float] = (0.1, 0.1)
    """First-order lag between commanded and actual acceleration; drawn uniformly per episode from this range
    (equal ends: no randomisation)."""
    gravity_mps2: float = 9.81
    """Gravity, used to tilt the body (and camera) along the thrust direction a + g."""
    max_speed_mps: float = 50.0
    """A speed above this is treated as a diverged state and ends the episode."""

    def __post_init__(self) -> None:
        _check(self.control_hz > 0, "control_hz", "must be positive")
        _check(self.substeps >= 1, "substeps", "must be >= 1")
        _check(self.control_hz * self.substeps >= 100.0, "substeps",
               f"physics must run at >= 100 Hz, got {self.control_hz * self.substeps:g} Hz")
        _check(all(a > 0 for a in self.accel_limit_mps2), "accel_limit_mps2", "must be positive")
        _check(self.yaw_rate_limit_radps > 0, "yaw_rate_limit_radps", "must be positive")
        lo, hi = self.lag_time_constant_range_s
        _check(0 < lo <= hi, "lag_time_constant_range_s", f"need 0 < low <= high, got {(lo, hi)}")
        _check(self.gravity_mps2 > 0, "gravity_mps2", "must be positive")

    @property
    def dt_s(self) -> float:
        """Control period."""
        return 1.0 / self.control_hz

    @property
    def substep_dt_s(self) -> float:
        """Physics substep."""
        return 1.0 / (self.control_hz * self.substeps)


# ----------------------------------------------------------------------------------------------------------------------
# Task
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RewardConfig:
    """The paper's reward (Section 4.2, Table 1): terminal constants and the dense progress terms."""

    r_arrive: float = 0.0
    """Reward on goal arrival (no explicit bonus)."""
    r_collision: float = -10.0
    """Reward on collision."""
    r_exceed: float = -10.0
    """Reward on leaving the flight region."""
    lambda_d: float = -0.01
    """Weight of log horizontal distance."""
    lambda_z: float = -0.002
    """Weight of the absolute vertical distance."""
    lambda_v: float = -0.001
    """Weight of max(0, v_hor - v_max) * v_hor."""
    lambda_dir: float = -0.003
    """Weight of the L1 gap between goal direction and velocity direction."""
    lambda_ang: float = -0.005
    """Weight of the body angular speed."""
    lambda_lat: float = -0.0005
    """Weight of lateral and backward body-frame speed."""
    v_max_mps: float = 3.0
    """Horizontal speed limit of the speed term."""
    min_log_distance_m: float = 0.05
    """log d_hor is evaluated at max(d_hor, this) so the reward stays finite at the goal."""

    def __post_init__(self) -> None:
        _check(self.v_max_mps > 0, "v_max_mps", "must be positive")
        _check(self.min_log_distance_m > 0, "min_log_distance_m", "must be positive")


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    """Episode limits."""

    arrive_radius_m: float = 0.4
    """Arrival: 3-D distance to the goal below this (d_min)."""
    max_episode_s: float = 100.0
    """Time limit (truncation, not termination); the release caps episodes at 100 s."""

    def __post_init__(self) -> None:
        _check(self.arrive_radius_m > 0, "arrive_radius_m", "must be positive")
        _check(self.max_episode_s > 0, "max_episode_s", "must be positive")


# ----------------------------------------------------------------------------------------------------------------------
# Representation (paper Section 3)
# ----------------------------------------------------------------------------------------------------------------------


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
        _check(self.d_uav_m > 0, "d_uav_m", f"must be positive, got {self.d_uav_m}")
        _check(0 <= self.canny_low <= self.canny_high <= 255, "canny_low", "need 0 <= low <= high <= 255")
        _check(self.min_jump_ratio >= 0, "min_jump_ratio", "must be >= 0")
        _check(self.snap_radius_px >= 0, "snap_radius_px", "must be >= 0")


@dataclass(frozen=True, kw_only=True)
class VAEConfig:
    """VAE: six convolutions + two linear heads (mu, log-variance), six transposed convolutions + sigmoid."""

    latent_dim: int = 64
    """n_z."""
    lambda_kl: float = 1.0
    """Weight of the KL term; the reconstruction term is the per-image summed squared error (release: summed
    MSE with KL weight 1), so the two stay on the release's scale."""
    learning_rate: float = 1e-3
    """Adam learning rate (halved on plateau)."""
    batch_size: int = 64
    """Images per batch."""
    max_epochs: int = 40
    """Upper bound on epochs; training normally ends by early stopping on the held-out loss (``patience``) or
    at ``time_budget_s``."""
    time_budget_s: float = 720.0
    """Wall-clock budget: no new epoch starts after this (about 60 s an epoch for 60 k frames at 64 x 64 on
    one core). The metrics record which of patience, budget or ``max_epochs`` ended the fit."""
    patience: int = 3
    """Epochs without held-out improvement before stopping."""
    val_fraction: float = 0.1
    """Held-out fraction (split by episode)."""

    def __post_init__(self) -> None:
        _check(self.latent_dim >= 1, "latent_dim", "must be >= 1")
        _check(self.lambda_kl >= 0, "lambda_kl", "must be >= 0")
        _check(self.learning_rate > 0, "learning_rate", "must be positive")
        _check(1 <= self.batch_size <= MAX_ENVS, "batch_size", f"must be in [1, {MAX_ENVS}], got {self.batch_size}")
        _check(self.max_epochs >= 1, "max_epochs", "must be >= 1")
        _check(self.time_budget_s > 0, "time_budget_s", "must be positive")
        _check(self.patience >= 1, "patience", "must be >= 1")
        _check(0.0 < self.val_fraction < 1.0, "val_fraction", "must be in (0, 1)")


@dataclass(frozen=True, kw_only=True)
class MemoryConfig:
    """LSTM memory over VAE means, trained to reconstruct the frames at t - T and t."""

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
    learning_rate: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 32
    """Sequences per batch."""
    max_epochs: int = 40
    """Upper bound on epochs (about 80 s each for the default dataset on one core); see ``time_budget_s``."""
    time_budget_s: float = 720.0
    """Wall-clock budget: no new epoch starts after this."""
    patience: int = 3
    """Epochs without held-out improvement before stopping."""

    def __post_init__(self) -> None:
        _check(self.hidden_dim >= 1, "hidden_dim", "must be >= 1")
        _check(self.horizon_steps >= 1, "horizon_steps", "must be >= 1")
        _check(self.sequence_length > self.horizon_steps, "sequence_length", "must exceed horizon_steps")
        _check(self.learning_rate > 0, "learning_rate", "must be positive")
        _check(1 <= self.batch_size <= MAX_ENVS, "batch_size", f"must be in [1, {MAX_ENVS}], got {self.batch_size}")
        _check(self.max_epochs >= 1, "max_epochs", "must be >= 1")
        _check(self.time_budget_s > 0, "time_budget_s", "must be positive")
        _check(self.patience >= 1, "patience", "must be >= 1")


@dataclass(frozen=True, kw_only=True)
class RepresentConfig:
    """Everything the representation stage needs."""

    ca: CollisionAwareConfig = field(default_factory=CollisionAwareConfig)
    """CA preprocessing."""
    vae: VAEConfig = field(default_factory=VAEConfig)
    """VAE."""
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    """LSTM memory."""


@dataclass(frozen=True, kw_only=True)
class DeployConfig:
    """Deployment: setpoint shaping limits and the nodes' timing."""

    max_speed_mps: float = 4.0
    """Speed limit (each axis) of the shaped setpoints."""
    max_jerk_mps3: float = 40.0
    """Jerk limit (each axis) of the shaped setpoints: a 4 m/s^2 step in 0.1 s, as fast as the training
    dynamics' 0.1 s acceleration lag."""
    max_yaw_accel_radps2: float = 12.0
    """Yaw acceleration limit of the shaped setpoints: the full 0.6 rad/s yaw rate in 0.05 s. The policy was
    trained with yaw-rate commands that act at once; 2 rad/s^2 and 10 rad/s^3 dropped HIL success on 20
    nominal layouts from 0.95 to 0.75 (synchronous test of the deployed chain)."""
    max_yaw_jerk_radps3: float = 500.0
    """Yaw jerk limit of the shaped setpoints."""
    setpoint_hz: float = 100.0
    """Shaper output and vehicle (HIL) rate."""
    command_timeout_s: float = 0.3
    """Shaper watchdog: no valid command for this long -> failsafe (brake, hold)."""
    stale_depth_s: float = 0.3
    """Policy node: newest depth older than this -> stop commanding."""
    stale_odom_s: float = 0.2
    """Policy node: newest odometry older than this -> stop commanding."""

    def __post_init__(self) -> None:
        for k in ("max_speed_mps", "max_jerk_mps3", "max_yaw_accel_radps2", "max_yaw_jerk_radps3", "setpoint_hz",
                  "command_timeout_s", "stale_depth_s", "stale_odom_s"):
            _check(getattr(self, k) > 0, k, "must be positive")


@dataclass(frozen=True, kw_only=True)
class Config:
    """Everything one simulation run needs."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Scene family."""
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    """Garage geometry."""
    camera: CameraConfig = field(default_factory=lambda: CAMERA_PROFILES["cpu"])
    """Depth camera."""
    airframe: AirframeConfig = field(default_factory=AirframeConfig)
    """Vehicle."""
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    """Point-mass dynamics."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward terms."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    """Episode limits."""
    represent: RepresentConfig = field(default_factory=RepresentConfig)
    """CA preprocessing, VAE and LSTM."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """PPO and the training pipeline's stages (``train/settings.py``)."""
    deploy: DeployConfig = field(default_factory=DeployConfig)
    """Deployment nodes."""
    num_envs: int = 512
    """Parallel environments."""
    seed: int = 0
    """Master seed: scene pool, episode randomisation and noise derive from it."""

    def __post_init__(self) -> None:
        _check(1 <= self.num_envs <= MAX_ENVS, "num_envs", f"must be in [1, {MAX_ENVS}], got {self.num_envs}")
        pixels = self.num_envs * self.camera.width_px * self.camera.height_px
        _check(pixels <= MAX_BATCH_PIXELS, "num_envs",
               f"{self.num_envs} environments x {self.camera.width_px} x {self.camera.height_px} px is "
               f"{pixels:,} depth pixels a step, above the {MAX_BATCH_PIXELS:,} limit ({MAX_BATCH_PIXELS * 4 >> 30} GiB "
               "of float32); use fewer environments or a smaller image")
        _check(self.seed >= 0, "seed", "must be >= 0")

    @property
    def max_episode_steps(self) -> int:
        """Time limit in control steps."""
        return int(round(self.episode.max_episode_s * self.dynamics.control_hz))

    def with_profile(self, name: str) -> Config:
        """This configuration with the camera replaced by the named profile."""
        return dataclasses.replace(self, camera=camera_profile(name))

