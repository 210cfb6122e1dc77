"""Range scans around the drone and the memory's optional scan head (``represent.memory.scan_bins``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from cmrl_ti.sim.scan import mirror_scan, range_scan_m, sector_scan_m

ROOM = ((-10.0, -10.0, 0.0), (10.0, 10.0, 5.0))


def scan(pos, yaw, cylinders, bins=4, max_range_m=20.0):
    cyl = torch.tensor([[*cylinders, [0.0, 0.0, 0.0]]], dtype=torch.float32)  # one padded row that must not count
    return range_scan_m(torch.tensor([pos], dtype=torch.float32), torch.tensor([yaw]), cyl,
                        torch.tensor([len(cylinders)]), *ROOM, bins=bins, max_range_m=max_range_m)[0]


def test_scan_hits_the_nearest_surface_along_each_ray_in_the_yaw_frame():
    cyl = [[5.0, 0.0, 1.0], [0.0, 3.0, 0.5]]
    # heading +x: ahead the first cylinder's near face, left the second's, behind and right the walls
    assert scan([0.0, 0.0], 0.0, cyl).tolist() == pytest.approx([4.0, 2.5, 10.0, 10.0])
    # heading +y: the same surfaces a quarter turn on, and the range clips the walls
    assert scan([0.0, 0.0], math.pi / 2, cyl, max_range_m=8.0).tolist() == pytest.approx([2.5, 8.0, 8.0, 4.0])
    # off-centre rays: a cylinder the ray misses by more than its radius is not hit
    assert float(scan([0.0, 2.0], 0.0, [[5.0, 0.0, 1.0]])[0]) == pytest.approx(10.0)
    assert float(scan([0.0, 0.9], 0.0, [[5.0, 0.0, 1.0]])[0]) == pytest.approx(5.0 - math.sqrt(1 - 0.81), abs=1e-5)
    # a cylinder behind the drone along the ray's line is not in front of it
    assert float(scan([6.5, 0.0], 0.0, [[5.0, 0.0, 1.0]])[0]) == pytest.approx(3.5)
    assert float(scan([5.2, 0.0], 0.0, [[5.0, 0.0, 1.0]])[0]) == 0.0  # inside: 0 on every ray


def sectors(pos, yaw, cylinders, bins=8, max_range_m=20.0):
    cyl = torch.tensor([[*cylinders, [0.0, 0.0, 0.0]]], dtype=torch.float32)
    return sector_scan_m(torch.tensor([pos], dtype=torch.float32), torch.tensor([yaw]), cyl,
                         torch.tensor([len(cylinders)]), *ROOM, bins=bins, max_range_m=max_range_m)[0]


def test_sector_scan_holds_the_nearest_surface_of_each_sector():
    cyl = [[5.0, 0.0, 1.0], [0.0, 3.0, 0.5], [3.0, 3.2, 0.05]]
    s = sectors([0.0, 0.0], 0.0, cyl)
    assert float(s[0]) == pytest.approx(4.0)  # the big cylinder ahead
    assert float(s[1]) == pytest.approx(math.hypot(3.0, 3.2) - 0.05, abs=1e-5)  # a thin pole no single ray needs to hit
    assert float(s[2]) == pytest.approx(2.5)
    assert all(10.0 <= float(v) < 10.0 / math.cos(math.pi / 4) for v in s[3:])  # walls: nearer than the corners
    # a cylinder that overlaps a sector only with its flank counts there at its nearest distance
    wide = sectors([0.0, 0.0], 0.0, [[4.0, 2.0, 1.2]], bins=8)
    assert float(wide[0]) == pytest.approx(math.hypot(4.0, 2.0) - 1.2, abs=1e-5) == pytest.approx(float(wide[1]))
    assert sectors([5.2, 0.0], 0.0, [[5.0, 0.0, 1.0]]).tolist() == [0.0] * 8  # inside
    assert float(sectors([0.0, 0.0], math.pi, cyl, max_range_m=3.0)[4]) == 3.0  # behind once turned round, clipped


def test_mirrored_scan_is_the_scan_of_the_mirrored_world():
    rng = np.random.default_rng(0)
    cyl = [[float(x), float(y), float(r)] for x, y, r in zip(rng.uniform(-8, 8, 12), rng.uniform(-8, 8, 12),
                                                            rng.uniform(0.1, 1.5, 12))]
    pos, yaw = [0.3, -1.2], 0.7
    mirrored = [[x, -y, r] for x, y, r in cyl]
    for fn in (scan, sectors):
        a = fn(pos, yaw, cyl, bins=16)
        b = fn([pos[0], -pos[1]], -yaw, mirrored, bins=16)
        assert torch.allclose(mirror_scan(a), b, atol=1e-4)
        assert torch.equal(mirror_scan(mirror_scan(a)), a)


def test_collect_records_the_scan_of_each_frames_pose(rt, tmp_path):
    from cmrl_ti.baselines.reactive import ReactiveController
    from cmrl_ti.config import Config, EpisodeConfig
    from cmrl_ti.represent.dataset import DatasetWriter, collect, load_dataset
    from cmrl_ti.sim.scan import world_scan_m
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(episode=EpisodeConfig(max_episode_s=3.0), num_envs=2)
    world = World(cfg, pack_scenes(generate_pool(cfg, 2, 0)))
    writer = DatasetWriter(tmp_path / "d", manifest_extra={"camera": {"max_range_m": 10.0}})
    inner, seen = ReactiveController(cfg), []

    def policy(depth_m, state):  # called at the pose the frame was rendered from
        seen.append(world_scan_m(world, bins=8, max_range_m=10.0))
        return inner(depth_m, state)

    collect(world, policy, lambda d: d, episodes=2, writer=writer, scan_bins=8)
    ds = load_dataset(tmp_path / "d")
    assert ds.scan_m.shape == (ds.frames, 8)
    assert float(ds.scan_m.min()) >= 0.0 and float(ds.scan_m.max()) <= 10.0
    for e in range(2):  # each episode's frames, in order, are one environment's scans step by step
        rec = ds.scan_m[ds.episode == e]
        env = int(np.argmin([np.abs(seen[0][i].numpy() - rec[0]).max() for i in range(2)]))
        assert np.allclose(rec, torch.stack([s[env] for s in seen[:len(rec)]]).numpy(), atol=1e-5)
    # the scan moves with the drone within an episode, and frames without a scan are absent from other datasets
    assert not np.allclose(ds.scan_m[ds.episode == 0][0], ds.scan_m[ds.episode == 0][-1])
    writer = DatasetWriter(tmp_path / "plain", manifest_extra={"camera": {"max_range_m": 10.0}})
    collect(World(cfg, pack_scenes(generate_pool(cfg, 2, 0))), ReactiveController(cfg), lambda d: d, episodes=1,
            writer=writer)
    assert load_dataset(tmp_path / "plain").scan_m is None


def test_scan_head_trains_with_the_memory_and_feeds_the_actor(tmp_path):
    from test_represent_models import tiny_dataset

    from cmrl_ti.config import MemoryConfig, VAEConfig
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.represent.memory import load_memory
    from cmrl_ti.represent.training import train_memory, train_vae
    from cmrl_ti.represent.vae import normalize_depth

    raw, ca, episode, step = tiny_dataset()
    train_vae(raw, ca, episode, 10.0, VAEConfig(latent_dim=8, batch_size=16, max_epochs=1, val_fraction=0.25),
              tmp_path / "vae", progress=False, log_images_every=0)
    vae = tmp_path / "vae" / "vae.pt"
    # a target the frames determine: the scan's rays are the mean depth of the frame's columns
    scans = raw.reshape(len(raw), 32, 4, 8).mean(axis=(1, 3)).astype(np.float32)  # (N, 4) metres
    mcfg = MemoryConfig(hidden_dim=16, horizon_steps=3, sequence_length=8, batch_size=4, max_epochs=25, patience=25,
                        scan_bins=4, learning_rate=3e-3)
    with pytest.raises(ValueError, match="scan_bins = 4 needs one scan"):
        train_memory(raw, ca, episode, step, vae, 10.0, mcfg, tmp_path / "bad", progress=False, val_fraction=0.25)
    one = train_memory(raw, ca, episode, step, vae, 10.0, dataclasses.replace(mcfg, max_epochs=1), tmp_path / "m1",
                       progress=False, val_fraction=0.25, scan_m=scans)
    many = train_memory(raw, ca, episode, step, vae, 10.0, mcfg, tmp_path / "m", progress=False, val_fraction=0.25,
                        scan_m=scans)
    assert many["val_scan"] < 0.5 * one["val_scan"]  # the head learns the held-out episode's scans
    memory, meta = load_memory(tmp_path / "m" / "memory.pt")
    assert memory.scan_bins == meta["scan_bins"] == 4

    enc = FrozenEncoder.from_checkpoints(vae, tmp_path / "m" / "memory.pt", variant="cmrl")
    scan_enc = enc.with_memory_features("latent_past_scan")
    assert scan_enc.feature_dim == 2 * 8 + 4 and scan_enc.memory_columns == slice(8, 20)
    x = torch.from_numpy(raw[:5])
    feats = scan_enc(x, torch.ones(5, dtype=torch.bool))
    past = enc.with_memory_features("latent_past")(x, torch.ones(5, dtype=torch.bool))
    assert torch.allclose(feats[:, :16], past)  # the scan columns come after [mu_t, z~_{t-T}]
    h, _ = memory.step(scan_enc.vae.encode_mu(normalize_depth(x, 10.0)[:, None]), None)
    assert torch.allclose(feats[:, 16:], memory.scan(h), atol=1e-5)
    scan_enc.save(tmp_path / "enc")
    from cmrl_ti.config import CameraConfig

    back = FrozenEncoder.load(tmp_path / "enc", camera=CameraConfig(width_px=32, height_px=32))
    assert back.memory_features == "latent_past_scan" and back.memory.scan_bins == 4
    assert torch.allclose(back(x, torch.ones(5, dtype=torch.bool)), feats)
    plain = train_memory(raw, ca, episode, step, vae, 10.0, dataclasses.replace(mcfg, scan_bins=0, max_epochs=1),
                         tmp_path / "m0", progress=False, val_fraction=0.25)
    with pytest.raises(ValueError, match="needs an LSTM trained with a scan head"):
        FrozenEncoder.from_checkpoints(vae, tmp_path / "m0" / "memory.pt", variant="cmrl").with_memory_features(
            "latent_past_scan")
    assert "val_scan" not in plain


def test_ego_motion_inputs_follow_the_yaw_frame_and_mirror():
    from cmrl_ti.represent.memory import ego_inputs, mirror_ego

    state = torch.zeros(2, 14)
    state[:, 5:7] = torch.tensor([2.0, 0.0])  # flying along world +x at 2 m/s
    state[1, 10] = math.pi / 2  # the second drone faces +y: that motion is to its right
    state[:, 13] = 0.3  # yawing left at 0.3 rad/s
    ego = ego_inputs(state)
    assert torch.allclose(ego, torch.tensor([[0.5, 0.0, 0.5], [0.0, -0.5, 0.5]]), atol=1e-6)
    mirrored = state.clone()  # the same flights mirrored left-right: y, yaw and yaw rate change sign
    mirrored[:, 6], mirrored[:, 10], mirrored[:, 13] = -state[:, 6], -state[:, 10], -state[:, 13]
    assert torch.allclose(ego_inputs(mirrored), mirror_ego(ego), atol=1e-6)


def test_ego_motion_memory_needs_the_state_in_training_and_in_flight(tmp_path):
    from test_represent_models import tiny_dataset

    from cmrl_ti.config import MemoryConfig, VAEConfig
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.represent.memory import ego_inputs, load_memory
    from cmrl_ti.represent.training import train_memory, train_vae
    from cmrl_ti.represent.vae import normalize_depth

    raw, ca, episode, step = tiny_dataset()
    train_vae(raw, ca, episode, 10.0, VAEConfig(latent_dim=8, batch_size=16, max_epochs=1, val_fraction=0.25),
              tmp_path / "vae", progress=False, log_images_every=0)
    vae = tmp_path / "vae" / "vae.pt"
    state = np.random.default_rng(0).normal(size=(len(raw), 14)).astype(np.float32)
    mcfg = MemoryConfig(hidden_dim=16, horizon_steps=3, sequence_length=8, batch_size=4, max_epochs=1, patience=1,
                        ego_motion=True)
    with pytest.raises(ValueError, match="ego_motion needs the state of every frame"):
        train_memory(raw, ca, episode, step, vae, 10.0, mcfg, tmp_path / "bad", progress=False, val_fraction=0.25)
    m = train_memory(raw, ca, episode, step, vae, 10.0, mcfg, tmp_path / "m", progress=False, val_fraction=0.25,
                     state=state)
    other = train_memory(raw, ca, episode, step, vae, 10.0, mcfg, tmp_path / "m2", progress=False,
                         val_fraction=0.25, state=-state)
    assert m["best_val_loss"] != other["best_val_loss"]  # the state reaches the LSTM
    memory, meta = load_memory(tmp_path / "m" / "memory.pt")
    assert memory.ego_motion and meta["ego_motion"] and memory.lstm.input_size == 8 + 3

    enc = FrozenEncoder.from_checkpoints(vae, tmp_path / "m" / "memory.pt", variant="cmrl").with_memory_features(
        "latent_past")
    x, s = torch.from_numpy(raw[:4]), torch.from_numpy(state[:4])
    with pytest.raises(ValueError, match="reads the ego-motion: pass the"):
        enc(x, torch.ones(4, dtype=torch.bool))
    feats = enc(x, torch.ones(4, dtype=torch.bool), s)
    h, _ = memory.step(enc.vae.encode_mu(normalize_depth(x, 10.0)[:, None]), None, ego_inputs(s))
    z_past = memory.head(h)[:, :8]
    assert torch.allclose(feats[:, 8:], z_past, atol=1e-5)
    from cmrl_ti.config import CameraConfig

    enc.save(tmp_path / "enc")
    back = FrozenEncoder.load(tmp_path / "enc", camera=CameraConfig(width_px=32, height_px=32))
    assert back.memory.ego_motion
    assert torch.allclose(back(x, torch.ones(4, dtype=torch.bool), s), feats)
