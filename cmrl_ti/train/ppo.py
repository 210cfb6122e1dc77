"""One PPO stage on rsl-rl 5.x: rollouts, updates, periodic evaluation, atomic checkpoints, resume.

:class:`PPOTrainer` builds rsl-rl's ``OnPolicyRunner`` (which constructs PPO, the actor / critic models,
the rollout storage, multi-GPU set-up and the TensorBoard logger) and drives its iterations itself, so that
between iterations it can

- evaluate the current actor with the evaluation module (the ``training`` protocol: 6 repetitions x 20
  flights in nominal layouts no training episode uses) and append the result to ``curve.csv``;
- write a checkpoint (``checkpoint.pt``: PPO state, iteration, curve, RNG states) with temp-file + rename, so
  killing the process at any moment leaves the last complete checkpoint;
- stop early once the evaluated success rate reaches the stage's ``stop_success``.

Constructing a trainer over a folder that holds a checkpoint resumes from it. TensorBoard gets rsl-rl's own
scalars (losses, ``Perf/total_fps``, ``Episode/*_rate`` from the environment) plus ``Eval/success_*``.
"""

from __future__ import annotations

import contextlib
import io
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..agent.actor import Actor, ActorPolicy
from ..config import Config
from ..config.train import PolicyStageConfig
from ..fileio import atomic_save, load_checkpoint
from ..represent.encoder import FrozenEncoder
from ..runtime import seed_everything
from ..sim.scene_batch import SceneBatch
from ..task.vec_env import CmrlVecEnv, MemorySwap
from .curves import CURVE, write_curve

CHECKPOINT = "checkpoint.pt"
BEST_DIR = "best"
"""Stage-folder subfolder with the actors of the evaluations that were the best so far when they ran."""
RANK_SEED_STRIDE = 7919
"""Rank r seeds its streams with ``seed + RANK_SEED_STRIDE * r`` (rank 0: the single-process seed)."""


@dataclass
class IterationInfo:
    """What the progress display shows after each iteration."""

    iteration: int
    total: int
    fps: float
    train_success: float | None
    eval_success: float | None



def select_best(curve: list[dict[str, Any]]) -> int | None:
    """Index of the curve row to export: the highest ``success_mean``, ties to the later row (more training,
    same validated success). ``None`` for an empty curve.
    """
    if not curve:
        return None
    return max(range(len(curve)), key=lambda i: (float(curve[i]["success_mean"]), i))


