"""Training hyperparameters: PPO (rsl-rl 5.x) and the pipeline's stages, in one place.

The authors' release (``shared/reference/official-code.md``) trains with 4 environments x 1000 steps per
iteration for 2000 iterations. This project trains hundreds of environments in parallel on a 2-core CPU, so
several values depart from the release; each departure is marked ``Release: ...`` in the field's docstring
with the reason. Every field can be overridden with ``--set train.ppo.NAME=VALUE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .base import check
from .sim import PoleRowConfig

MEMORY_FEATURES = ("hidden", "latent_past", "latent_now", "latent_both", "latent_past_scan")
"""What a memory encoder hands the actor (``train.memory_features``): ``hidden``, the LSTM state h_t (paper);
``latent_past``, ``[mu_t, z~_{t-T}]``, the current VAE mean and the LSTM head's prediction of the past latent;
``latent_now``, ``[mu_t, z~_t]``, the mean and the head's (memory-filtered) current latent; ``latent_both``,
``[mu_t, z~_{t-T}, z~_t]``; ``latent_past_scan``, ``[mu_t, z~_{t-T}, scan~_t]``, with the scan head's range scan
around the drone (needs a memory trained with ``represent.memory.scan_bins``)."""


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """PPO and the actor / critic networks."""

    actor_hidden_dims: tuple[int, ...] = (256, 256)
    """Actor MLP (release: 256-256)."""
    critic_hidden_dims: tuple[int, ...] = (512, 512)
    """Critic MLP (release: 512-512)."""
    activation: str = "relu"
    """Hidden activation (release: ReLU)."""
    init_std: float = math.exp(-0.5)
    """Initial action standard deviation (release: log-std -0.5)."""
    obs_normalization: bool = True
    """Running mean / std normalisation of the observations inside actor and critic. Release: none; the state
    mixes a log distance, metres, m/s and radians, and the LSTM features have their own scale."""
    num_steps_per_env: int = 24
    """Rollout length per iteration. Release: 1000 steps x 4 environments; here 24 steps x ``num_envs``
    (512 by default, 12,288 samples), the usual setting for massively parallel simulation."""
    num_learning_epochs: int = 5
    """Passes over each rollout. Release: 10; 5 halves the update cost on a CPU with the much larger batch."""
    num_mini_batches: int = 4
    """Minibatches per epoch (3,072 samples each at the defaults)."""
    clip_param: float = 0.2
    """PPO clip (release: 0.2)."""
    gamma: float = 0.99
    """Discount (release: 0.99)."""
    lam: float = 0.95
    """GAE lambda (release: 0.95)."""
    value_loss_coef: float = 1.0
    """Value loss weight (rsl-rl's default)."""
    entropy_coef: float = 0.005
    """Entropy bonus (rsl-rl's default is 0.01; the release's action noise is already small)."""
    learning_rate: float = 3e-4
    """Adam learning rate at the start. Release: 1e-4 with linear decay; with the KL-adaptive schedule below
    the rate follows the policy's step size instead."""
    schedule: str = "adaptive"
    """``adaptive`` (rate scaled to keep the KL near ``desired_kl``) or ``fixed``. Release: linear decay."""
    desired_kl: float = 0.01
    """Target KL of the adaptive schedule."""
    max_grad_norm: float = 0.5
    """Gradient clip (release: 0.5)."""

    def __post_init__(self) -> None:
        check(self.num_steps_per_env >= 1, "num_steps_per_env", "must be >= 1")
        check(self.num_learning_epochs >= 1, "num_learning_epochs", "must be >= 1")
        check(self.num_mini_batches >= 1, "num_mini_batches", "must be >= 1")
        check(self.init_std > 0, "init_std", "must be positive")
        check(self.learning_rate > 0, "learning_rate", "must be positive")
        check(self.schedule in ("adaptive", "fixed"), "schedule", f"must be adaptive or fixed, got {self.schedule!r}")
        check(all(d >= 1 for d in self.actor_hidden_dims + self.critic_hidden_dims), "actor_hidden_dims",
               "hidden sizes must be >= 1")

    def runner_cfg(self) -> dict:
        """The rsl-rl 5.x ``train_cfg`` dict (actor / critic / algorithm blocks, ``obs_groups``)."""
        return {
            "num_steps_per_env": self.num_steps_per_env,
            "save_interval": 10 ** 9,  # checkpoints are written by the trainer, atomically
            "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
            "logger": "tensorboard",
            "actor": {"class_name": "MLPModel", "hidden_dims": list(self.actor_hidden_dims),
                      "activation": self.activation, "obs_normalization": self.obs_normalization,
                      "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": self.init_std}},
            "critic": {"class_name": "MLPModel", "hidden_dims": list(self.critic_hidden_dims),
                       "activation": self.activation, "obs_normalization": self.obs_normalization},
            "algorithm": {"class_name": "PPO", "num_learning_epochs": self.num_learning_epochs,
                          "num_mini_batches": self.num_mini_batches, "clip_param": self.clip_param,
                          "gamma": self.gamma, "lam": self.lam, "value_loss_coef": self.value_loss_coef,
                          "entropy_coef": self.entropy_coef, "learning_rate": self.learning_rate,
                          "max_grad_norm": self.max_grad_norm, "schedule": self.schedule,
                          "desired_kl": self.desired_kl},
        }


