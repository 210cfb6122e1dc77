"""Simulation sections: scene presets and families, garage geometry, camera, airframe, dynamics, reward, episode.

Units are in the names (``_m``, ``_s``, ``_mps2``, ``_radps``, ``_deg``); frames follow the world frame
of the garage: x across the room, y along it (start near y = 0, goal near y = 30), z up.
"""

from __future__ import annotations

import math
import types
from collections.abc import Mapping
from dataclasses import dataclass, field

from .base import MAX_IMAGE_SIDE_PX, ConfigError, check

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
        check(low > 0.0, "diameter_range_m", f"diameters must be positive, got {self.diameter_range_m}")
        check(low <= high, "diameter_range_m", f"range is upside down: {self.diameter_range_m}")
        check(len(self.density_radii_m) > 0, "density_radii_m", "needs at least one radius")
        check(all(r > 0 for r in self.density_radii_m), "density_radii_m", "radii must be positive")
        check(list(self.density_radii_m) == sorted(self.density_radii_m), "density_radii_m",
               "must be listed from dense (small radius) to sparse (large radius)")
        check(self.default_radius_m > 0, "default_radius_m", "must be positive")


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
            check(all(a <= b for a, b in zip(lo, hi)), f"{name}_min_m",
                   f"lower corner {lo} is not below upper corner {hi}")
        check(self.min_altitude_m >= 0, "min_altitude_m", "must be >= 0")
        check(self.endpoint_clearance_m >= 0, "endpoint_clearance_m", "must be >= 0")
        check(self.min_gap_m > 0, "min_gap_m", "must be positive")
        check(self.path_grid_m > 0, "path_grid_m", "must be positive")


@dataclass(frozen=True, kw_only=True)
class StallStartConfig:
    """Episodes that start stalled: at rest in front of a cylinder, with the goal on the line behind it.

    A share of the random-endpoint episodes (``scene.randomize_endpoints``) keeps its drawn goal but starts
    ``standoff_range_m`` from the surface of a cylinder whose surface is ``goal_range_m`` from that goal, on
    the far side of it, facing it (and the goal). The start keeps the lower standoff from every cylinder and
    one metre from the walls; an episode with no such cylinder among its candidates keeps its ordinary start.
    Evaluation flights give their endpoints and never stall. Fraction 0 (the default) changes nothing;
    ``train.final_stall_start`` sets it for the final stage (E45 in ``docs/experiments.md``).
    """

    fraction: float = 0.0
    """Share of the random-endpoint episodes that start stalled."""
    standoff_range_m: tuple[float, float] = (1.0, 2.5)
    """Distance from the start to the chosen cylinder's surface, uniform in this range."""
    goal_range_m: tuple[float, float] = (2.5, 8.0)
    """Allowed distance from the goal to the chosen cylinder's surface."""

    def __post_init__(self) -> None:
        check(0 <= self.fraction <= 1, "fraction", f"must be in [0, 1], got {self.fraction}")
        for name in ("standoff_range_m", "goal_range_m"):
            lo, hi = getattr(self, name)
            check(0 < lo <= hi, name, f"need 0 < low <= high, got {getattr(self, name)}")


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
    stall_start: StallStartConfig = field(default_factory=StallStartConfig)
    """Episodes that start at rest in front of a cylinder with the goal behind it (off by default)."""

    def __post_init__(self) -> None:
        check(self.preset in SCENE_PRESETS, "preset",
               f"unknown preset {self.preset!r}; known: {', '.join(SCENE_PRESETS)}")
        check(self.radius_m is None or self.radius_m > 0, "radius_m", f"must be positive, got {self.radius_m}")
        if self.radius_range_m is not None:
            check(len(self.radius_range_m) == 2, "radius_range_m", f"needs [low, high], got {self.radius_range_m}")
            lo, hi = self.radius_range_m
            check(0 < lo <= hi, "radius_range_m", f"need 0 < low <= high, got {self.radius_range_m}")
        check(1 <= self.pool_size <= 100_000, "pool_size", f"must be in [1, 100000], got {self.pool_size}")
        check(1 <= self.max_attempts <= 10_000, "max_attempts", f"must be in [1, 10000], got {self.max_attempts}")

    @property
    def resolved_radius_m(self) -> float:
        """The Poisson radius actually used."""
        return self.radius_m if self.radius_m is not None else scene_preset(self.preset).default_radius_m


