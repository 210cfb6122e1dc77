"""Depth-sequence datasets: shards round-trip, atomic writes survive a kill, collection records whole episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmrl_ti.represent import dataset as ds_mod
from cmrl_ti.represent.dataset import DatasetWriter, collect, load_dataset, read_manifest


def episode(t, h=8, w=8, seed=0):
    rng = np.random.default_rng(seed)
    raw = rng.uniform(0.3, 10.0, (t, h, w)).astype(np.float32)
    raw[:, 0, 0] = 0.0  # an invalid pixel stays invalid
    return raw, raw - 0.15, rng.normal(size=(t, 14)).astype(np.float32), rng.uniform(-1, 1, (t, 4)).astype(np.float32)


def test_shards_round_trip_in_millimetres(tmp_path):
    w = DatasetWriter(tmp_path / "d", manifest_extra={"camera": {}}, frames_per_shard=10)
    eps = [episode(t, seed=t) for t in (7, 5, 12)]
    for k, e in enumerate(eps):
        w.add_episode(*e, scene_seed=100 + k)
    manifest = w.close()
    assert manifest["frames"] == 24 and manifest["episodes"] == 3 and len(manifest["shards"]) == 2
    ds = load_dataset(tmp_path / "d")
    assert ds.frames == 24 and ds.episodes == 3
    raw = np.concatenate([e[0] for e in eps])
    assert np.abs(ds.raw_m - raw).max() <= 0.0005 + 1e-6
    assert (ds.raw_m[:, 0, 0] == 0).all()
    assert ds.step.tolist() == list(range(7)) + list(range(5)) + list(range(12))
    assert ds.episode.tolist() == [0] * 7 + [1] * 5 + [2] * 12
    assert np.flatnonzero(ds.done).tolist() == [6, 11, 23]
    assert ds.scene_seed.tolist() == [100] * 7 + [101] * 5 + [102] * 12
    with pytest.raises(FileExistsError):
        DatasetWriter(tmp_path / "d", manifest_extra={})


def test_killed_shard_write_leaves_the_dataset_loadable(tmp_path, monkeypatch):
    w = DatasetWriter(tmp_path / "d", manifest_extra={}, frames_per_shard=5)
    w.add_episode(*episode(6), scene_seed=1)          # first shard written
    real = np.savez_compressed

    def dies_halfway(f, **arrays):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(ds_mod.np, "savez_compressed", dies_halfway)
    with pytest.raises(KeyboardInterrupt):
        w.add_episode(*episode(6, seed=2), scene_seed=2)
    monkeypatch.setattr(ds_mod.np, "savez_compressed", real)
    assert [p.name for p in (tmp_path / "d").iterdir() if p.name.startswith(".")] == []  # no temp left behind
    ds = load_dataset(tmp_path / "d")
    assert ds.frames == 6 and ds.episodes == 1
    # A listed shard that was truncated afterwards is refused, not half-read.
    shard = tmp_path / "d" / read_manifest(tmp_path / "d")["shards"][0]["file"]
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(ValueError, match="sha256"):
        load_dataset(tmp_path / "d")


def test_manifest_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="cmrl dataset collect"):
        load_dataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format"):
        load_dataset(tmp_path)


def test_collect_records_whole_episodes(rt, tmp_path):
    from cmrl_ti.baselines.reactive import ReactiveController
    from cmrl_ti.config import Config, EpisodeConfig
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(episode=EpisodeConfig(max_episode_s=4.0), num_envs=4)
    world = World(cfg, pack_scenes(generate_pool(cfg, 2, 0)))
    writer = DatasetWriter(tmp_path / "d", manifest_extra={"camera": {"max_range_m": 10.0}}, frames_per_shard=50)
    manifest = collect(world, ReactiveController(cfg), lambda d: (d - 0.15).clamp_min(0), episodes=6, writer=writer)
    ds = load_dataset(tmp_path / "d")
    assert manifest["episodes"] == ds.episodes == 6
    assert ds.raw_m.shape[1:] == (64, 64) and ds.state.shape[1] == 14 and ds.action.shape[1] == 4
    for e in np.unique(ds.episode):
        steps = ds.step[ds.episode == e]
        assert steps.tolist() == list(range(len(steps)))       # contiguous, in time order
        assert ds.done[ds.episode == e].tolist() == [False] * (len(steps) - 1) + [True]
        assert len(steps) <= 40
    # Frame 0 of an episode is the start view: the drone is at rest.
    first = ds.step == 0
    assert np.allclose(ds.state[first][:, 5:8], 0.0)
    assert np.allclose(ds.ca_m, np.clip(ds.raw_m - 0.15, 0, None), atol=1.5e-3)
    assert set(ds.scene_seed.tolist()) <= {s.seed for s in world.scenes.scenes}



def test_episode_kinds_follow_the_fractions():
    from cmrl_ti.config.train import CoverageConfig
    from cmrl_ti.represent.dataset import episode_kinds

    kinds = episode_kinds(50, CoverageConfig(noisy_fraction=0.3, yaw_fraction=0.2, wall_fraction=0.1), seed=3)
    assert {k: kinds.count(k) for k in set(kinds)} == {"noisy": 15, "yaw": 10, "wall": 5, "plain": 20}
    assert kinds[:20] != sorted(kinds[:20])  # spread over the recording, not in blocks
    assert episode_kinds(5, None) == ["plain"] * 5
    assert episode_kinds(50, CoverageConfig(noisy_fraction=0, yaw_fraction=0, wall_fraction=0)) == ["plain"] * 50


def test_collect_with_coverage_records_the_stated_mix(rt, tmp_path):
    from cmrl_ti.baselines.reactive import ReactiveController
    from cmrl_ti.config import Config, EpisodeConfig
    from cmrl_ti.config.train import CoverageConfig
    from cmrl_ti.represent.dataset import episode_kinds
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cov = CoverageConfig(noisy_fraction=0.25, yaw_fraction=0.25, wall_fraction=0.25, yaw_offset_max_deg=60.0)
    cfg = Config(episode=EpisodeConfig(max_episode_s=2.0), num_envs=4)
    world = World(cfg, pack_scenes(generate_pool(cfg, 2, 0)))
    writer = DatasetWriter(tmp_path / "d", manifest_extra={"camera": {"max_range_m": 10.0}})
    manifest = collect(world, ReactiveController(cfg), lambda d: d, episodes=8, writer=writer, coverage=cov, seed=4)
    assert manifest["kinds"] == {"plain": 2, "noisy": 2, "yaw": 2, "wall": 2}
    ds = load_dataset(tmp_path / "d")
    first = ds.state[ds.step == 0]
    yaw_off = np.angle(np.exp(1j * (first[:, 10] - np.arctan2(first[:, 3], first[:, 2]))))
    # Episodes are written as they end, so compare counts: exactly the two yaw episodes start turned away.
    assert int(np.sum(np.abs(yaw_off) > 1e-3)) == 2 and np.abs(yaw_off).max() <= np.radians(60) + 1e-6
    assert episode_kinds(8, cov, 4).count("yaw") == 2


def test_wall_endpoints_lie_in_the_band_on_one_side(rt):
    import torch

    from cmrl_ti.config import Config
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(num_envs=64)
    world = World(cfg, pack_scenes(generate_pool(cfg, 2, 0)))
    start, goal = world.sample_endpoints(torch.zeros(64, dtype=torch.long), x_band_m=(7.5, 9.3))
    moved = (start[:, 0].abs() >= 7.5) & (goal[:, 0].abs() >= 7.5)  # the rest fell back to the scene's own
    assert moved.float().mean() > 0.5
    assert (start[moved, 0].abs() <= 9.3).all() and (torch.sign(start[moved, 0]) == torch.sign(goal[moved, 0])).all()
    assert {1.0, -1.0} == set(torch.sign(start[moved, 0]).tolist())


def test_stalled_starts_face_a_cylinder_with_the_goal_behind_it(rt):
    """scene.stall_start: the start sits at rest 1-2.5 m in front of a cylinder whose far side is 2.5-8 m from
    the goal, on the goal's line, facing it; every start keeps 1 m from every cylinder; share 0 never stalls."""
    import dataclasses

    import torch

    from cmrl_ti.config import Config, SceneConfig, StallStartConfig
    from cmrl_ti.sim.endpoints import surface_gap_m_torch
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(num_envs=256, scene=SceneConfig(stall_start=StallStartConfig(fraction=1.0)))
    world = World(cfg, pack_scenes(generate_pool(cfg, 4, 0)))
    world.reset()
    start, goal = world.start_w, world.goal_w
    stalled = start[:, 1] > cfg.arena.start_max_m[1]           # outside the start area: a stalled start
    assert stalled.float().mean() > 0.9
    cyl = world.scenes.cylinders_m[world.env_scene.long()]
    valid = torch.arange(cyl.shape[1])[None] < world.scenes.counts[world.env_scene.long(), None]
    gap = surface_gap_m_torch(start[:, None], cyl, valid)[:, 0]  # (N, K)
    assert (gap.min(-1).values >= 1.0 - 1e-3).all()
    t = torch.linspace(0, 1, 101)
    line = start[:, None, :2] + t[None, :, None] * (goal - start)[:, None, :2]
    blocked = surface_gap_m_torch(line, cyl, valid).amin(dim=(1, 2)) < 0
    assert blocked[stalled].all()
    to_goal = goal - start
    assert torch.allclose(world.yaw_rad, torch.atan2(to_goal[:, 1], to_goal[:, 0]))
    assert (world.vel_w == 0).all()

    plain = World(dataclasses.replace(cfg, scene=SceneConfig()), world.scenes)
    plain.reset()
    assert (plain.start_w[:, 1] <= cfg.arena.start_max_m[1]).all()
