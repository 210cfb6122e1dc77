"""rsl-rl 5.x ``VecEnv`` adapter around :class:`~cmrl_ti.sim.world.World` and the navigation task.

Observations are a ``TensorDict`` with groups ``policy`` and ``critic`` (both ``[s_t, features]``); use
``obs_groups = {"actor": ["policy"], "critic": ["critic"]}`` in the runner configuration. The environment
resets finished episodes inside :meth:`CmrlVecEnv.step` (rsl-rl never calls reset); ``extras["time_outs"]``
marks truncations so PPO bootstraps them, and ``extras["log"]`` carries per-finished-episode outcomes that
rsl-rl averages over an iteration (``Episode/<outcome>_rate`` for each of :data:`cmrl_ti.task.rollout.OUTCOMES`,
and the mean speed).

Depth features come from a pluggable extractor: ``features(depth_m, reset, state) -> (N, F)``, called once per step
with the rendered depth and the mask of environments whose episode just restarted (so recurrent encoders can
zero their state). :class:`NoFeatures` (state only) and :class:`FlatDepthFeatures` (normalised depth pixels)
are provided here; the VAE / LSTM encoders plug into the same slot.
"""

from __future__ import annotations

from typing import Protocol

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from ..config import Config
from ..config.io import to_dict
from ..sim import dynamics
from ..sim.scene_batch import SceneBatch
from ..sim.world import World
from . import navigation, rollout


