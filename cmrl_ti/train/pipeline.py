"""The paper's training pipeline (Section 3) as six resumable stages, and an optional seventh.

1. ``initial``: PPO with a randomly initialised, frozen VAE encoder + LSTM in the nominal scenes, until the
   periodic evaluation reaches ``train.initial.stop_success`` (or its iteration budget);
2. ``collect``: ``train.collect_episodes`` episodes flown by that policy, raw and CA depth (a representation
   dataset, ``represent/dataset.py``);
3. ``represent``: the VAE (CA target for CaRL / CMRL, raw for VanillaRL / MeRL), then the LSTM for MeRL / CMRL;
3b. ``refit`` (optional, ``train.refit``; off by default): a final policy of ``train.refit.source`` trained
   on the first-round representation (a whole run of its own, in the shared folder) flies new episodes in the
   final stage's pool, and the variant's VAE (and LSTM) is fine-tuned on them (a departure from the paper);
4. ``final``: PPO from scratch on ``[s_t, features]`` of the frozen encoder;
5. ``calibrate``: the memory variants' memory gain, chosen on nominal-size validation flights
   (``train/calibrate.py``; a departure from the paper, ``paper.yaml`` turns it off);
6. ``export``: the policy folder (``train/export.py``), the gain folded into the actor.

Stages 1-3 produce artifacts that several variants share: they live under ``shared_dir`` (default
``runs/shared``) in folders named by the stage and a hash of every setting they depend on (``initial-<hash>``,
``dataset-<hash>``, ``vae-ca-<hash>``, ``lstm-ca-<hash>``, ...; the refit round's ``source-<variant>-<hash>``,
``refit-dataset-<hash>``, ``vae-ca-refit-<hash>``, ...), so CaRL and CMRL train one CA VAE and all four
variants fly one dataset, and a changed setting never reuses a stale artifact. A file lock serialises
variants that run side by side. A stage is complete when its folder holds ``stage.json``; running the same
command again skips complete stages and resumes the PPO stages from their last checkpoint.

Under ``torchrun`` (``train/distributed.py``) the two PPO stages run on every rank, environments split
across them; rank 0 alone decides what to skip, takes the locks, collects, trains the representation,
writes every file and exports, and the other ranks receive its results.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from ..agent.actor import Actor, ActorPolicy
from ..config import Config, PoleRowConfig
from ..config.io import save_yaml, to_dict
from ..fileio import atomic_write_text
from ..progress import progress_bar
from ..represent.encoder import VARIANTS, FrozenEncoder
from . import distributed

STAGES = ("initial", "collect", "represent", "refit", "final", "calibrate", "export")
TRAINED_VARIANTS = ("vanilla", "carl", "merl", "cmrl")
STAGE_FILE = "stage.json"


ADDED_SETTINGS: dict[tuple[str, ...], Any] = {
    ("represent", "memory", "thin_weight"): 0.0, ("represent", "memory", "thin_width_px"): 5,
    ("represent", "memory", "thin_step"): 0.05, ("represent", "memory", "scan_bins"): 0,
    ("represent", "memory", "scan_weight"): 50.0, ("represent", "memory", "ego_motion"): False,
    ("represent", "memory", "latent_weight"): 0.0,
    ("train", "memory_features"): "hidden",
    ("train", "memory_swap"): 0.0, ("train", "memory_hold"): 0.0, ("reward", "approach_decel_mps2"): 0.0,
    ("reward", "distance_floor_m"): None,
    ("reward", "approach_speed_mps"): 1.0, ("reward", "lambda_approach"): -0.01,
    ("train", "coverage", "pool"): "stage", ("train", "final_rows", "goal_fraction"): 0.0,
    ("train", "final_rows", "goal_margin_m"): 3.0, ("train", "final_endpoint_clearance_m"): None,
    ("train", "final_stall_start"): None, ("train", "memory_gain_range"): None,
    ("scene", "stall_start"): {"fraction": 0.0, "standoff_range_m": [1.0, 2.5], "goal_range_m": [2.5, 8.0]}}
"""Settings added after run folders existed -> the behaviour before they did: they enter the hashes only when
set away from that value, so that a new option leaves every existing run folder and shared artifact resumable
by the same command (and a changed default gets new folders, never an old run's)."""


def _hash(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _hashed_settings(cfg: Config) -> dict[str, Any]:
    """``to_dict(cfg)`` without the :data:`ADDED_SETTINGS` that keep their earlier behaviour."""
    d = to_dict(cfg)
    for path, before in ADDED_SETTINGS.items():
        section = d
        for key in path[:-1]:
            section = section[key]
        if section[path[-1]] == before:
            del section[path[-1]]
    if d["train"]["refit"]["source"] is None:  # added later: off, the refit round's settings change nothing
        del d["train"]["refit"]
    return d


def without_refit(cfg: Config) -> Config:
    """``cfg`` with the refit round off: the configuration of the refit round's source run."""
    from ..config import RefitConfig

    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, refit=RefitConfig()))


