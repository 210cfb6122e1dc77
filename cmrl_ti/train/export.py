"""Export a trained variant to a policy folder (``cmrl_ti.agent`` reads it).

A policy folder (``policies/<variant>/``) holds what evaluation, the dashboard and deployment need, nothing else:

- ``encoder/encoder.pt`` + ``encoder.json``: the frozen VAE encoder (and LSTM), with a content hash;
- ``actor.pt`` + ``actor.json``: the actor (observation normaliser + MLP), with a content hash;
- ``policy.onnx``: depth + state (+ LSTM state) -> action (+ new LSTM state), for onnxruntime at deployment;
- ``config.yaml``: the full configuration of the run; ``curve.csv``: the training curve;
- ``manifest.json``: sha256 of every file, variant, profile, git revision (of the run and of each stage), seed,
  the wall-clock time of every stage, the machine, the final evaluation, the memory calibration and the
  ONNX check
  (``cmrl_ti/agent/manifest.py`` verifies it on load).

The ONNX graph is :class:`cmrl_ti.agent.onnx.ControllerGraph`. The export replays recorded inputs of a real flight
through torch and onnxruntime, carrying the LSTM state, and refuses to write a folder whose outputs differ by
more than 1e-4.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..agent.actor import Actor, ActorPolicy
from ..agent.manifest import write_manifest
from ..agent.onnx import ONNX_FILE, ControllerGraph, OnnxPolicy
from ..config import Config
from ..config.io import save_yaml
from ..represent.encoder import FrozenEncoder

ONNX_TOLERANCE = 1e-4
FILES = ("encoder/encoder.pt", "encoder/encoder.json", "actor.pt", "actor.json", ONNX_FILE, "config.yaml",
         "curve.csv")


def git_revision() -> str | None:
    """The source tree's git commit (None outside a checkout); ``+dirty`` when tracked files changed."""
    rev = _git("rev-parse", "HEAD")
    if rev and _git("status", "--porcelain", "--untracked-files=no"):
        rev += "+dirty"
    return rev