@dataclass(frozen=True, kw_only=True)
class PoleRowConfig:
    """Rows of nominal poles in a training pool: each row is one wide obstacle with nominal-size parts.

    A fraction of a layout's cylinders is replaced, each by a straight row of poles centred on it, in a random
    direction, with one diameter per row from the preset's range and surface gaps narrower than the drone.
    The row keeps ``arena.min_gap_m`` to every other cylinder: only its longest run of consecutive poles that
    are clear of everything else (and inside the obstacle area) stays, and a run shorter than ``min_poles``
    leaves the single cylinder. Fraction 0 (this class's default) changes nothing; ``train.final_rows``
    defaults to fraction 0.3 in half the scenes.
    """

    fraction: float = 0.0
    """Share of a layout's cylinders that become rows."""
    scene_share: float = 1.0
    """Share of the pool's scenes that get rows at all (the others stay plain layouts, which keeps easy
    scenes in the pool; E11 in ``docs/experiments.md``)."""
    length_range_m: tuple[float, float] = (1.0, 5.0)
    """Each row's drawn length (end centre to end centre plus one diameter) is uniform in this range."""
    gap_range_m: tuple[float, float] = (0.05, 0.2)
    """Free gap between neighbouring poles of a row, uniform per row (below the drone's width)."""
    min_poles: int = 3
    """Shortest row kept."""
    goal_fraction: float = 0.0
    """Share of the cylinders near the goal area (centre within ``goal_margin_m`` of it) that become rows,
    where it exceeds ``fraction``: wide obstacles next to the goals, a nominal-size stand-in for the goals
    tucked between large cylinders where extra-large flights hover (E35a in ``docs/experiments.md``). 0 (the
    default) leaves the layouts as ``fraction`` alone makes them."""
    goal_margin_m: float = 3.0
    """How far outside the arena's goal area (in x and y) a cylinder's centre counts as near it."""

    @property
    def active(self) -> bool:
        """Whether any cylinder can become a row."""
        return self.fraction > 0 or self.goal_fraction > 0

    def __post_init__(self) -> None:
        check(0 <= self.fraction <= 1, "fraction", f"must be in [0, 1], got {self.fraction}")
        check(0 <= self.goal_fraction <= 1, "goal_fraction", f"must be in [0, 1], got {self.goal_fraction}")
        check(self.goal_margin_m >= 0, "goal_margin_m", f"must be >= 0, got {self.goal_margin_m}")
        check(0 <= self.scene_share <= 1, "scene_share", f"must be in [0, 1], got {self.scene_share}")
        for name in ("length_range_m", "gap_range_m"):
            lo, hi = getattr(self, name)
            check(0 < lo <= hi, name, f"need 0 < low <= high, got {getattr(self, name)}")
        check(self.min_poles >= 2, "min_poles", f"must be >= 2, got {self.min_poles}")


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
        check(self.sigma_base_m >= 0, "sigma_base_m", "must be >= 0")
        check(self.sigma_quadratic_per_m >= 0, "sigma_quadratic_per_m", "must be >= 0")
        check(0.0 <= self.dropout_prob <= 1.0, "dropout_prob", "must be in [0, 1]")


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
        check(2 <= self.width_px <= MAX_IMAGE_SIDE_PX, "width_px",
               f"must be in [2, {MAX_IMAGE_SIDE_PX}], got {self.width_px}")
        check(2 <= self.height_px <= MAX_IMAGE_SIDE_PX, "height_px",
               f"must be in [2, {MAX_IMAGE_SIDE_PX}], got {self.height_px}")
        check(0.0 < self.hfov_deg < 179.0, "hfov_deg", f"must be in (0, 179), got {self.hfov_deg}")
        check(self.max_range_m > 0, "max_range_m", "must be positive")
        check(self.sampling in SAMPLING_MODES, "sampling", f"must be one of {SAMPLING_MODES}, got {self.sampling!r}")

    @property
    def focal_px(self) -> float:
        """Fx = fy in pixels."""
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
        check(self.body_radius_m > 0, "body_radius_m", f"must be positive, got {self.body_radius_m}")
        check(self.mass_kg > 0, "mass_kg", "must be positive")
        check(self.motor_time_constant_s >= 0, "motor_time_constant_s", "must be >= 0")
        check(self.max_jerk_mps3 > 0, "max_jerk_mps3", "must be positive")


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
        check(self.control_hz > 0, "control_hz", "must be positive")
        check(self.substeps >= 1, "substeps", "must be >= 1")
        check(self.control_hz * self.substeps >= 100.0, "substeps",
               f"physics must run at >= 100 Hz, got {self.control_hz * self.substeps:g} Hz")
        check(all(a > 0 for a in self.accel_limit_mps2), "accel_limit_mps2", "must be positive")
        check(self.yaw_rate_limit_radps > 0, "yaw_rate_limit_radps", "must be positive")
        lo, hi = self.lag_time_constant_range_s
        check(0 < lo <= hi, "lag_time_constant_range_s", f"need 0 < low <= high, got {(lo, hi)}")
        check(self.gravity_mps2 > 0, "gravity_mps2", "must be positive")

    @property
    def dt_s(self) -> float:
        """Control period."""
        return 1.0 / self.control_hz

    @property
    def substep_dt_s(self) -> float:
        """Physics substep."""
        return 1.0 / (self.control_hz * self.substeps)

    @property
    def action_scale(self) -> tuple[float, float, float, float]:
        """What a normalised action of 1.0 means: (a_x, a_y, a_z) m/s^2 in the yaw frame, then yaw rate rad/s."""
        ax, ay, az = self.accel_limit_mps2
        return (float(ax), float(ay), float(az), float(self.yaw_rate_limit_radps))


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
    distance_floor_m: float | None = None
    """Departure from Table 1 when set (None = off, the paper): the reward's distance term is evaluated at
    ``max(d_hor, this)`` instead of ``max(d_hor, min_log_distance_m)``; the observation's ``log d_hor`` is not
    changed. With ``lambda_d < 0``, Table 1's term is positive within 1 m of the goal (+0.007 per step at 0.5 m,
    +0.03 at the 5 cm floor) and arrival pays 0 and ends the episode, so hovering just outside the 0.4 m arrival
    sphere is worth more than arriving. A floor of 1 m makes the term <= 0 everywhere and changes nothing
    farther out (E53 in ``docs/experiments.md``)."""
    approach_decel_mps2: float = 0.0
    """Departure from Table 1 when positive (0 = off, the paper): a braking envelope towards the goal. The extra
    term ``lambda_approach max(0, v_hor - v_cap) v_hor`` with ``v_cap = approach_speed_mps + sqrt(2 a d_hor)``
    asks for a horizontal speed that could stop near the goal at this deceleration ``a``."""
    approach_speed_mps: float = 1.0
    """Speed the braking envelope allows at the goal itself."""
    lambda_approach: float = -0.01
    """Weight of the braking-envelope term (used only when ``approach_decel_mps2 > 0``)."""

    def __post_init__(self) -> None:
        check(self.v_max_mps > 0, "v_max_mps", "must be positive")
        check(self.min_log_distance_m > 0, "min_log_distance_m", "must be positive")
        check(self.distance_floor_m is None or self.distance_floor_m > 0, "distance_floor_m",
              "must be positive (or null: off)")
        check(self.approach_decel_mps2 >= 0, "approach_decel_mps2", "must be >= 0 (0 = off)")
        check(self.approach_speed_mps >= 0, "approach_speed_mps", "must be >= 0")


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    """Episode limits."""

    arrive_radius_m: float = 0.4
    """Arrival: 3-D distance to the goal below this (d_min)."""
    max_episode_s: float = 100.0
    """Time limit (truncation, not termination); the release caps episodes at 100 s."""

    def __post_init__(self) -> None:
        check(self.arrive_radius_m > 0, "arrive_radius_m", "must be positive")
        check(self.max_episode_s > 0, "max_episode_s", "must be positive")