def run_config_hash(cfg: Config) -> str:
    """The hash a run folder is made for: every setting that changes what the run trains.

    Deployment settings do not change what training produces, the final stage's iteration budget may grow
    (the run then continues from its checkpoint), and the calibrate stage keys itself (``calibration_key``:
    it is redone when its settings or the final actor change).
    """
    d = {k: v for k, v in _hashed_settings(cfg).items() if k != "deploy"}
    d["train"] = {**{k: v for k, v in d["train"].items() if k != "calibrate"},
                  "final": {k: v for k, v in d["train"]["final"].items() if k != "max_iterations"}}
    return _hash(d)


def stage_keys(cfg: Config) -> dict[str, str]:
    """Folder names of the shared artifacts: stage name + a hash of what the stage depends on."""
    d = _hashed_settings(cfg)
    world = {k: d[k] for k in ("scene", "arena", "camera", "airframe", "dynamics", "reward", "episode")}
    initial = _hash("initial", world, d["train"]["ppo"], d["train"]["initial"], d["num_envs"], d["seed"],
                    d["represent"]["vae"]["latent_dim"], d["represent"]["memory"]["hidden_dim"])
    pool = ()  # stage 2 in the final stage's pool depends on that pool's settings too
    if cfg.train.coverage.pool == "final":
        pool = (d["train"]["final_radius_range_m"], d["train"]["final_rows"])
        if "final_endpoint_clearance_m" in d["train"]:  # set: the final pool's endpoints move too
            pool += (d["train"]["final_endpoint_clearance_m"],)
    scans = () if "scan_bins" not in d["represent"]["memory"] else (d["represent"]["memory"]["scan_bins"],)
    dataset = _hash("dataset", initial, d["train"]["collect_episodes"], d["train"]["collect_envs"],
                    d["represent"]["ca"], d["train"]["coverage"], *pool, *scans)
    keys = {"initial": f"initial-{initial}", "dataset": f"dataset-{dataset}"}
    for target in ("ca", "raw"):
        vae = _hash("vae", target, dataset, d["represent"]["vae"])
        keys[f"vae-{target}"] = f"vae-{target}-{vae}"
        keys[f"lstm-{target}"] = f"lstm-{target}-{_hash('lstm', vae, d['represent']['memory'])}"
    if (refit := d["train"].get("refit")) is not None:  # present only when the round is on
        source = _hash("source", refit["source"], run_config_hash(without_refit(cfg)))
        keys["source"] = f"source-{refit['source']}-{source}"
        data = _hash("refit-dataset", source, refit["episodes"], d["train"]["collect_envs"], d["represent"]["ca"],
                     d["train"]["coverage"], *scans)
        keys["refit-dataset"] = f"refit-dataset-{data}"
        for target in ("ca", "raw"):
            vae = _hash("vae-refit", keys[f"vae-{target}"], data, refit["lr_scale"])
            keys[f"vae-{target}-refit"] = f"vae-{target}-refit-{vae}"
            keys[f"lstm-{target}-refit"] = f"lstm-{target}-refit-{_hash('lstm-refit', vae, keys[f'lstm-{target}'])}"
    return keys


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive file lock on ``path`` (created) while the block runs (rank 0 only under torchrun)."""
    if not distributed.current().main:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def read_stage(folder: Path) -> dict[str, Any] | None:
    """The ``stage.json`` of a complete stage folder, else None."""
    p = folder / STAGE_FILE
    return json.loads(p.read_text()) if p.is_file() else None


def _finish(folder: Path, info: dict[str, Any]) -> dict[str, Any]:
    from .export import git_revision

    info = {"git_revision": git_revision(), **info}
    atomic_write_text(folder / STAGE_FILE, json.dumps(info, indent=2, sort_keys=True, default=float) + "\n")
    return info


class Pipeline:
    """One variant's run of the six stages.

    Args:
        cfg: Configuration (camera profile, PPO, stage budgets, seed).
        variant: ``vanilla``, ``carl``, ``merl`` or ``cmrl``.
        out_dir: The run folder (``runs/NAME``): final-stage checkpoints, ``curve.csv``, ``run.json``.
        export_dir: Where the policy folder goes (default ``policies/<variant>``).
        shared_dir: Shared artifacts (default: ``shared`` next to ``out_dir``).
        device: Torch device (the runtime's).
        progress: Show rich progress bars.
        log: Called with one line per stage event.
        encoder_from: A saved encoder folder (a policy's ``encoder/``) to train the final policy on: stages 1-3
            are then skipped and this representation is used as it is.
    """

    def __init__(self, cfg: Config, variant: str, out_dir: str | Path, *, export_dir: str | Path | None = None,
                 shared_dir: str | Path | None = None, device: torch.device | str = "cpu", progress: bool = True,
                 log: Callable[[str], None] = print, encoder_from: str | Path | None = None) -> None:
        if variant not in TRAINED_VARIANTS:
            raise ValueError(f"--variant must be one of {', '.join(TRAINED_VARIANTS)}, got {variant!r}")
        self.ranks = distributed.current()
        if self.ranks.distributed and not torch.distributed.is_initialized():
            raise ValueError("under torchrun, join the job with cmrl_ti.train.distributed.setup(device) before "
                             "building a Pipeline (cmrl train does)")
        self.cfg, self.variant, self.device = cfg, variant, torch.device(device)
        self.final_cfg = cfg.final_stage()
        self.out_dir = Path(out_dir)
        self.export_dir = Path(export_dir) if export_dir is not None else Path("policies") / variant
        self.shared_dir = Path(shared_dir) if shared_dir is not None else self.out_dir.parent / "shared"
        self.keys = stage_keys(cfg)
        self.target, self.uses_memory = VARIANTS[variant]
        self.progress, self.log = progress and self.ranks.main, log if self.ranks.main else (lambda _: None)
        self.encoder_from = Path(encoder_from) if encoder_from is not None else None
        self._pool = None
        self._final_pool = None
        self._eval_plan = None
        self._final_eval_plan = None

    # ------------------------------------------------------------------------------------------------------------------
    def shared(self, name: str) -> Path:
        """Folder of a shared artifact (``initial``, ``dataset``, ``vae-ca``, ``lstm-raw``, ...)."""
        return self.shared_dir / self.keys[name]

    @property
    def run_file(self) -> Path:
        """``run.json``: the stages run so far and their keys."""
        return self.out_dir / "run.json"

    def _check_run_folder(self) -> dict[str, Any]:
        """Refuse to resume a run folder made with another variant or configuration."""
        cfg_hash = run_config_hash(self.cfg)
        if self.run_file.is_file():
            run = json.loads(self.run_file.read_text())
            if run["variant"] != self.variant or run["config_hash"] != cfg_hash:
                raise ValueError(f"{self.out_dir} holds a run of variant {run['variant']!r} with another "
                                 f"configuration; pass a new --out, or the same options as that run")
            return run
        self.out_dir.mkdir(parents=True, exist_ok=True)
        save_yaml(self.cfg, self.out_dir / "config.yaml")
        from .export import git_revision

        run = {"variant": self.variant, "config_hash": cfg_hash, "git_revision": git_revision(), "stages": {}}
        atomic_write_text(self.run_file, json.dumps(run, indent=2) + "\n")
        return run

    def _record(self, run: dict[str, Any], stage: str, info: dict[str, Any]) -> None:
        run["stages"][stage] = info
        if self.ranks.main:
            atomic_write_text(self.run_file, json.dumps(run, indent=2, sort_keys=True, default=float) + "\n")

    def _make_pool(self, cfg: Config, rows: PoleRowConfig | None = None):
        from ..sim.scene import generate_pool
        from ..sim.scene_batch import pack_scenes

        return pack_scenes(generate_pool(cfg, cfg.scene.pool_size, cfg.seed, rows=rows), self.device)

    def pool(self):
        """The training scene pool (nominal preset unless configured otherwise), packed on the device."""
        if self._pool is None:
            self._pool = self._make_pool(self.cfg)
        return self._pool

    def final_pool(self):
        """The final stage's pool: ``train.final_radius_range_m`` in place of the scene's radius range, and
        ``train.final_rows``, endpoints at the final stage's clearance (the same pool as stages 1-2 when the
        range is None, the rows are off and the clearance is the arena's).
        """
        rng, rows = self.cfg.train.final_radius_range_m, self.cfg.train.final_rows
        if rng is None and not rows.active and self.final_cfg is self.cfg:
            return self.pool()
        if self._final_pool is None:
            base = self.final_cfg
            scene = base.scene if rng is None else dataclasses.replace(base.scene, radius_range_m=rng)
            self._final_pool = self._make_pool(dataclasses.replace(base, scene=scene), rows=rows)
        return self._final_pool

    def eval_plan(self):
        """Stage 1's periodic evaluation flights: ``train.eval_protocol`` on layouts of their own seed."""
        if self._eval_plan is None:
            self._eval_plan = self._build_eval_plan(self.cfg)
        return self._eval_plan

    def final_eval_plan(self):
        """The final stage's periodic evaluation flights: stage 1's, at the final stage's endpoint clearance."""
        if self.final_cfg is self.cfg:
            return self.eval_plan()
        if self._final_eval_plan is None:
            self._final_eval_plan = self._build_eval_plan(self.final_cfg)
        return self._final_eval_plan

    def _build_eval_plan(self, cfg: Config):
        from ..evaluate.protocol import build_plan, make_protocol

        spec = make_protocol(cfg.train.eval_protocol, seed=cfg.seed + cfg.train.eval_seed)
        return build_plan(spec, cfg, workers=1)

    # ------------------------------------------------------------------------------------------------------------------
    def run(self, from_stage: str | None = None) -> dict[str, Any]:
        """Run every stage not yet complete (``from_stage``: redo that stage and the ones after it)."""
        if from_stage is not None and from_stage not in STAGES:
            raise ValueError(f"--from-stage must be one of {', '.join(STAGES)}, got {from_stage!r}")
        run = _on_main(self._check_run_folder)
        run["world_size"] = self.ranks.world_size  # of this session (a run may resume with another count)
        redo = set(STAGES[STAGES.index(from_stage):]) if from_stage else set()
        from .export import git_revision

        for stage in STAGES:
            t0 = time.perf_counter()
            rev = git_revision()
            if self.encoder_from is not None and stage in ("initial", "collect", "represent", "refit"):
                info = _on_main(self._given_encoder, stage)
            else:
                info = getattr(self, f"_stage_{stage}")(stage in redo)
            info.setdefault("wall_s", time.perf_counter() - t0)
            if not info.get("skipped"):  # a skipped stage reports what it was made with (its stage.json)
                info.setdefault("git_revision", rev)
            self._record(run, stage, info)
        return run

    def _given_encoder(self, stage: str) -> dict[str, Any]:
        """Stages 1-3 (and the refit round) with ``encoder_from``: nothing to train; the represent stage copies
        the encoder in.
        """
        if stage == "represent":
            enc = FrozenEncoder.load(self.encoder_from, camera=self.cfg.camera, variant=self.variant)
            self._with_features(enc).save(self.out_dir / "encoder")
        return {"skipped": True, "wall_s": 0.0, "encoder_from": str(self.encoder_from)}

    def _ppo(self, stage_cfg, encoder: FrozenEncoder, folder: Path, label: str, pool,
             curve_path: Path | None = None, memory_swap: float = 0.0,
             memory_hold: float = 0.0, memory_gain_range: tuple[float, float] | None = None,
             final: bool = False) -> dict[str, Any]:
        from .ppo import PPOTrainer

        cfg, plan = (self.final_cfg, self.final_eval_plan) if final else (self.cfg, self.eval_plan)
        trainer = PPOTrainer(cfg, stage_cfg, pool, encoder, folder, device=self.device,
                             seed=self.cfg.seed, eval_plan=plan, curve_path=curve_path,
                             memory_swap=memory_swap, memory_hold=memory_hold,
                             memory_gain_range=memory_gain_range)
        if trainer.iteration:
            self.log(f"{label}: resuming from iteration {trainer.iteration}")
        with progress_bar(self.progress) as bar:
            task = bar.add_task(label, total=stage_cfg.max_iterations, completed=trainer.iteration, info="")

            def show(i) -> None:
                ts = "-" if i.train_success is None else f"{i.train_success:.2f}"
                es = "-" if i.eval_success is None else f"{i.eval_success:.2f}"
                bar.update(task, completed=i.iteration, info=f"train success {ts}  eval {es}  {i.fps:,.0f} steps/s")

            summary = trainer.run(show)
        return {**summary, "actor": trainer.best_actor() if stage_cfg.select == "best" else trainer.actor()}

    # ------------------------------------------------------------------------------------------------------------------
    def _stage_initial(self, redo: bool) -> dict[str, Any]:
        folder = self.shared("initial")
        with _locked(self.shared_dir / f"{folder.name}.lock"):
            if (done := _on_main(_prepare, folder, redo)) is not None:
                return {**done, "skipped": True}
            cam, mem = self.cfg.camera, self.cfg.represent
            encoder = FrozenEncoder.random(cam.height_px, cam.width_px, cam.max_range_m, seed=self.cfg.seed,
                                           latent_dim=mem.vae.latent_dim, hidden_dim=mem.memory.hidden_dim,
                                           device=self.device)
            t0 = time.perf_counter()
            summary = self._ppo(self.cfg.train.initial, encoder, folder / "ppo", "stage 1/6 initial policy",
                                self.pool())
            actor = summary.pop("actor")

            def save() -> dict[str, Any]:
                encoder.save(folder / "encoder")
                actor.save(folder / "actor.pt", folder / "actor.json")
                self.log(f"initial policy: {summary['iterations']} iterations, eval success "
                         f"{summary['final_success_mean']:.2f} ({summary['wall_s'] / 60:.1f} min)")
                stop = self.cfg.train.initial.stop_success
                last_success = summary["final_success_mean"]  # None when the stage never evaluated
                reached = stop is None or last_success is None or last_success >= stop
                if not reached:
                    self.log(f"warning: stage 1 ended below its stop success {stop:.2f}; stage 2 records this "
                             f"weaker policy (longer, hovering episodes). A larger train.initial.max_iterations "
                             f"(in a new run folder) gives stage 1 more time.")
                return _finish(folder, {**summary, "folder": str(folder), "reached_stop_success": reached,
                                        "session_wall_s": time.perf_counter() - t0})

            return _on_main(save)

    def initial_policy(self) -> ActorPolicy:
        """The stage-1 policy (random frozen encoder + its actor)."""
        folder = self.shared("initial")
        enc = FrozenEncoder.load(folder / "encoder", camera=self.cfg.camera, device=self.device)
        return ActorPolicy(enc, Actor.load(folder / "actor.pt", folder / "actor.json", self.device), "initial")

    def _stage_collect(self, redo: bool) -> dict[str, Any]:
        return _on_main(self._collect, redo)

    def _collect(self, redo: bool) -> dict[str, Any]:
        tc = self.cfg.train
        return self._record_dataset("dataset", redo, policy=self.initial_policy, policy_name="initial",
                                    pool=tc.coverage.pool,
                                    world_cfg=self.cfg, episodes=tc.collect_episodes, label="stage 2/6 collect")

    def _record_dataset(self, name: str, redo: bool, *, policy: Callable[[], Any], policy_name: str,
                        pool: str, world_cfg: Config, episodes: int, label: str) -> dict[str, Any]:
        """Record the shared dataset ``name``: ``episodes`` episodes of ``policy()`` in the ``stage`` or ``final``
        pool with stage 2's coverage mix, raw and CA depth (rank 0 only).
        """
        from ..agent.manifest import camera_signature
        from ..represent.collision_aware import CollisionAwareProcessor
        from ..represent.dataset import DatasetWriter, collect
        from ..sim.world import World

        folder = self.shared(name)
        with _locked(self.shared_dir / f"{folder.name}.lock"):
            if redo and folder.exists():
                shutil.rmtree(folder)
            if (done := read_stage(folder)) is not None:
                return {**done, "skipped": True}
            if folder.exists():  # an interrupted recording: start it again
                shutil.rmtree(folder)
            t0 = time.perf_counter()
            cfg, tc = self.cfg, self.cfg.train
            scenes = self.final_pool() if pool == "final" else self.pool()
            world = World(world_cfg, scenes, num_envs=min(tc.collect_envs, episodes), device=self.device,
                          seed=cfg.seed + 1)
            ca = CollisionAwareProcessor(cfg.camera, cfg.represent.ca, self.device)
            writer = DatasetWriter(folder / "data", manifest_extra={
                "camera": camera_signature(cfg.camera), "config": to_dict(cfg), "policy": policy_name,
                "collect": {"envs": world.num_envs, "seed": cfg.seed, "preset": cfg.scene.preset,
                            "pool": pool}})
            with progress_bar(self.progress) as bar:
                task = bar.add_task(label, total=episodes, info="episodes")
                manifest = collect(world, policy(), ca, episodes=episodes, writer=writer,
                                   progress=lambda k: bar.advance(task, k), coverage=tc.coverage, seed=cfg.seed + 2,
                                   scan_bins=cfg.represent.memory.scan_bins)
            self.log(f"{name}: {manifest['episodes']} episodes, {manifest['frames']} frames, kinds "
                     f"{manifest['kinds']}")
            return _finish(folder, {"episodes": manifest["episodes"], "frames": manifest["frames"],
                                    "kinds": manifest["kinds"], "policy": policy_name,
                                    "folder": str(folder), "wall_s": time.perf_counter() - t0})

    def _stage_represent(self, redo: bool) -> dict[str, Any]:
        return _on_main(self._represent, redo)

    def _represent(self, redo: bool, refit: bool = False) -> dict[str, Any]:
        """Fit the variant's VAE (and LSTM) on stage 2's dataset, or with ``refit`` fine-tune them on the refit
        dataset at ``train.refit.lr_scale`` of the learning rates; save the encoder into the run folder.
        """
        from ..represent.dataset import load_dataset
        from ..represent.memory import load_memory
        from ..represent.training import train_memory, train_vae
        from ..represent.vae import load_vae

        info: dict[str, Any] = {}
        cfg = self.cfg
        ds = None
        first = [f"vae-{self.target}"] + ([f"lstm-{self.target}"] if self.uses_memory else [])
        names = [f"{n}-refit" for n in first] if refit else first
        for name, before in zip(names, first):
            folder = self.shared(name)
            with _locked(self.shared_dir / f"{folder.name}.lock"):
                if redo and folder.exists():
                    shutil.rmtree(folder)
                if (done := read_stage(folder)) is not None:
                    info[name] = {**done, "skipped": True}
                    continue
                if ds is None:
                    ds = load_dataset(self.shared("refit-dataset" if refit else "dataset") / "data")
                max_range = float(ds.manifest["camera"]["max_range_m"])
                target = ds.ca_m if self.target == "ca" else ds.raw_m
                vcfg, mcfg, init = cfg.represent.vae, cfg.represent.memory, None
                if refit:  # from the first round's weights, at a fraction of its learning rates
                    scale = cfg.train.refit.lr_scale
                    vcfg, mcfg = vcfg.finetuning(scale), mcfg.finetuning(scale)
                    path = self.shared(before) / ("vae.pt" if name.startswith("vae") else "memory.pt")
                    model = (load_vae if name.startswith("vae") else load_memory)(path)[0]
                    init = {k: v.contiguous() for k, v in model.state_dict().items()}
                t0 = time.perf_counter()
                if name.startswith("vae"):
                    metrics = train_vae(ds.raw_m, target, ds.episode, max_range, vcfg, folder,
                                        device=self.device, seed=cfg.seed, progress=self.progress,
                                        meta_extra={"target": self.target, "seed": cfg.seed,
                                                    "camera_profile": cfg.camera.profile}, init_state_dict=init)
                else:
                    metrics = train_memory(ds.raw_m, target, ds.episode, ds.step, self.shared(names[0]) / "vae.pt",
                                           max_range, mcfg, folder, device=self.device,
                                           seed=cfg.seed, progress=self.progress,
                                           val_fraction=cfg.represent.vae.val_fraction, init_state_dict=init,
                                           scan_m=ds.scan_m if mcfg.scan_bins else None,
                                           state=ds.state if mcfg.ego_motion else None)
                metrics["wall_s"] = time.perf_counter() - t0
                self.log(f"{name}: held-out loss {metrics['best_val_loss']:.2f} after {metrics['epochs']} epochs "
                         f"({metrics['wall_s'] / 60:.1f} min)")
                info[name] = _finish(folder, metrics)
        info["wall_s"] = sum(float(info[n]["wall_s"]) for n in names)  # what the artifacts took, shared or not
        info["skipped"] = all(info[n].get("skipped") for n in names)
        info["git_revision"] = ",".join(dict.fromkeys(str(info[n].get("git_revision")) for n in names))
        self.encoder(refit=refit).save(self.out_dir / "encoder")
        return info

    def _stage_refit(self, redo: bool) -> dict[str, Any]:
        """The optional refit round: the source run (every rank: its PPO stages are distributed), then on rank 0
        its flights recorded and the variant's representation fine-tuned on them.
        """
        refit = self.cfg.train.refit
        if refit.source is None:
            return {"skipped": True, "off": True, "wall_s": 0.0}
        source = self._refit_source()
        info = _on_main(self._refit, redo)
        info["source"] = source
        info["wall_s"] = sum(float(x.get("wall_s", 0.0)) for x in (source, info["dataset"], info["fit"]))
        info["skipped"] = all(x.get("skipped") for x in (source, info["dataset"], info["fit"]))
        return info

    def _refit_source(self) -> dict[str, Any]:
        """Train (or find) the refit round's source: a whole run of ``train.refit.source`` without the refit
        round, in the shared folder, exported into its ``policy/``.
        """
        folder, variant = self.shared("source"), self.cfg.train.refit.source
        with _locked(self.shared_dir / f"{folder.name}.lock"):
            if (done := _on_main(read_stage, folder)) is not None:
                return {**done, "skipped": True}
            t0 = time.perf_counter()
            self.log(f"refit: training its source, a {variant} run, in {folder}")
            inner = Pipeline(without_refit(self.cfg), variant, folder, export_dir=folder / "policy",
                             shared_dir=self.shared_dir, device=self.device, progress=self.progress, log=self.log)
            # the same configuration but for the refit round: the same pools and periodic evaluations
            inner._pool, inner._final_pool = self._pool, self._final_pool
            inner._eval_plan, inner._final_eval_plan = self._eval_plan, self._final_eval_plan
            run = inner.run()
            stages = {s: float(run["stages"][s]["wall_s"]) for s in STAGES if s in run["stages"]}
            return _on_main(_finish, folder, {"variant": variant, "policy": str(folder / "policy"),
                                              "stage_wall_s": stages, "wall_s": time.perf_counter() - t0})

    def _refit(self, redo: bool) -> dict[str, Any]:
        from ..agent.loading import load_policy

        policy_dir = self.shared("source") / "policy"
        dataset = self._record_dataset(
            "refit-dataset", redo, policy=lambda: load_policy(str(policy_dir), self.final_cfg, self.device),
            policy_name=str(policy_dir), pool="final", world_cfg=self.final_cfg,
            episodes=self.cfg.train.refit.episodes, label=f"refit: collect ({self.cfg.train.refit.source})")
        return {"dataset": dataset, "fit": self._represent(redo, refit=True)}

    def encoder(self, refit: bool = False) -> FrozenEncoder:
        """The variant's frozen encoder, from the shared VAE (and LSTM) checkpoints (``refit``: the refit
        round's).
        """
        suffix = "-refit" if refit else ""
        vae = self.shared(f"vae-{self.target}{suffix}") / "vae.pt"
        mem = self.shared(f"lstm-{self.target}{suffix}") / "memory.pt" if self.uses_memory else None
        return self._with_features(FrozenEncoder.from_checkpoints(vae, mem, variant=self.variant, device=self.device))

    def _with_features(self, encoder: FrozenEncoder) -> FrozenEncoder:
        """``encoder`` handing the actor ``train.memory_features`` (memory variants; the others keep theirs)."""
        return encoder.with_memory_features(self.cfg.train.memory_features) if self.uses_memory else encoder

    def _stage_final(self, redo: bool) -> dict[str, Any]:
        folder = self.out_dir / "final"
        done = _on_main(_prepare, folder, redo)
        if done is not None and (done["iterations"] >= self.cfg.train.final.max_iterations or done["stopped_early"]):
            return {**done, "skipped": True}
        encoder = FrozenEncoder.load(self.out_dir / "encoder", camera=self.cfg.camera, variant=self.variant,
                                     device=self.device)
        summary = self._ppo(self.cfg.train.final, encoder, folder, f"stage 4/6 final policy ({self.variant})",
                            self.final_pool(), curve_path=self.out_dir / "curve.csv",  # kept current meanwhile
                            memory_swap=self.cfg.train.memory_swap, memory_hold=self.cfg.train.memory_hold,
                            memory_gain_range=self.cfg.train.memory_gain_range, final=True)
        actor = summary.pop("actor")

        def save() -> dict[str, Any]:
            actor.save(folder / "actor.pt", folder / "actor.json")
            self.log(f"final policy: {summary['iterations']} iterations, eval success "
                     f"{summary['final_success_mean']:.2f} ({summary['wall_s'] / 60:.1f} min)")
            return _finish(folder, summary)

        return _on_main(save)

    def _stage_calibrate(self, redo: bool) -> dict[str, Any]:
        return _on_main(self._calibrate, redo)

    def _calibrate(self, redo: bool) -> dict[str, Any]:
        """Fly the final actor at each memory gain (resumable per gain); redone when the actor or the settings
        change (``calibrate/stage.json`` holds their key).
        """
        from .calibrate import calibrate, calibration_key, flights_per_gain, gain_label, gains_to_fly

        folder, settings = self.out_dir / "calibrate", self.cfg.train.calibrate
        encoder = FrozenEncoder.load(self.out_dir / "encoder", camera=self.cfg.camera, variant=self.variant,
                                     device=self.device)
        actor = Actor.load(self.out_dir / "final" / "actor.pt", self.out_dir / "final" / "actor.json", self.device)
        key = calibration_key(actor, settings, self.cfg.seed + settings.seed)
        flights_key = calibration_key(actor, settings, self.cfg.seed + settings.seed, flights_only=True)
        if redo and folder.exists():
            shutil.rmtree(folder)
        if (done := read_stage(folder)) is not None and done.get("key") == key:
            return {**done, "skipped": True}
        progress_file = folder / "gains.json"
        saved = json.loads(progress_file.read_text()) if progress_file.is_file() else {}
        flown = ({float(g): int(f) for g, f in saved.get("failures", {}).items()}
                 if saved.get("key") == flights_key else {})  # counts stay valid when only the gain list changes
        if flown:
            self.log(f"calibrate: resuming, gains {', '.join(f'{g:g}' for g in flown)} already flown")
        folder.mkdir(parents=True, exist_ok=True)
        with progress_bar(self.progress) as bar:
            task = bar.add_task(f"stage 5/6 calibrate ({self.variant})", info="",
                                total=flights_per_gain(settings) * len(gains_to_fly(encoder, settings, flown)))

            def on_gain(gain: float, failures: int, _wall_s: float) -> None:
                flown[gain] = failures
                atomic_write_text(progress_file, json.dumps(
                    {"key": flights_key, "failures": {gain_label(g): f for g, f in flown.items()}}, indent=2) + "\n")

            result = calibrate(encoder, actor, self.final_cfg, device=self.device, done=flown, on_gain=on_gain,
                               progress=lambda _, k: bar.advance(task, k), log=self.log)
        self.log(f"calibrate: memory gain {result['gain']:g}" + (f" ({result['reason']})" if "reason" in result
                                                                 else ""))
        return _finish(folder, {**result, "key": key})

    def _stage_export(self, redo: bool) -> dict[str, Any]:
        return _on_main(self._export)

    def _export(self) -> dict[str, Any]:
        from .calibrate import applied_calibration
        from .export import export_policy

        t0 = time.perf_counter()
        run = json.loads(self.run_file.read_text())
        folder = self.out_dir / "final"
        encoder = FrozenEncoder.load(self.out_dir / "encoder", camera=self.cfg.camera, variant=self.variant)
        actor, calibration = applied_calibration(encoder, Actor.load(folder / "actor.pt", folder / "actor.json"),
                                                 run["stages"].get("calibrate"))
        ran = [s for s in STAGES if s in run["stages"] and not run["stages"][s].get("off")]  # not the round off
        timings = {s: float(run["stages"][s]["wall_s"]) for s in ran}
        revisions = {s: run["stages"][s].get("git_revision") for s in ran}
        report = export_policy(self.export_dir, encoder, actor, self.cfg, variant=self.variant,
                               curve=self.out_dir / "curve.csv", stage_wall_s=timings,
                               git_revisions={"run": run.get("git_revision"), **revisions},
                               summary={k: v for k, v in run["stages"]["final"].items() if k != "skipped"},
                               calibration=calibration)
        self.log(f"exported {self.export_dir} (ONNX max |torch - onnx| = {report['onnx_max_abs_diff']:.2e})")
        return {**report, "wall_s": time.perf_counter() - t0}


def _on_main(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` on rank 0, its result (or its exception) on every rank."""
    if not distributed.current().distributed:
        return fn(*args)
    outcome: tuple[bool, Any] = (True, None)
    error: Exception | None = None
    if distributed.current().main:
        try:
            outcome = (True, fn(*args))
        except Exception as exc:
            error, outcome = exc, (False, f"{type(exc).__name__}: {exc}")  # a string always pickles
    ok, value = distributed.broadcast(outcome)
    if error is not None:
        raise error
    if not ok:
        raise RuntimeError(f"rank 0 failed: {value}")
    return value


def _prepare(folder: Path, redo: bool) -> dict[str, Any] | None:
    """Remove ``folder`` to redo its stage; its ``stage.json`` if the stage is complete, else None."""
    if redo and folder.exists():
        shutil.rmtree(folder)
    return read_stage(folder)

