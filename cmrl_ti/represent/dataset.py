"""Depth-sequence datasets: episodes recorded from parallel environments, stored as compressed shards.

Layout of a dataset folder::

    manifest.json        {"format": "cmrl-dataset/1", "frames", "episodes", "shards": [{"file", "frames",
                          "episodes", "sha256"}], "camera", "config", "policy", "collect": {...}}
    shard-00000.npz      one or more whole episodes, frames in time order

Each shard holds, for T frames: ``raw_mm`` and ``ca_mm`` (T, H, W) uint16 depth in millimetres (0 = invalid, as
real cameras report), ``state`` (T, 14) float32, ``action`` (T, 4) float32 (the action taken after the frame),
``done`` (T,) bool (last frame of its episode), ``episode`` (T,) int64, ``step`` (T,) int32 (index in its
episode) and ``scene_seed`` (T,) int64. Frame t of an episode is what the camera saw before action t. A dataset
collected with ``scan_bins`` also holds ``scan_m`` (T, bins) float32: the ground-truth range scan around the
drone at each frame (``sim/scan.py``), a target of the memory's optional scan head.

Writes are atomic: a shard is written to a temporary name and renamed, and the manifest (rewritten the same
way after every shard) lists only complete shards with their sha256, so a run killed at any moment leaves a
dataset that loads, without the shard that was being written; loading refuses a listed shard whose hash does
not match.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..fileio import atomic_write, atomic_write_text, sha256_file
from ..sim.frames import depth_from_mm, depth_to_mm

DATASET_FORMAT = "cmrl-dataset/1"
MANIFEST = "manifest.json"


def split_by_episode(episode: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Held-out split of whole episodes: ``(train_episode_ids, val_episode_ids)``, sorted.

    At least one episode goes to each side; raises ``ValueError`` with fewer than two episodes.
    """
    ids = np.unique(episode)
    if ids.size < 2:
        raise ValueError(f"need at least 2 episodes to hold one out for validation, got {ids.size}")
    n_val = min(max(1, round(val_fraction * ids.size)), ids.size - 1)
    perm = np.random.default_rng(seed).permutation(ids)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


@dataclass
class DepthDataset:
    """A loaded dataset: arrays over all frames, episodes contiguous and in time order."""

    raw_m: np.ndarray
    """Raw depth. Shape: (T, H, W), float32 metres (0 = invalid)."""
    ca_m: np.ndarray
    """Collision-aware depth. Shape: (T, H, W), float32 metres."""
    state: np.ndarray
    """Shape: (T, 14)."""
    action: np.ndarray
    """Shape: (T, 4)."""
    done: np.ndarray
    """Shape: (T,), bool."""
    episode: np.ndarray
    """Shape: (T,), int64."""
    step: np.ndarray
    """Shape: (T,), int32."""
    scene_seed: np.ndarray
    """Shape: (T,), int64."""
    manifest: dict[str, Any]
    scan_m: np.ndarray | None = None
    """Range scan around the drone at each frame (``sim/scan.py``), or None. Shape: (T, bins), float32 metres."""

    @property
    def frames(self) -> int:
        """Number of frames T."""
        return len(self.step)

    @property
    def episodes(self) -> int:
        """Number of distinct episodes."""
        return len(np.unique(self.episode))