@dataclass(frozen=True, kw_only=True)
class PolicyStageConfig:
    """One PPO stage (initial or final policy)."""

    max_iterations: int
    """Iterations to run (the stage may stop earlier, see ``stop_success``)."""
    stop_success: float | None = None
    """Stop once the periodic evaluation's mean success rate reaches this (None: run all iterations)."""
    eval_every: int = 25
    """Iterations between evaluations with the ``training`` protocol (paper Section 5.3: 6 x 20 flights)."""
    checkpoint_every: int = 10
    """Iterations between (atomic) checkpoints."""
    select: str = "last"
    """Which actor the stage hands on: ``last`` (the one at the end) or ``best`` (the evaluation with the
    highest mean success, ties to the later one; see ``train/ppo.py:select_best``)."""

    def __post_init__(self) -> None:
        check(self.select in ("last", "best"), "select", f"must be last or best, got {self.select!r}")
        check(self.max_iterations >= 1, "max_iterations", "must be >= 1")
        check(self.eval_every >= 1, "eval_every", "must be >= 1")
        check(self.checkpoint_every >= 1, "checkpoint_every", "must be >= 1")
        check(self.stop_success is None or 0 < self.stop_success <= 1, "stop_success", "must be in (0, 1]")


@dataclass(frozen=True, kw_only=True)
class CoverageConfig:
    """Stage 2's mix of episodes, so that the representation sees what the final policies will see: besides
    the initial policy's own flights, some with action noise (attitude variety), some with a random initial
    yaw offset (obstacles entering from the side) and some along a side wall (the garage walls are its large
    surfaces). Episode ``k``'s kind is fixed by :func:`cmrl_ti.represent.dataset.episode_kinds`. All
    fractions 0: the paper's stage 2 (the initial policy alone).
    """

    noisy_fraction: float = 0.3
    """Episodes flown with Gaussian action noise."""
    action_noise_std: float = 0.3
    """Standard deviation of that noise, in normalised action units (actions stay clipped to [-1, 1])."""
    yaw_fraction: float = 0.2
    """Episodes that start with a yaw offset from the goal direction."""
    yaw_offset_max_deg: float = 60.0
    """The offset is uniform in +-this."""
    wall_fraction: float = 0.2
    """Episodes whose start and goal lie next to the same side wall."""
    wall_band_m: tuple[float, float] = (7.5, 9.3)
    """|x| range of those starts and goals (walls at x = +-10 m)."""
    pool: str = "stage"
    """Scenes the episodes fly in: ``stage`` (the pool of stages 1-2, the paper's) or ``final`` (the final
    stage's pool, ``train.final_radius_range_m`` and ``train.final_rows``: its rows of poles are the wide
    surfaces the final policy meets, which the representation then sees too)."""

    def __post_init__(self) -> None:
        fr = (self.noisy_fraction, self.yaw_fraction, self.wall_fraction)
        check(all(0 <= f <= 1 for f in fr) and sum(fr) <= 1 + 1e-9, "noisy_fraction",
               f"fractions must be in [0, 1] and sum to at most 1, got {fr}")
        check(self.action_noise_std >= 0, "action_noise_std", "must be >= 0")
        check(0 <= self.yaw_offset_max_deg <= 180, "yaw_offset_max_deg", "must be in [0, 180]")
        lo, hi = self.wall_band_m
        check(0 <= lo <= hi, "wall_band_m", f"need 0 <= low <= high, got {self.wall_band_m}")
        check(self.pool in ("stage", "final"), "pool", f"must be stage or final, got {self.pool!r}")