def _git(*args: str) -> str | None:
    try:
        here = Path(__file__).resolve().parent
        return subprocess.run(["git", *args], cwd=here, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def machine() -> dict[str, Any]:
    """Where the policy was trained: host OS, CPU, core count, torch and GPU."""
    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def record_inputs(cfg: Config, encoder: FrozenEncoder, actor: Actor, steps: int = 40, flights: int = 4,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (T, B, H, W) and state (T, B, 14) of ``flights`` nominal flights under the policy itself."""
    from ..sim.plans import plan_for_scene
    from ..sim.scene import generate_scene
    from ..sim.scene_batch import pack_scenes
    from ..sim.world import World
    from ..task import rollout

    preset = cfg.scene.preset
    scene = generate_scene(preset, cfg.scene.resolved_radius_m, seed, arena=cfg.arena,
                           body_radius_m=cfg.airframe.body_radius_m)
    plan = plan_for_scene(scene, cfg, flights=flights, seed=seed)
    world = World(cfg, pack_scenes([scene]), num_envs=flights, seed=seed)
    world.reset(start_m=torch.as_tensor(plan.start_m, dtype=torch.float32),
                goal_m=torch.as_tensor(plan.goal_m, dtype=torch.float32))
    policy = ActorPolicy(encoder.fresh(), actor)  # CPU modules (export_policy made them so)
    depth, state = [], []
    for _ in range(steps):
        st = rollout.step(world, policy)
        depth.append(st.depth_m.numpy().copy())
        state.append(st.state.numpy().copy())
    return np.stack(depth), np.stack(state)


def verify_onnx(path: str | Path, encoder: FrozenEncoder, actor: Actor, depth: np.ndarray,
                state: np.ndarray) -> float:
    """Max |torch - onnxruntime| over actions and LSTM states of a recorded sequence (state carried)."""
    runner = OnnxPolicy(path)
    model = ControllerGraph(encoder, actor).cpu().eval()
    b = depth.shape[1]
    hc = [] if encoder.memory is None else [torch.zeros(1, b, encoder.memory.hidden_dim)] * 2
    worst = 0.0
    for t in range(depth.shape[0]):
        with torch.no_grad():
            ref = model(torch.from_numpy(depth[t]), torch.from_numpy(state[t]), *hc)
        got = runner.run(depth[t], state[t])
        for r, g in zip(ref, got):
            worst = max(worst, float(np.abs(r.numpy() - g).max()))
        hc = [torch.from_numpy(g) for g in got[1:]]
    return worst


def export_onnx(path: str | Path, encoder: FrozenEncoder, actor: Actor) -> None:
    """Write the controller graph (dynamic batch) to ``path``."""
    model = ControllerGraph(encoder, actor).cpu().eval()
    h, w = encoder.height_px, encoder.width_px
    args: tuple[torch.Tensor, ...] = (torch.full((2, h, w), 5.0), torch.zeros(2, 14))
    names_in, names_out = ["depth_m", "state"], ["action"]
    axes: dict[str, dict[int, str]] = {"depth_m": {0: "batch"}, "state": {0: "batch"}, "action": {0: "batch"}}
    if encoder.memory is not None:
        z = torch.zeros(1, 2, encoder.memory.hidden_dim)
        args += (z, z.clone())
        names_in += ["h", "c"]
        names_out += ["h_out", "c_out"]
        axes.update({k: {1: "batch"} for k in ("h", "c", "h_out", "c_out")})
    with torch.no_grad(), warnings.catch_warnings():
        # torch warns about LSTM batch sizes unless h0 / c0 are graph inputs; here they are.
        warnings.filterwarnings("ignore", message=".*LSTM.*", category=UserWarning)
        torch.onnx.export(model, args, str(path), input_names=names_in, output_names=names_out,
                          dynamic_axes=axes, opset_version=18, dynamo=False)


def export_policy(out_dir: str | Path, encoder: FrozenEncoder, actor: Actor, cfg: Config, *, variant: str,
                  curve: str | Path, stage_wall_s: dict[str, float], summary: dict[str, Any],
                  git_revisions: dict[str, str | None] | None = None,
                  calibration: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write the policy folder ``out_dir`` (replacing it whole, never half-written). Returns the ONNX check.

    ``calibration`` is the calibrate stage's record (``train/calibrate.py``; the gain is already in ``actor``).
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    encoder = FrozenEncoder(encoder.vae.cpu(), None if encoder.memory is None else encoder.memory.cpu(),
                            variant=encoder.variant, max_range_m=encoder.max_range_m,
                            horizon_steps=encoder.horizon_steps, memory_features=encoder.memory_features)
    actor = actor.cpu().eval()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        encoder.save(tmp / "encoder")
        actor.save(tmp / "actor.pt", tmp / "actor.json")
        save_yaml(cfg, tmp / "config.yaml")
        shutil.copyfile(curve, tmp / "curve.csv")
        export_onnx(tmp / ONNX_FILE, encoder, actor)
        depth, state = record_inputs(cfg, encoder, actor, seed=cfg.seed)
        diff = verify_onnx(tmp / ONNX_FILE, encoder, actor, depth, state)
        if not diff <= ONNX_TOLERANCE:
            raise RuntimeError(f"ONNX export differs from torch by {diff:.2e} (> {ONNX_TOLERANCE:g}); not exported")
        report = {"onnx_max_abs_diff": diff, "onnx_check_steps": int(depth.shape[0]),
                  "onnx_check_flights": int(depth.shape[1])}
        write_manifest(tmp, name=variant, kind="actor", camera=cfg.camera, files=list(FILES),
                       params={"encoder": "encoder", "actor": "actor.pt", "actor_config": "actor.json",
                               "onnx": ONNX_FILE},
                       variant=variant, profile=cfg.camera.profile,
                       git_revision=(git_revisions or {}).get("run") or git_revision(),
                       stage_git_revisions=git_revisions or {}, seed=cfg.seed,
                       stage_wall_s=stage_wall_s, machine=machine(), training=summary, onnx_check=report,
                       **({} if calibration is None else {"calibration": calibration}))
        old = out_dir.with_name(f".{out_dir.name}.old")
        if out_dir.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out_dir, old)
        os.replace(tmp, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report