class DatasetWriter:
    """Buffers whole episodes and writes them in shards of about ``frames_per_shard`` frames."""

    def __init__(self, out_dir: str | Path, *, manifest_extra: dict[str, Any], frames_per_shard: int = 2000) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if (self.out_dir / MANIFEST).exists():
            raise FileExistsError(f"{self.out_dir} already holds a dataset; choose another --out or remove it")
        self.frames_per_shard = frames_per_shard
        self.manifest: dict[str, Any] = {"format": DATASET_FORMAT, "frames": 0, "episodes": 0, "shards": [],
                                         **manifest_extra}
        self._buffer: list[dict[str, np.ndarray]] = []
        self._buffered = 0
        self._next_episode = 0
        self._write_manifest()

    def add_episode(self, raw_m: np.ndarray, ca_m: np.ndarray, state: np.ndarray, action: np.ndarray,
                    scene_seed: int, scan_m: np.ndarray | None = None) -> None:
        """Queue one episode (T frames; ``scan_m`` (T, bins) or None, the same for every episode of a
        dataset); flushes a shard when enough frames are buffered.
        """
        t = len(raw_m)
        done = np.zeros(t, bool)
        done[-1] = True
        self._buffer.append({"raw_mm": depth_to_mm(raw_m), "ca_mm": depth_to_mm(ca_m),
                             "state": np.asarray(state, np.float32),
                             "action": np.asarray(action, np.float32), "done": done,
                             "episode": np.full(t, self._next_episode, np.int64),
                             "step": np.arange(t, dtype=np.int32), "scene_seed": np.full(t, scene_seed, np.int64),
                             **({} if scan_m is None else {"scan_m": np.asarray(scan_m, np.float32)})})
        self._next_episode += 1
        self._buffered += t
        if self._buffered >= self.frames_per_shard:
            self.flush()

    def flush(self) -> None:
        """Write the buffered episodes as one shard and update the manifest."""
        if not self._buffer:
            return
        arrays = {k: np.concatenate([e[k] for e in self._buffer]) for k in self._buffer[0]}
        name = f"shard-{len(self.manifest['shards']):05d}.npz"
        path = self.out_dir / name
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))
        self.manifest["shards"].append({"file": name, "frames": len(arrays["step"]),
                                        "episodes": len(self._buffer), "sha256": sha256_file(path)})
        self.manifest["frames"] += len(arrays["step"])
        self.manifest["episodes"] += len(self._buffer)
        self._buffer, self._buffered = [], 0
        self._write_manifest()

    def close(self) -> dict[str, Any]:
        """Flush what is left, write the manifest and return it."""
        self.flush()
        self._write_manifest()
        return self.manifest

    def _write_manifest(self) -> None:
        text = json.dumps(self.manifest, indent=2, sort_keys=True) + "\n"
        atomic_write_text(self.out_dir / MANIFEST, text)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of a dataset folder (validated format)."""
    folder = Path(path)
    mpath = folder / MANIFEST
    if not mpath.is_file():
        raise FileNotFoundError(f"{folder} is not a dataset: no {MANIFEST} (make one with `cmrl dataset collect`)")
    manifest = json.loads(mpath.read_text())
    if manifest.get("format") != DATASET_FORMAT:
        raise ValueError(f"{mpath}: \"format\" must be {DATASET_FORMAT!r}, got {manifest.get('format')!r}")
    return manifest


def load_dataset(path: str | Path, *, verify: bool = True) -> DepthDataset:
    """Load every shard listed in the manifest (checking each one's sha256 when ``verify``)."""
    folder = Path(path)
    manifest = read_manifest(folder)
    if not manifest["shards"]:
        raise ValueError(f"{folder}: the dataset has no complete shard yet")
    parts = []
    for shard in manifest["shards"]:
        f = folder / shard["file"]
        if verify and (not f.is_file() or sha256_file(f) != shard["sha256"]):
            raise ValueError(f"{f}: missing or fails its sha256 check (truncated or modified shard)")
        with np.load(f) as z:
            parts.append({k: z[k] for k in z.files})
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return DepthDataset(raw_m=depth_from_mm(cat["raw_mm"]), ca_m=depth_from_mm(cat["ca_mm"]), state=cat["state"],
                        action=cat["action"], done=cat["done"], episode=cat["episode"], step=cat["step"],
                        scene_seed=cat["scene_seed"], manifest=manifest, scan_m=cat.get("scan_m"))


EPISODE_KINDS = ("plain", "noisy", "yaw", "wall")
"""Kinds of recorded episodes (see ``config/train.py:CoverageConfig``)."""


def episode_kinds(episodes: int, coverage, seed: int = 0) -> list[str]:
    """The kind of each of ``episodes`` episodes: ``round(fraction x episodes)`` of each non-plain kind, the rest
    plain, in a seeded random order (so that every kind is spread over the recording). ``coverage`` None:
    all plain.
    """
    if coverage is None:
        return ["plain"] * episodes
    counts = {k: round(getattr(coverage, f"{k}_fraction") * episodes) for k in EPISODE_KINDS[1:]}
    kinds = [k for k, n in counts.items() for _ in range(n)][:episodes]
    kinds += ["plain"] * (episodes - len(kinds))
    return [kinds[i] for i in np.random.default_rng(seed).permutation(episodes)]


def _start_kind(world, env_ids: torch.Tensor, kinds: list[str], coverage) -> None:
    """Reset ``env_ids`` as episodes of ``kinds`` (one each): wall endpoints, or a yaw offset after the reset."""
    if len(env_ids) == 0:
        return
    wall = torch.tensor([k == "wall" for k in kinds], device=world.device)
    world.reset(env_ids)
    if bool(wall.any()):
        ids = env_ids[wall]
        start, goal = world.sample_endpoints(world.env_scene[ids].long(), x_band_m=coverage.wall_band_m)
        world.reset(ids, world.env_scene[ids].long(), start_m=start, goal_m=goal)
    yaw = torch.tensor([k == "yaw" for k in kinds], device=world.device)
    if bool(yaw.any()):
        ids = env_ids[yaw]
        u = torch.rand((len(ids),), generator=world.generator, device=world.device) * 2 - 1
        world.euler_rad[ids, 2] += u * float(np.radians(coverage.yaw_offset_max_deg))


def collect(world, policy, ca, *, episodes: int, writer: DatasetWriter, max_steps: int | None = None,
            progress: Callable[[int], None] | None = None, coverage=None, seed: int = 0,
            scan_bins: int = 0) -> dict[str, Any]:
    """Record ``episodes`` whole episodes from the parallel environments of ``world``.

    Exactly ``episodes`` episodes are started and every one is flown to its end (no new episode starts once
    that many have), so long, successful flights are not under-represented against early failures.

    Args:
        world: A :class:`cmrl_ti.sim.world.World` (its episodes restart as they end).
        policy: Depth + state -> actions (see :class:`cmrl_ti.agent.base.Policy`).
        ca: Collision-aware processor, ``ca(depth_m (N, H, W)) -> (N, H, W)``.
        episodes: Episodes to record.
        writer: Destination.
        max_steps: Episode time limit in steps (default: the configuration's).
        progress: Called with 1 for every recorded episode.
        coverage: A ``CoverageConfig`` (the mix of episode kinds, :func:`episode_kinds`), or None: the
            policy's own flights only. The manifest (returned and written) counts the kinds under ``"kinds"``.
        seed: Seed of the kinds' order and of the action noise.
        scan_bins: With a positive count, each frame also records the range scan around the drone
            (:func:`cmrl_ti.sim.scan.world_scan_m` at the camera's range) as ``scan_m``.
    """
    from ..sim.scan import world_scan_m
    from ..task import rollout

    cfg = world.cfg
    n = world.num_envs
    limit = int(max_steps or cfg.max_episode_steps)
    kinds = episode_kinds(episodes, coverage, seed)
    noise_gen = torch.Generator(device=world.device).manual_seed(seed + 1)
    world.reset()
    active = torch.arange(n, device=world.device) < episodes
    started = int(active.sum())
    env_kind = kinds[:started] + ["plain"] * (n - started)
    _start_kind(world, torch.arange(started, device=world.device), env_kind[:started], coverage)
    if hasattr(policy, "reset"):
        policy.reset(torch.ones(n, dtype=torch.bool, device=world.device))
    noisy = torch.tensor([k == "noisy" for k in env_kind], device=world.device)
    noise_std = float(coverage.action_noise_std) if coverage is not None else 0.0
    kind_counts = {k: 0 for k in EPISODE_KINDS}
    fields = ("raw", "ca", "state", "action", "scan")
    buffers: list[dict[str, list]] = [{k: [] for k in fields} for _ in range(n)]
    recorded = 0

    def explore(actions: torch.Tensor) -> torch.Tensor:
        if noise_std > 0 and bool(noisy.any()):
            eps = torch.randn(actions.shape, generator=noise_gen, device=world.device) * noise_std
            actions = torch.where(noisy[:, None], (actions + eps).clamp(-1.0, 1.0), actions)
        return actions

    while recorded < episodes:
        scan_np = None
        if scan_bins > 0:  # the pose the frame below is rendered from (rollout.step renders before it moves)
            scan_np = world_scan_m(world, bins=scan_bins, max_range_m=cfg.camera.max_range_m).cpu().numpy()
        st = rollout.step(world, policy, active=active, perturb=explore)
        raw_np, ca_np = st.depth_m.cpu().numpy(), ca(st.depth_m).cpu().numpy()
        st_np, act_np = st.state.cpu().numpy(), st.actions.detach().cpu().numpy()
        for e in active.nonzero().flatten().tolist():
            b = buffers[e]
            b["raw"].append(raw_np[e].copy())
            b["ca"].append(ca_np[e].copy())
            b["state"].append(st_np[e].copy())
            b["action"].append(act_np[e].copy())
            if scan_np is not None:
                b["scan"].append(scan_np[e].copy())
        lengths = torch.tensor([len(b["raw"]) for b in buffers], device=world.device)
        ended = active & (rollout.classify(st.event, lengths >= limit) != rollout.FLYING)
        ids = ended.nonzero().flatten()
        for e in ids.tolist():
            b = buffers[e]
            scene_seed = int(world.scenes.scenes[int(world.env_scene[e])].seed) if world.scenes.scenes else 0
            writer.add_episode(np.stack(b["raw"]), np.stack(b["ca"]), np.stack(b["state"]), np.stack(b["action"]),
                               scene_seed, np.stack(b["scan"]) if scan_np is not None else None)
            recorded += 1
            kind_counts[env_kind[e]] += 1
            if progress is not None:
                progress(1)
            buffers[e] = {k: [] for k in fields}
        if len(ids):
            restart = ids[: max(0, episodes - started)]
            new_kinds = kinds[started:started + len(restart)]
            started += len(restart)
            active[ids] = False
            active[restart] = True
            for e, k in zip(restart.tolist(), new_kinds):
                env_kind[e] = k
                noisy[e] = k == "noisy"
            _start_kind(world, restart, new_kinds, coverage)
            if hasattr(policy, "reset"):
                mask = torch.zeros(n, dtype=torch.bool, device=world.device)
                mask[restart] = True
                policy.reset(mask)
    writer.manifest["kinds"] = kind_counts  # recorded in manifest.json too
    return writer.close()