@dataclass(frozen=True, kw_only=True)
class CalibrateConfig:
    """The calibrate stage (``train/calibrate.py``): how loudly the memory variants' actor hears its memory.

    The final actor is flown on nominal-size validation garages with its LSTM inputs scaled by each gain
    around the normaliser's mean; the largest gain whose failures are within ``z`` standard deviations of the
    fewest is folded into the exported actor. Departure from the paper (none there; ``paper.yaml`` sets
    ``gains: [1.0]``, which flies nothing), measured in ``docs/experiments.md`` (E27b-c, E28): the shipped
    CMRL trained with swapped memories still trusts its memory too much among thin poles.
    """

    gains: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25, 0.0)
    """Gains tried on the memory inputs (1: as trained, 0: the memory held at its mean); a single gain is
    taken without flying."""
    repetitions: int = 4
    """Layouts per validation radius (the ``validation`` protocol's radii, nominal diameters)."""
    flights: int = 250
    """Flights per layout: 4 x 250 x 4 radii = 4,000 flights per gain. The periodic check's 160 flights
    cannot tell the gains apart (E27c)."""
    seed: int = 20_000
    """Added to the run seed for the layouts (never the training pool's, the periodic check's or a test's)."""
    z: float = 2.0
    """A gain qualifies when ``f_g - f_min <= z * sqrt(f_g + f_min)`` (failure counts, Poisson noise)."""

    def __post_init__(self) -> None:
        check(len(self.gains) >= 1 and all(g >= 0 and math.isfinite(g) for g in self.gains)
              and len(set(self.gains)) == len(self.gains), "gains",
              f"must be one or more distinct finite gains >= 0, got {self.gains}")
        check(self.repetitions >= 1, "repetitions", "must be >= 1")
        check(self.flights >= 1, "flights", "must be >= 1")
        check(self.z >= 0, "z", "must be >= 0")