def _rng_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, gauss = np.random.get_state()  # numpy's array as a list: a plain checkpoint
    state = {"python": random.getstate(), "numpy": (name, keys.tolist(), pos, has_gauss, gauss),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # action sampling on the GPU draws from here
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def _set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    name, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


class PPOTrainer:
    """PPO on ``[s_t, encoder features]`` in the environments of ``scenes``.

    Args:
        cfg: Configuration (``cfg.train.ppo`` for PPO, ``cfg.num_envs`` environments).
        stage: Iterations, evaluation and checkpoint intervals, early stop.
        scenes: Training scene pool.
        encoder: Frozen encoder (its weights are shared with the evaluation policy, its state is not).
        out_dir: Stage folder: ``checkpoint.pt``, ``curve.csv``, ``tb/``.
        device: Torch device.
        seed: Seed of network initialisation, sampling and environment randomisation.
        eval_plan: Flights of the periodic evaluation, or a function that builds them (called on rank 0 only,
            when first needed); ``None``: no evaluation.
        num_envs: Override of ``cfg.num_envs`` (rank-local count under torchrun).
        curve_path: Where else to keep ``curve.csv`` up to date (the run folder's, ``runs/NAME/curve.csv``).
        memory_swap: :class:`~cmrl_ti.task.vec_env.MemorySwap` probability of the training environments (0: off).
        memory_hold: :class:`~cmrl_ti.task.vec_env.MemorySwap` probability of a held (mean) memory (0: off).
        memory_gain_range: :class:`~cmrl_ti.task.vec_env.MemorySwap` per-episode memory gain range (None: off).
    """

    def __init__(self, cfg: Config, stage: PolicyStageConfig, scenes: SceneBatch, encoder: FrozenEncoder,
                 out_dir: str | Path, *, device: torch.device | str = "cpu", seed: int = 0,
                 eval_plan=None, num_envs: int | None = None, curve_path: str | Path | None = None,
                 memory_swap: float = 0.0, memory_hold: float = 0.0,
                 memory_gain_range: tuple[float, float] | None = None) -> None:
        from . import distributed

        self.ranks = distributed.current()
        self.cfg, self.stage, self.device = cfg, stage, torch.device(device)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._eval_plan = eval_plan
        self.curve_path = Path(curve_path) if curve_path is not None else None
        self.seed = seed
        # Each rank its own random streams (rank 0's are those of a single-process run); rsl-rl gives every
        # rank rank 0's initial weights.
        self.rank_seed = seed + RANK_SEED_STRIDE * self.ranks.rank
        seed_everything(self.rank_seed)
        self.encoder = encoder
        if num_envs is None and self.ranks.distributed:
            num_envs = distributed.split_envs(cfg.num_envs, self.ranks)
        corrupt = memory_swap + memory_hold > 0 or memory_gain_range is not None
        features = MemorySwap(encoder, memory_swap, memory_hold, memory_gain_range) if corrupt else encoder
        self.env = CmrlVecEnv(cfg, scenes, device=self.device, features=features, num_envs=num_envs)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints the model summaries
            self.runner = distributed.runner_class()(self.env, cfg.train.ppo.runner_cfg(),
                                                     log_dir=str(self.out_dir / "tb"), device=str(self.device))
        self.iteration = 0
        """Completed iterations."""
        self.env_steps = 0
        """Environment steps of those iterations, all ranks (kept as a total: the rank count may change)."""
        self.curve: list[dict[str, Any]] = []
        self.wall_s = 0.0
        """Training wall-clock so far (all sessions), evaluations included."""
        self.fps: list[float] = []
        """rsl-rl's steps/s of each iteration of this session (collection + update, no evaluation)."""
        self.stopped = False
        self._resume_rng: dict[str, Any] | None = None
        self._load()

    # ------------------------------------------------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        """The resume checkpoint."""
        return self.out_dir / CHECKPOINT

    @property
    def steps_per_iteration(self) -> int:
        """Environment steps collected per PPO iteration, all ranks together."""
        return self.cfg.train.ppo.num_steps_per_env * self.env.num_envs * self.runner.gpu_world_size

    def _load(self) -> None:
        if not self.checkpoint_path.is_file():
            return
        # On the CPU: RNG states must stay CPU tensors; rsl-rl's load moves weights and optimiser state over.
        ckpt = load_checkpoint(self.checkpoint_path)
        self.runner.alg.load(ckpt["ppo"], None, True)
        self.iteration, self.curve, self.wall_s = ckpt["iteration"], ckpt["curve"], ckpt["wall_s"]
        self.env_steps = int(ckpt.get("env_steps", self.iteration * self.steps_per_iteration))
        self.stopped = ckpt.get("stopped", False)
        per_rank = ckpt.get("rng_ranks") or [{**ckpt["rng"], "world": ckpt["world_rng"]}]  # or an older layout
        if len(per_rank) == self.ranks.world_size:
            self._resume_rng = per_rank[self.ranks.rank]
        else:  # resumed with another number of ranks: fresh streams, still a function of seed and iteration
            self._resume_rng = None
            self.rank_seed += 104_729 * self.iteration

    def save(self) -> None:
        """Write ``checkpoint.pt`` (atomically) and ``curve.csv``; under torchrun every rank calls it."""
        from . import distributed

        rng = distributed.gather({**_rng_state(), "world": self.env.world.generator.get_state()})
        sums = distributed.gather(self.parameter_checksum())
        # rsl-rl averages gradients over ranks, so the weights must stay identical; every rank stops if not.
        if distributed.broadcast(sums is not None and len(set(sums)) > 1):
            raise RuntimeError(f"the ranks' networks diverged (parameter sums {sums}); is the process group broken?")
        if not self.ranks.main:
            return
        atomic_save({"ppo": self.runner.alg.save(), "iteration": self.iteration, "curve": self.curve,
                     "wall_s": self.wall_s, "stopped": self.stopped, "env_steps": self.env_steps,
                     "rng_ranks": rng, "world_size": self.ranks.world_size, "parameter_checksums": sums},
                    self.checkpoint_path)
        write_curve(self.curve, self.out_dir / CURVE)
        if self.curve_path is not None:
            write_curve(self.curve, self.curve_path)

    def best_dir(self, iteration: int) -> Path:
        """Folder of the actor evaluated at ``iteration`` (kept for every row that was the best when recorded,
        so that whatever row :func:`select_best` picks after a resume has its actor on disk).
        """
        return self.out_dir / BEST_DIR / f"iteration-{int(iteration):05d}"

    def _save_best(self, row: dict[str, Any]) -> None:
        folder = self.best_dir(row["iteration"])
        folder.mkdir(parents=True, exist_ok=True)
        self.actor().save(folder / "actor.pt", folder / "actor.json")

    def best_actor(self) -> Actor:
        """The actor of the best evaluation (:func:`select_best`), or the current one without evaluations."""
        i = select_best(self.curve)
        if i is None:
            return self.actor()
        folder = self.best_dir(self.curve[i]["iteration"])
        return Actor.load(folder / "actor.pt", folder / "actor.json", self.device).eval()

    def parameter_checksum(self) -> float:
        """Sum of every actor and critic weight (equal on all ranks while they train in step)."""
        alg = self.runner.alg
        with torch.no_grad():
            return float(sum(p.double().sum() for m in (alg.actor, alg.critic) for p in m.parameters()))

    # ------------------------------------------------------------------------------------------------------------------
    def actor(self) -> Actor:
        """The current deterministic actor (a copy)."""
        return Actor.from_rsl_rl(self.runner.alg.get_policy()).eval()

    def policy(self, name: str = "training") -> ActorPolicy:
        """The current actor with a fresh encoder state, as evaluation flies it."""
        return ActorPolicy(self.encoder.fresh(), self.actor(), name=name)

    def evaluate(self) -> dict[str, Any]:
        """Fly the evaluation plan with the current actor: success mean / std over repetitions and rates."""
        from ..evaluate.metrics import aggregate
        from ..evaluate.runner import evaluate

        if callable(self._eval_plan):
            self._eval_plan = self._eval_plan()
        plan = self._eval_plan
        rows, _, _ = evaluate([("training", self.policy())], plan, self.cfg, self.device, samples_per_preset=0)
        preset = plan.spec.presets[0]
        agg = aggregate(rows, plan.spec.radii_m[preset], plan.spec.repetitions)
        return {"success_mean": agg["success_rate"]["mean"], "success_std": agg["success_rate"]["std"],
                "collision_rate": agg["collision_rate"], "timeout_rate": agg["timeout_rate"]}

    def _curve_point(self, train_success: float | None) -> dict[str, Any]:
        row = {"iteration": self.iteration, "env_steps": self.env_steps,
               "wall_s": self.wall_s, "train_success_rate": train_success, **self.evaluate()}
        self.curve.append(row)
        if select_best(self.curve) == len(self.curve) - 1:
            self._save_best(row)
        writer = self.runner.logger.writer
        if writer is not None:
            writer.add_scalar("Eval/success_mean", row["success_mean"], self.iteration)
            writer.add_scalar("Eval/success_std", row["success_std"], self.iteration)
            writer.add_scalar("Eval/collision_rate", row["collision_rate"], self.iteration)
        return row

    # ------------------------------------------------------------------------------------------------------------------
    def run(self, on_iteration: Callable[[IterationInfo], None] | None = None) -> dict[str, Any]:
        """Train until ``stage.max_iterations`` (or the early stop); returns a summary.

        Resumed runs continue from the checkpoint's iteration; a finished run returns at once.
        """
        from . import distributed

        runner, alg, env, stage = self.runner, self.runner.alg, self.env, self.stage
        total = stage.max_iterations
        periodic = self._eval_plan is not None  # the same on every rank: when to checkpoint and sync the stop flag
        evaluating = periodic and self.ranks.main
        # Random streams start here (not at construction), so that what happens in between does not matter:
        # a fresh run from the seed, a resumed one from the checkpoint's state.
        if self._resume_rng is not None:
            _set_rng_state(self._resume_rng)
            env.world.generator.set_state(self._resume_rng["world"])
        else:
            seed_everything(self.rank_seed + 1)
            env.world.generator.manual_seed(self.rank_seed + 1)
        runner.logger.init_logging_writer()
        obs = env.get_observations().to(self.device)
        alg.train_mode()
        if runner.is_distributed:
            alg.broadcast_parameters()
        if evaluating and not self.curve:
            t0 = time.perf_counter()
            self._curve_point(None)
            self.wall_s += time.perf_counter() - t0
        last_eval = self.curve[-1]["success_mean"] if self.curve else None
        while self.iteration < total and not self.stopped:
            t0 = time.perf_counter()
            before = dict(env.outcome_counts)
            with torch.inference_mode():
                for _ in range(runner.cfg["num_steps_per_env"]):
                    actions = alg.act(obs)
                    obs, rewards, dones, extras = env.step(actions.to(env.device))
                    obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                    alg.process_env_step(obs, rewards, dones, extras)
                    runner.logger.process_env_step(rewards, dones, extras, None)
                t1 = time.perf_counter()
                alg.compute_returns(obs)
            loss = alg.update()
            t2 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl's per-iteration console block
                runner.logger.log(it=self.iteration, start_it=0, total_it=total, collect_time=t1 - t0,
                                  learn_time=t2 - t1, loss_dict=loss, learning_rate=alg.learning_rate,
                                  action_std=alg.get_policy().output_std, rnd_weight=None)
            self.fps.append(self.steps_per_iteration / (t2 - t0))
            self.iteration += 1
            self.env_steps += self.steps_per_iteration
            runner.current_learning_iteration = self.iteration
            ended = {k: env.outcome_counts[k] - before[k] for k in before}
            n_ended = sum(ended.values())
            train_success = ended["arrive"] / n_ended if n_ended else None
            last = self.iteration >= total
            if periodic and (self.iteration % stage.eval_every == 0 or last):
                if evaluating:
                    last_eval = self._curve_point(train_success)["success_mean"]
                    if stage.stop_success is not None and last_eval >= stage.stop_success:
                        self.stopped = True
                self.stopped = distributed.broadcast(self.stopped)
            self.wall_s += time.perf_counter() - t0
            if self.stopped or last or self.iteration % stage.checkpoint_every == 0 or (
                    periodic and self.iteration % stage.eval_every == 0):
                self.save()
            if on_iteration is not None:
                on_iteration(IterationInfo(self.iteration, total, self.fps[-1], train_success, last_eval))
        self.save()
        if runner.logger.writer is not None:
            runner.logger.writer.flush()
        return self.summary()

    def _best_summary(self) -> dict[str, Any]:
        i = select_best(self.curve)
        if i is None:
            return {"best_iteration": None, "best_success_mean": None, "best_success_std": None}
        row = self.curve[i]
        return {"best_iteration": int(row["iteration"]), "best_success_mean": float(row["success_mean"]),
                "best_success_std": float(row["success_std"])}

    def summary(self) -> dict[str, Any]:
        """Iterations, steps, wall-clock, mean fps of this session, the last evaluation and the thresholds."""
        def first_reaching(x: float) -> int | None:
            return next((int(r["iteration"]) for r in self.curve if r["success_mean"] >= x), None)

        return {"iterations": self.iteration, "env_steps": self.env_steps,
                "wall_s": self.wall_s, "mean_fps": float(np.mean(self.fps)) if self.fps else None,
                "final_success_mean": self.curve[-1]["success_mean"] if self.curve else None,
                "final_success_std": self.curve[-1]["success_std"] if self.curve else None,
                "iterations_to_0.77": first_reaching(0.77), "iterations_to_0.90": first_reaching(0.90),
                **self._best_summary(),
                "stopped_early": self.stopped and self.iteration < self.stage.max_iterations}
