"""Typed, frozen configuration: the one source of truth for every number the simulator uses.

Every section is a frozen keyword-only dataclass with a docstring under each field, validated in
``__post_init__``; invalid values raise :class:`ConfigError` naming the key. The sections live in
:mod:`.sim`, :mod:`.represent`, :mod:`.train` and :mod:`.deploy`; :class:`Config` joins them here. Conversion
to and from nested dicts and YAML, and command-line overrides, live in :mod:`.io`.

Units are in the names (``_m``, ``_s``, ``_mps2``, ``_radps``, ``_deg``); frames follow the world frame
of the garage: x across the room, y along it (start near y = 0, goal near y = 30), z up.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .base import MAX_BATCH_PIXELS, MAX_ENVS, MAX_IMAGE_SIDE_PX, ConfigError, FitConfig, check
from .deploy import DeployConfig
from .represent import CollisionAwareConfig, MemoryConfig, RepresentConfig, VAEConfig
from .sim import (
    CAMERA_PROFILES,
    SAMPLING_MODES,
    SCENE_PRESETS,
    TEST_PRESETS,
    AirframeConfig,
    ArenaConfig,
    CameraConfig,
    DepthNoiseConfig,
    DynamicsConfig,
    EpisodeConfig,
    PoleRowConfig,
    RewardConfig,
    SceneConfig,
    ScenePreset,
    StallStartConfig,
    camera_profile,
    scene_preset,
)
from .train import CalibrateConfig, CoverageConfig, PolicyStageConfig, PPOConfig, RefitConfig, TrainConfig

__all__ = ["CAMERA_PROFILES", "MAX_BATCH_PIXELS", "MAX_ENVS", "MAX_IMAGE_SIDE_PX", "SAMPLING_MODES", "SCENE_PRESETS",
           "TEST_PRESETS",
           "AirframeConfig", "ArenaConfig", "CalibrateConfig", "CameraConfig", "CollisionAwareConfig", "Config",
           "ConfigError", "CoverageConfig", "DeployConfig", "DepthNoiseConfig", "DynamicsConfig", "EpisodeConfig",
           "FitConfig", "MemoryConfig", "PPOConfig", "PoleRowConfig", "PolicyStageConfig", "RefitConfig",
           "RepresentConfig", "RewardConfig", "SceneConfig", "ScenePreset", "StallStartConfig", "TrainConfig",
           "VAEConfig", "camera_profile", "check", "scene_preset"]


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
    """PPO and the training pipeline's stages (:mod:`.train`)."""
    deploy: DeployConfig = field(default_factory=DeployConfig)
    """Deployment nodes."""
    num_envs: int = 512
    """Parallel environments."""
    seed: int = 0
    """Master seed: scene pool, episode randomisation and noise derive from it."""

    def __post_init__(self) -> None:
        check(1 <= self.num_envs <= MAX_ENVS, "num_envs", f"must be in [1, {MAX_ENVS}], got {self.num_envs}")
        pixels = self.num_envs * self.camera.width_px * self.camera.height_px
        check(pixels <= MAX_BATCH_PIXELS, "num_envs",
               f"{self.num_envs} environments x {self.camera.width_px} x {self.camera.height_px} px is "
              f"{pixels:,} depth pixels a step, above the {MAX_BATCH_PIXELS:,} limit "
              f"({MAX_BATCH_PIXELS * 4 >> 30} GiB of float32); use fewer environments or a smaller image")
        check(self.seed >= 0, "seed", "must be >= 0")

    @property
    def max_episode_steps(self) -> int:
        """Time limit in control steps."""
        return round(self.episode.max_episode_s * self.dynamics.control_hz)

    def final_stage(self) -> Config:
        """The configuration that training stages 4-5 fly (the final stage's pool and episodes, its periodic
        evaluation, the calibrate flights): ``train.final_endpoint_clearance_m``, when set, in place of
        ``arena.endpoint_clearance_m``, and ``train.final_stall_start`` as the share of stalled starts
        (``scene.stall_start.fraction``). Stages 1-3 and every test flight keep the arena's clearance and the
        scene's stall share.
        """
        cfg = self
        clearance = self.train.final_endpoint_clearance_m
        if clearance is not None and clearance != self.arena.endpoint_clearance_m:
            cfg = dataclasses.replace(cfg, arena=dataclasses.replace(cfg.arena, endpoint_clearance_m=clearance))
        stall = self.train.final_stall_start
        if stall is not None and stall != self.scene.stall_start.fraction:
            cfg = dataclasses.replace(cfg, scene=dataclasses.replace(
                cfg.scene, stall_start=dataclasses.replace(cfg.scene.stall_start, fraction=stall)))
        return cfg

    def with_profile(self, name: str) -> Config:
        """This configuration with the camera replaced by the named profile."""
        return dataclasses.replace(self, camera=camera_profile(name))