@dataclass(frozen=True, kw_only=True)
class RefitConfig:
    """The optional refit round (the ``refit`` stage, between ``represent`` and ``final``): a final policy of
    ``source`` is trained on the first-round representation (a whole run of its own, shared by every variant),
    flies ``episodes`` episodes in the final stage's pool with stage 2's coverage mix, and every variant's VAE
    (and LSTM) is fine-tuned on those frames before its final stage starts from scratch. Departure from the
    paper (none there) for stage 2's slow initial flights, which are not the states a final policy flies. Off
    by default (``source: null``): ``docs/experiments.md`` (E50, E51) measured the round, as fine-tuned from the
    shipped encoder, as negative for the ordering. It halves CaRL's ultra-small failures, while CMRL's four
    seeds move within their spread.
    """

    source: str | None = None
    """Variant whose final policy flies the refit frames (``vanilla``, ``carl``, ``merl`` or ``cmrl``); None:
    no refit round."""
    episodes: int = 600
    """Episodes recorded with that policy (E50: 600 CMRL episodes, about 55 k frames)."""
    lr_scale: float = 0.3
    """The fine-tuning learning rates, as a fraction of ``represent.vae`` / ``represent.memory``'s (their
    early stopping and time budgets apply unchanged)."""

    def __post_init__(self) -> None:
        check(self.source in (None, "vanilla", "carl", "merl", "cmrl"), "source",
              f"must be null or one of vanilla, carl, merl, cmrl, got {self.source!r}")
        check(self.episodes >= 1, "episodes", "must be >= 1")
        check(0 < self.lr_scale <= 1, "lr_scale", f"must be in (0, 1], got {self.lr_scale}")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """The six-stage pipeline (``cmrl train --variant``)."""

    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO, shared by both policy stages."""
    initial: PolicyStageConfig = field(
        default_factory=lambda: PolicyStageConfig(max_iterations=150, stop_success=0.8))
    """Stage 1, random frozen encoder: until it reaches the goal reliably in the nominal (sparse) scenes."""
    collect_episodes: int = 200
    """Stage 2: episodes recorded with the initial policy (about 10-30 k frames)."""
    collect_envs: int = 64
    """Stage 2: environments flown in parallel while recording."""
    coverage: CoverageConfig = field(default_factory=CoverageConfig)
    """Stage 2: the mix of episode kinds (noise, yaw offsets, wall flights)."""
    final: PolicyStageConfig = field(default_factory=lambda: PolicyStageConfig(max_iterations=500, select="best"))
    """Stage 4, trained frozen encoder, PPO from scratch (500 iterations, 6.1 M steps); the exported actor is
    the best evaluated one."""
    final_radius_range_m: tuple[float, float] | None = (1.6, 4.0)
    """Poisson radii of the final stage's pool (nominal diameters; each scene draws one, as
    ``scene.radius_range_m``); None: the same pool as stages 1-2. Departure from the paper, measured in
    ``docs/experiments.md`` (E6): denser layouts for the final policy (free gaps down to about 1.1 m) lift
    extra-large by 0.06-0.12; stages 1-2 keep 2.0-4.0 m, where the random-encoder policy still learns."""
    final_rows: PoleRowConfig = field(default_factory=lambda: PoleRowConfig(fraction=0.3, scene_share=0.5))
    """Rows of nominal poles in the final stage's pool (wide obstacles with nominal-size parts, see
    :class:`~cmrl_ti.config.PoleRowConfig`): 30 % of the cylinders in half the scenes. Departure from the
    paper (none there; ``paper.yaml`` sets fraction 0), measured in ``docs/experiments.md`` (E11b, v3): it
    lifts mixed and extra-large for every variant; rows in every scene (E11) teach hovering."""
    final_endpoint_clearance_m: float | None = None
    """Stages 4-5 only (the final stage's pool and episodes, its periodic evaluation, the calibrate flights):
    clearance from every cylinder surface to the starts and goals, in place of ``arena.endpoint_clearance_m``
    (1.5 m, which the test presets keep); None: the arena's. With 0.75 a nominal pole next to a training goal
    fills up to twice the view it does at 1.5 m. Off by default: ``docs/experiments.md`` (E39, E40) measured
    0.75 as a trade. It rescues CMRL's worst PPO seeds at extra-large but costs every run at ultra-small and
    CaRL at both scales (measured as ``--set arena.endpoint_clearance_m=0.75`` with a given encoder, the same)."""
    final_stall_start: float | None = None
    """Stages 4-5 only: the share of the final stage's episodes that start stalled, at rest in front of a
    cylinder with the goal behind it (``scene.stall_start``, whose ranges apply), a state the ordinary starts
    almost never visit and where extra-large flights hover; None keeps the scene's share (0). Off by default:
    at 0.25 and 0.1 it cost both variants at extra-large (E45-E47 in ``docs/experiments.md``)."""
    eval_seed: int = 10_000
    """Added to the run seed for the periodic evaluations' layouts (never the training pool's)."""
    memory_features: str = "latent_now"
    """What the memory variants' actor sees of the LSTM: ``latent_now``, the current VAE mean next to the
    LSTM head's memory-filtered estimate of the current latent, ``[state, mu_t, z~_t]``; ``latent_past``, the
    head's prediction of the latent T steps ago in its place, ``[state, mu_t, z~_{t-T}]`` (both read from the
    same LSTM step); or ``hidden``, the raw hidden state h_t (the paper's ``[state, h]``, ``paper.yaml``). Both
    departures from the paper are measured in ``docs/experiments.md``: with the 256 raw units the final stage
    learns two to three times slower and CMRL flies extra-large 0.01-0.04 worse (E20); over five paired PPO
    seeds ``latent_now`` fails at extra-large 110 times in 16,000 against ``latent_past``'s 249 (lower on every
    seed, paired t p 0.04), and at ultra-small 345 against 294 (p 0.53, within the seeds' spread; E57, E59,
    E60). VanillaRL and CaRL ignore it."""
    memory_swap: float = 0.3
    """Final stage only: probability that, in one step, an environment's LSTM features are another training
    environment's (:class:`~cmrl_ti.task.vec_env.MemorySwap`; ``mu_t`` stays its own), so that the actor learns
    to act on the current frame where its memory disagrees. Departure from the paper (none there; ``paper.yaml``
    sets 0), measured in ``docs/experiments.md`` (E22): the shipped CMRL without it trusts a memory that at
    ultra-small knows less than the current frame (0.95 as trained, 0.97 with that input held constant);
    trained with 0.3 it flies ultra-small 0.97 and extra-large 1.00 (full protocol). Ignored without an LSTM."""
    memory_hold: float = 0.0
    """Final stage only: probability that, in one step, an environment's LSTM features are the batch's mean
    (:class:`~cmrl_ti.task.vec_env.MemorySwap`), i.e. no memory; ``memory_swap + memory_hold`` < 1. Off by
    default: with 0.15 or 0.3 beside the swaps, CMRL flies ultra-small 0.94, extra-large and mixed 0.97 against
    0.97 / 1.00 / 1.00 without (``docs/experiments.md``, E27). Ignored without an LSTM."""
    memory_gain_range: tuple[float, float] | None = None
    """Final stage only: each episode hears its LSTM features at a gain drawn from ``[low, high]`` (``0 <= low
    <= high <= 1``) around the batch's mean (:class:`~cmrl_ti.task.vec_env.MemorySwap`), the attenuation the
    calibrate stage later folds into the exported actor, so that the calibrated gain is one the actor was
    trained at. None (default): gain 1. Off by default: over four CMRL seeds it halved the mean extra-large
    failures and cost ultra-small (E48 in ``docs/experiments.md``). Ignored without an LSTM."""
    calibrate: CalibrateConfig = field(default_factory=CalibrateConfig)
    """The calibrate stage: the memory gain folded into the exported actor (memory variants only)."""
    refit: RefitConfig = field(default_factory=RefitConfig)
    """The optional refit round (off by default): the representation fine-tuned on a final policy's flights."""
    eval_protocol: str = "validation"
    """Protocol of the periodic evaluations (early stop, checkpoint selection): ``validation`` (nominal
    diameters at radii 2.0-3.5 m) or ``training`` (the paper's: nominal at the training radius only)."""

    def __post_init__(self) -> None:
        check(self.eval_protocol in ("validation", "training"), "eval_protocol",
               f"must be validation or training, got {self.eval_protocol!r}")
        check(self.memory_features in MEMORY_FEATURES, "memory_features",
               f"must be one of {', '.join(MEMORY_FEATURES)}, got {self.memory_features!r}")
        check(0.0 <= self.memory_swap < 1.0, "memory_swap", f"must be in [0, 1), got {self.memory_swap}")
        check(0.0 <= self.memory_hold and self.memory_swap + self.memory_hold < 1.0, "memory_hold",
              f"must be >= 0 with memory_swap + memory_hold < 1, got {self.memory_hold}")
        if self.memory_gain_range is not None:
            check(len(self.memory_gain_range) == 2, "memory_gain_range",
                  f"needs [low, high], got {self.memory_gain_range}")
            lo, hi = self.memory_gain_range
            check(0.0 <= lo <= hi <= 1.0, "memory_gain_range",
                  f"need 0 <= low <= high <= 1, got {self.memory_gain_range}")
        check(self.collect_episodes >= 2, "collect_episodes", "must be >= 2 (one is held out)")
        check(self.collect_envs >= 1, "collect_envs", "must be >= 1")
        check(self.final_endpoint_clearance_m is None or self.final_endpoint_clearance_m >= 0,
              "final_endpoint_clearance_m", f"must be >= 0 or null, got {self.final_endpoint_clearance_m}")
        check(self.final_stall_start is None or 0 <= self.final_stall_start <= 1, "final_stall_start",
              f"must be in [0, 1] or null, got {self.final_stall_start}")
        if self.final_radius_range_m is not None:
            lo, hi = self.final_radius_range_m
            check(0 < lo <= hi, "final_radius_range_m", f"need 0 < low <= high, got {self.final_radius_range_m}")