class FeatureExtractor(Protocol):
    """Depth -> features, with per-environment state reset on episode start."""

    feature_dim: int
    """F, the number of features per environment."""

    def __call__(self, depth_m: torch.Tensor, reset: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Features for ``depth_m`` of shape (N, H, W); ``reset`` (N,) bool; ``state`` (N, 14) ``s_t`` of the same
        step (an encoder whose memory reads the ego-motion needs it). Returns shape (N, F).
        """
        ...


class NoFeatures:
    """No depth features: the observation is the 14-value state alone."""

    feature_dim = 0

    def __call__(self, depth_m: torch.Tensor, reset: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 0) features."""
        return depth_m.new_zeros((depth_m.shape[0], 0))


class FlatDepthFeatures:
    """The depth image itself, divided by the max range and flattened: F = H * W."""

    def __init__(self, height_px: int, width_px: int, max_range_m: float) -> None:
        self.feature_dim = height_px * width_px
        self.max_range_m = max_range_m

    def __call__(self, depth_m: torch.Tensor, reset: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """(N, H * W) features in [0, 1] for in-range depth."""
        return depth_m.reshape(depth_m.shape[0], -1) / self.max_range_m


class MemorySwap:
    """Training-time corruption of a memory encoder's LSTM features: in every call, each environment's
    ``memory_columns`` are, with probability ``p``, those of another environment of the batch, drawn at random,
    and with probability ``hold``, the batch's mean of those columns (the current-frame columns, e.g. ``mu_t``,
    stay its own). Swapped rows are plausible memories that disagree with the current frame, as where the LSTM
    misreads a scene; held rows carry no memory at all, as if the actor had none. Draws come from the global torch
    generator, which the PPO checkpoint saves, so a resumed run draws on (``hold = 0`` draws exactly as before
    it existed). Evaluation never uses it.

    With ``gain_range = (lo, hi)``, each episode also hears its memory at a gain drawn uniformly from that
    range when it starts, around the batch's mean, ``z~ -> mean + g (z~ - mean)``: the attenuation that the
    calibrate stage applies to the exported actor (:func:`~cmrl_ti.train.calibrate.scale_memory_input`), here
    met in training so that a calibrated gain is one the actor has flown with. The gains live with the object (a
    resumed run draws fresh ones for the episodes under way).

    Args:
        features: The encoder; needs ``memory_columns`` (``None``: nothing is changed).
        p: Swap probability per environment and step.
        hold: Probability per environment and step of the held (mean) memory; ``p + hold`` in [0, 1).
        gain_range: ``(lo, hi)`` with ``0 <= lo <= hi <= 1``, the per-episode memory gain; ``None``: gain 1.
    """

    def __init__(self, features, p: float, hold: float = 0.0,
                 gain_range: tuple[float, float] | None = None) -> None:
        if not (0.0 <= p and 0.0 <= hold and p + hold < 1.0):
            raise ValueError(f"memory swap and hold probabilities must be >= 0 with a sum in [0, 1), got {p}, {hold}")
        if gain_range is not None and not (len(gain_range) == 2 and 0.0 <= gain_range[0] <= gain_range[1] <= 1.0):
            raise ValueError(f"memory gain range must be [low, high] with 0 <= low <= high <= 1, got {gain_range}")
        self.features, self.p, self.hold = features, float(p), float(hold)
        self.gain_range = None if gain_range is None else (float(gain_range[0]), float(gain_range[1]))
        self.gain: torch.Tensor | None = None
        """(N,) memory gain of each environment's current episode (with ``gain_range``)."""
        self.feature_dim = features.feature_dim
        self.columns = getattr(features, "memory_columns", None)

    def _gains(self, reset: torch.Tensor, n: int, device: torch.device) -> torch.Tensor:
        """(N,) gains, redrawn for the environments whose episode starts (``reset``) and on first use."""
        lo, hi = self.gain_range
        if self.gain is None or len(self.gain) != n:
            self.gain = torch.empty(n, device=device)
            fresh = torch.ones(n, dtype=torch.bool, device=device)
        else:
            fresh = reset.to(device=device, dtype=torch.bool).reshape(n)
        k = int(fresh.sum())
        if k:
            self.gain[fresh] = lo + (hi - lo) * torch.rand(k, device=device)
        return self.gain

    def __call__(self, depth_m: torch.Tensor, reset: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """The encoder's (N, F) features, memory columns swapped in about ``p * N`` rows, held in ``hold * N``,
        then heard at each episode's gain (with ``gain_range``).
        """
        feats = self.features(depth_m, reset, state)
        n = feats.shape[0]
        if self.columns is None or n < 2:
            return feats
        feats = self._swap(feats)
        if self.gain_range is None:
            return feats
        gain = self._gains(reset, n, feats.device)
        memory = feats[:, self.columns]
        mean = memory.mean(dim=0)
        feats = feats.clone()
        feats[:, self.columns] = mean + gain[:, None] * (memory - mean)
        return feats

    def _swap(self, feats: torch.Tensor) -> torch.Tensor:
        """Swapped and held memory rows (``p``, ``hold``); the draws of the setting before gains existed."""
        n = feats.shape[0]
        if self.p + self.hold == 0.0:
            return feats
        draw = torch.rand(n, device=feats.device)
        rows = (draw < self.p).nonzero().flatten()
        held = ((draw >= self.p) & (draw < self.p + self.hold)).nonzero().flatten()
        if len(rows) == 0 and len(held) == 0:
            return feats
        memory = feats[:, self.columns]
        feats = feats.clone()
        if len(rows):
            donors = (rows + torch.randint(1, n, (len(rows),), device=feats.device)) % n  # never the row itself
            feats[rows, self.columns] = memory[donors]
        if len(held):
            feats[held, self.columns] = memory.mean(dim=0)
        return feats


def assemble_observation(state: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """``[s_t, features]`` with non-finite values zeroed: the policy input everywhere (training, evaluation,
    deployment). Shapes: (N, 14), (N, F) -> (N, 14 + F).
    """
    return torch.nan_to_num(torch.cat([state, features], dim=-1), nan=0.0, posinf=0.0, neginf=0.0)


class CmrlVecEnv(VecEnv):
    """N navigation environments for rsl-rl.

    Args:
        cfg: Configuration.
        scenes: Scene pool.
        device: Torch device (the runtime's).
        features: Depth feature extractor (default :class:`NoFeatures`).
        num_envs: Override of ``cfg.num_envs``.
    """

    def __init__(self, cfg: Config, scenes: SceneBatch, *, device: torch.device | str = "cpu",
                 features: FeatureExtractor | None = None, num_envs: int | None = None) -> None:
        self.world = World(cfg, scenes, num_envs=num_envs, device=device)
        self.sim_cfg = cfg
        self.cfg = to_dict(cfg)
        self.num_envs = self.world.num_envs
        self.num_actions = 4
        self.max_episode_length = cfg.max_episode_steps
        self.device = torch.device(device)
        self.features: FeatureExtractor = features or NoFeatures()
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self.outcome_counts = {k: 0 for k in rollout.OUTCOMES}
        """Episodes finished since construction, by outcome."""
        self.world.reset()
        self._obs = self._observe(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))

    # ------------------------------------------------------------------------------------------------------------------
    def _observe(self, reset: torch.Tensor) -> TensorDict:
        depth = self.world.render()
        state = navigation.observation(self.world, self.sim_cfg.reward)
        feats = self.features(depth, reset, state)
        obs = assemble_observation(state, feats)
        return TensorDict({"policy": obs, "critic": obs}, batch_size=[self.num_envs], device=self.device)

    def get_observations(self) -> TensorDict:
        """Observations of the current state (groups ``policy`` and ``critic``, each (N, 14 + F))."""
        return self._obs

    @property
    def depth_m(self) -> torch.Tensor:
        """The depth rendered for the current observations. Shape: (N, H, W), metres."""
        return self.world.renderer.depth_m

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """Apply actions ``(N, 4)`` in [-1, 1], reset finished episodes, and return ``obs, rewards, dones, extras``."""
        event = self.world.step(actions)
        self.episode_length_buf += 1
        rewards = navigation.compute_reward(self.world, event, self.sim_cfg.reward)
        terminated = event != dynamics.EVENT_NONE
        truncated = (self.episode_length_buf >= self.max_episode_length) & ~terminated
        dones = terminated | truncated
        # A diverged state is flagged as a time-out too: PPO bootstraps it from the value estimate instead of
        # learning a terminal from a state the simulator could not integrate.
        diverged = event == dynamics.EVENT_DIVERGED
        extras: dict = {"time_outs": (truncated | diverged).to(torch.float32), "log": {}}
        done_ids = dones.nonzero(as_tuple=False).squeeze(-1)
        if done_ids.numel() > 0:
            extras["log"] = self._episode_log(rollout.classify(event[done_ids], truncated[done_ids]), done_ids)
            self.world.reset(done_ids)
            self.episode_length_buf[done_ids] = 0
        self._obs = self._observe(dones)
        return self._obs, rewards, dones.to(torch.long), extras

    def _episode_log(self, code: torch.Tensor, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-episode outcome indicators and speeds of the finished episodes ``ids`` (outcome codes ``code``)."""
        outcome = {name: code == i for i, name in enumerate(rollout.OUTCOMES)}
        for k, v in outcome.items():
            self.outcome_counts[k] += int(v.sum())
        duration_s = self.episode_length_buf[ids].to(torch.float32) * self.sim_cfg.dynamics.dt_s
        speed = self.world.path_m[ids] / duration_s.clamp_min(1e-6)
        log = {f"Episode/{k}_rate": v.to(torch.float32) for k, v in outcome.items()}
        log["Episode/mean_speed_mps"] = speed
        return log

    def close(self) -> None:
        """Nothing to release (kept for API symmetry)."""

