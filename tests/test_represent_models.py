"""VAE, LSTM memory, their training loops and the frozen encoder (paper Sections 3.2-3.3)."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest
import torch

from cmrl_ti.config import CAMERA_PROFILES, MemoryConfig, VAEConfig
from cmrl_ti.represent.dataset import split_by_episode
from cmrl_ti.represent.encoder import FrozenEncoder
from cmrl_ti.represent.memory import Memory, memory_loss
from cmrl_ti.represent.training import (
    _episode_pass,
    cut_episode_chunks,
    cut_windows,
    train_memory,
    train_vae,
)
from cmrl_ti.represent.vae import VAE, conv_plan, load_vae, normalize_depth, vae_loss

CPU = CAMERA_PROFILES["cpu"]
PAPER = CAMERA_PROFILES["paper"]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors: one intra-op thread is as fast, and immune to a busy machine (OpenMP barriers waiting for
    a descheduled thread made this module 7x slower with two threads on a loaded 2-core box)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def rectangles(n: int, size: int, seed: int = 0, max_range_m: float = 10.0) -> np.ndarray:
    """``n`` depth images (metres): far background with one nearer rectangle each. Shape: (n, size, size)."""
    rng = np.random.default_rng(seed)
    img = np.full((n, size, size), max_range_m, np.float32)
    for i in range(n):
        x0, y0 = rng.integers(0, size // 2, 2)
        w, h = rng.integers(size // 6, size // 2, 2)
        img[i, y0:y0 + h, x0:x0 + w] = rng.uniform(1.0, 4.0)
    return img


# ----------------------------------------------------------------------------------------------------------------------
# VAE
# ----------------------------------------------------------------------------------------------------------------------


class TestVAE:
    def test_release_shapes_at_256(self):
        vae = VAE(256, 256)
        assert vae.layout == "release"
        assert [s.size_out[0] for s in vae.plan] == [127, 62, 30, 14, 6, 2]
        assert all(s.kernel == (4, 4) and s.stride == (2, 2) and s.padding == (0, 0) for s in vae.plan)
        assert vae.channels == (1, 8, 16, 32, 64, 128, 256)
        assert vae.flat_dim == 1024
        assert vae.fc_mu.in_features == 1024 and vae.fc_mu.out_features == 64
        assert vae.fc_dec.in_features == 64 and vae.fc_dec.out_features == 1024
        x = torch.rand(2, 1, 256, 256)
        # Walk the encoder's convolutions and check every intermediate size.
        sizes, h = [], x
        for layer in vae.encoder:
            h = layer(h)
            if isinstance(layer, torch.nn.Conv2d):
                sizes.append(h.shape[-1])
        assert sizes == [127, 62, 30, 14, 6, 2] and h.shape == (2, 1024)
        with torch.no_grad():
            x_hat, mu, logvar = vae.eval()(x)
        assert x_hat.shape == x.shape and mu.shape == logvar.shape == (2, 64)
        assert 0.0 <= float(x_hat.min()) and float(x_hat.max()) <= 1.0  # sigmoid out

    def test_cpu_profile_shapes_at_64(self):
        vae = VAE(64, 64)
        assert vae.layout == "compact"
        assert vae.intermediate_sizes() == [(32, 32), (16, 16), (8, 8), (4, 4), (2, 2), (2, 2)]
        assert vae.flat_dim == vae.channels[-1] * 4
        x = torch.rand(3, 1, 64, 64)
        x_hat, mu, _logvar = vae(x)
        assert x_hat.shape == x.shape and mu.shape == (3, 64)

    @pytest.mark.parametrize("hw", [(32, 32), (48, 64), (33, 45), (240, 320)])
    def test_decoder_inverts_any_size(self, hw):
        vae = VAE(*hw, latent_dim=8)
        assert vae.decode(torch.zeros(2, 8)).shape == (2, 1, *hw)

    def test_too_small_refused(self):
        with pytest.raises(ValueError, match="at least 32"):
            conv_plan(16, 64)

    def test_eval_forward_is_the_mean(self):
        vae = VAE(32, 32, latent_dim=8).eval()
        x = torch.rand(2, 1, 32, 32)
        assert torch.equal(vae(x)[0], vae.decode(vae.encode_mu(x)))

    def test_loss_by_hand(self):
        # Two 1x2 "images": squared errors (0.25 + 0) and (0 + 1) -> summed per image 0.25, 1 -> mean 0.625.
        x_hat = torch.tensor([[[[0.5, 0.0]]], [[[1.0, 1.0]]]])
        target = torch.tensor([[[[0.0, 0.0]]], [[[1.0, 0.0]]]])
        mu = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
        logvar = torch.zeros(2, 2)
        # KL per image: -0.5 * sum(1 + 0 - mu^2 - 1) = 0.5 * sum(mu^2) -> 0.5, 0 -> mean 0.25.
        total, recon, kl = vae_loss(x_hat, target, mu, logvar, lambda_kl=2.0)
        assert recon.item() == pytest.approx(0.625) and kl.item() == pytest.approx(0.25)
        assert total.item() == pytest.approx(0.625 + 2 * 0.25)

    def test_normalize_depth(self):
        d = torch.tensor([0.0, 5.0, 12.0, float("nan"), float("inf"), -1.0])
        assert normalize_depth(d, 10.0).tolist() == [0.0, 0.5, 1.0, 0.0, 0.0, 0.0]

    def test_a_few_steps_lower_the_loss(self):
        torch.manual_seed(0)
        x = normalize_depth(torch.from_numpy(rectangles(64, 32)), 10.0)[:, None]
        vae = VAE(32, 32, latent_dim=16)
        opt = torch.optim.Adam(vae.parameters(), lr=1e-2)
        losses = []
        for _ in range(15):
            x_hat, mu, logvar = vae(x)
            total, _, _ = vae_loss(x_hat, x, mu, logvar, 1.0)
            opt.zero_grad()
            total.backward()
            opt.step()
            losses.append(total.item())
        assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])


# ----------------------------------------------------------------------------------------------------------------------
# Memory
# ----------------------------------------------------------------------------------------------------------------------


class TestMemory:
    def test_shapes(self):
        mem = Memory(64, 256)
        h, zp, zn, (hn, cn) = mem(torch.rand(3, 7, 64))
        assert h.shape == (3, 7, 256) and zp.shape == zn.shape == (3, 7, 64)
        assert hn.shape == cn.shape == (1, 3, 256)

    def test_step_equals_sequence(self):
        mem = Memory(8, 16).eval()
        seq = torch.rand(2, 5, 8)
        h_seq = mem(seq)[0]
        state = None
        for k in range(5):
            h, state = mem.step(seq[:, k], state)
        torch.testing.assert_close(h, h_seq[:, -1])

    @pytest.mark.parametrize("hw", [(64, 64), (256, 256)])
    def test_loss_through_frozen_decoder(self, hw):
        vae = VAE(*hw, latent_dim=64).requires_grad_(False)
        mem = Memory(64, 32)
        _, zp, zn, _ = mem(torch.rand(2, 3, 64))
        target = torch.rand(2, 3, *hw)
        mask = torch.tensor([[False, True, True], [True, True, True]])
        total, past, now = memory_loss(vae.decode, zp, zn, target, target, mask)
        total.backward()
        assert mem.head.weight.grad is not None and mem.head.weight.grad.abs().sum() > 0
        assert all(p.grad is None for p in vae.parameters())
        assert total.item() == pytest.approx(past.item() + now.item())

    def test_loss_masks_the_past(self):
        # A decoder that returns the latent as a 1x2 image: errors are easy to write down.
        decoder = (lambda z: z.reshape(-1, 1, 1, 2))
        z = torch.zeros(1, 2, 2)
        target_past = torch.tensor([[[[100.0, 0.0]], [[1.0, 1.0]]]])  # step 0's past is invalid (huge error)
        target_now = torch.tensor([[[[1.0, 0.0]], [[0.0, 0.0]]]])
        _, past, now = memory_loss(decoder, z, z, target_past, target_now, torch.tensor([[False, True]]))
        assert past.item() == pytest.approx(2.0)  # only step 1: 1 + 1, averaged over one valid step
        assert now.item() == pytest.approx(0.5)   # (1 + 0) / 2 steps

    def test_thin_structures_weigh_more(self):
        """The thin-structure mask marks a 2-pixel pole, not a wide block, the floor gradient or the border;
        with ``thin_weight`` only the pole's squared error is multiplied."""
        from cmrl_ti.represent.memory import thin_obstacle_mask

        img = torch.linspace(0.5, 1.0, 16)[:, None].repeat(1, 16)    # floor-like smooth gradient, near at the top
        img[2:14, 3:5] = 0.3                                          # a 2-pixel pole
        img[2:14, 8:15] = 0.3                                         # a 7-pixel-wide obstacle
        mask = thin_obstacle_mask(img, 5, 0.05)
        assert mask[2:14, 3:5].all() and mask.sum() == mask[2:14, 3:5].sum()
        assert not thin_obstacle_mask(img, 5, 0.9).any()              # the pole's step is below 0.9
        with pytest.raises(ValueError, match="odd"):
            thin_obstacle_mask(img, 4, 0.05)
        decoder = (lambda z: z.reshape(-1, 1, 16, 16))
        z = torch.zeros(1, 1, 256)                                    # decodes to an all-zero image
        target = img.reshape(1, 1, 16, 16)
        valid = torch.ones(1, 1, dtype=torch.bool)
        _, _, plain = memory_loss(decoder, z, z, target, target, valid)
        _, _, heavy = memory_loss(decoder, z, z, target, target, valid, thin_weight=4.0)
        assert plain.item() == pytest.approx(img.pow(2).sum().item())
        assert heavy.item() - plain.item() == pytest.approx(4.0 * img[mask].pow(2).sum().item())

    def test_latent_term_adds_weighted_mean_error(self):
        """``latent_weight`` adds the latent squared error (summed over n_z, averaged over valid steps, the
        past term masked like its image term); without ``mu_targets`` it is refused."""
        decoder = (lambda z: torch.zeros(z.shape[0], 1, 2, 2))    # every image term 0
        z_past = torch.tensor([[[1.0, 1.0], [2.0, 0.0]]])          # (B=1, L=2, n_z=2)
        z_now = torch.zeros(1, 2, 2)
        mu_past = torch.zeros(1, 2, 2)
        mu_now = torch.tensor([[[0.0, 3.0], [1.0, 0.0]]])
        t = torch.zeros(1, 2, 2, 2)
        valid = torch.tensor([[False, True]])                       # step 0 has no past frame
        total, past, now = memory_loss(decoder, z_past, z_now, t, t, valid, latent_weight=0.5,
                                       mu_targets=(mu_past, mu_now))
        assert past.item() == pytest.approx(0.5 * 4.0)              # only step 1: 2^2 + 0
        assert now.item() == pytest.approx(0.5 * (9.0 + 1.0) / 2)
        assert total.item() == pytest.approx(past.item() + now.item())
        assert memory_loss(decoder, z_past, z_now, t, t, valid)[0].item() == 0.0
        with pytest.raises(ValueError, match="mu_targets"):
            memory_loss(decoder, z_past, z_now, t, t, valid, latent_weight=1.0)

    def test_latent_term_reaches_the_batch_loss(self):
        """With ``latent_weight``, a training batch adds the weighted squared error of the LSTM's latents against
        the VAE means of the frames at t - T (masked) and t, mirrored with the sequence."""
        from cmrl_ti.represent.training import _memory_batch

        torch.manual_seed(0)
        vae = VAE(32, 32, latent_dim=4).eval().requires_grad_(False)
        model = Memory(4, 8)
        depth = torch.rand(6, 32, 32) * 10
        with torch.no_grad():
            mu = vae.encode_mu(normalize_depth(depth, 10.0)[:, None])
            mu_flip = vae.encode_mu(normalize_depth(depth, 10.0).flip(-1)[:, None])
        now_idx, past_idx = torch.tensor([[2, 3, 4, 5]]), torch.tensor([[0, 0, 0, 1]])
        pv, nv = torch.tensor([[False, False, False, True]]), torch.ones(1, 4, dtype=torch.bool)
        for flip in (torch.tensor([False]), torch.tensor([True])):
            args = (model, vae, mu, mu_flip, depth, now_idx, past_idx, pv, nv, flip, 10.0, torch.device("cpu"))
            base = _memory_batch(*args, loss_kw={"latent_weight": 0.0})
            heavy = _memory_batch(*args, loss_kw={"latent_weight": 2.0})
            m = mu_flip if bool(flip) else mu
            _, z_past, z_now, _ = model(m[now_idx])
            want_past = 2.0 * (z_past[0, 3] - m[1]).pow(2).sum()
            want_now = 2.0 * (z_now[0] - m[now_idx[0]]).pow(2).sum(-1).mean()
            assert (heavy[1] - base[1]).item() == pytest.approx(want_past.item(), rel=1e-3)
            assert (heavy[2] - base[2]).item() == pytest.approx(want_now.item(), rel=1e-3)

    def test_unfrozen_decoder_refused(self):
        vae = VAE(32, 32, latent_dim=4)
        z = torch.zeros(1, 1, 4)
        t = torch.zeros(1, 1, 32, 32)
        with pytest.raises(ValueError, match="frozen"):
            memory_loss(vae.decode, z, z, t, t, torch.ones(1, 1, dtype=torch.bool))


class TestWindows:
    def test_past_mask_and_gather(self):
        T, L = 10, 20
        episode = np.repeat([3, 7], 60)
        step = np.tile(np.arange(60), 2)
        perm = np.random.default_rng(0).permutation(episode.size)  # frames arrive in any order
        episode, step = episode[perm], step[perm]
        w = cut_windows(episode, step, L, T)
        # Default stride L - T = 10: windows start at 0, 10, ..., 40 (the last ends at step 59).
        assert w.now_idx.shape == (10, L) and w.now_valid.all()
        first = np.flatnonzero((w.episode == 3) & (w.start_step == 0))[0]
        assert w.past_valid[first].tolist() == [False] * T + [True] * (L - T)
        later = np.flatnonzero((w.episode == 7) & (w.start_step == 20))[0]
        # The LSTM starts each window from zero: frames before the window (steps 10..19) are never targets.
        assert w.past_valid[later].tolist() == [False] * T + [True] * (L - T)
        assert (episode[w.now_idx[later]] == 7).all() and (episode[w.past_idx[later]] == 7).all()
        assert step[w.now_idx[later]].tolist() == list(range(20, 40))
        valid_past = step[w.past_idx[later]][w.past_valid[later]]
        assert valid_past.tolist() == list(range(20, 30))  # inside the window
        # Every frame whose t - T exists in its episode is a past target in some window.
        targets = {(int(episode[i]), int(step[i])) for i in w.now_idx[w.past_valid]}
        assert targets == {(e, t) for e in (3, 7) for t in range(T, 60)}

    def test_short_episode_is_padded_and_tail_covered(self):
        episode = np.r_[np.zeros(5, int), np.ones(45, int)]
        step = np.r_[np.arange(5), np.arange(45)]
        w = cut_windows(episode, step, 20, 3)
        short = np.flatnonzero(w.episode == 0)[0]
        assert w.now_valid[short].sum() == 5 and w.past_valid[short].sum() == 2
        assert sorted(w.start_step[w.episode == 1].tolist()) == [0, 17, 25]  # stride L - T = 17; last ends at 44

    def test_gaps_refused(self):
        with pytest.raises(ValueError, match="consecutive"):
            cut_windows(np.zeros(3, int), np.array([0, 1, 3]), 2, 1)

    def test_episode_chunks_cover_whole_episodes(self):
        episode = np.r_[np.full(23, 4), np.full(9, 1)]
        step = np.r_[np.arange(23), np.arange(9)]
        ch = cut_episode_chunks(episode, step, 8, 3)
        assert ch.now_idx.shape == (2, 3, 8) and ch.episode.tolist() == [1, 4]  # ceil(23 / 8) chunks each
        long = ch.episode.tolist().index(4)
        flat = ch.now_idx[long].reshape(-1)
        assert step[flat[:23]].tolist() == list(range(23)) and ch.now_valid[long].sum() == 23
        # The state is carried, so the past target is valid from step T on, across chunk boundaries too.
        pv = ch.past_valid[long].reshape(-1)
        assert pv.tolist() == [False] * 3 + [True] * 20 + [False]
        assert (step[ch.past_idx[long].reshape(-1)[3:23]] == np.arange(20)).all()
        assert ch.now_valid[1 - long].sum() == 9 and ch.past_valid[1 - long].sum() == 6

    def test_carried_chunks_equal_one_full_sequence(self):
        """Chunked evaluation with the state carried gives the loss of the whole episode in one pass."""
        torch.manual_seed(0)
        raw = torch.from_numpy(rectangles(2 * 29, 32, seed=3))
        episode = np.repeat([0, 1], 29)
        step = np.tile(np.arange(29), 2)
        vae = VAE(32, 32, 8).requires_grad_(False).eval()
        model = Memory(8, 12).eval()
        with torch.inference_mode():
            mu = vae.encode_mu(normalize_depth(raw, 10.0)[:, None])
        rows = torch.arange(2)

        def losses(chunk: int) -> np.ndarray:
            ch = cut_episode_chunks(episode, step, chunk, 4)
            t = {"now": torch.from_numpy(ch.now_idx), "past": torch.from_numpy(ch.past_idx),
                 "pv": torch.from_numpy(ch.past_valid), "nv": torch.from_numpy(ch.now_valid)}
            with torch.inference_mode():
                return _episode_pass(model, vae, mu, mu, raw, t, rows, None, 10.0, torch.device("cpu"))

        full, chunked = losses(29), losses(5)
        assert full[1] == chunked[1] == 2 * 25 and full[3] == chunked[3] == 58
        np.testing.assert_allclose(chunked, full, rtol=1e-5)
        # Windows from a zero state would not: the state matters.
        with torch.inference_mode():
            h_full = model(mu[None, :29])[0][0, -1]
            h_cold = model(mu[None, 24:29])[0][0, -1]
        assert not torch.allclose(h_full, h_cold, atol=1e-4)

    def test_split_by_episode(self):
        episode = np.repeat(np.arange(10), 4)
        train, val = split_by_episode(episode, 0.2, seed=1)
        assert len(val) == 2 and not set(train) & set(val) and len(train) + len(val) == 10
        with pytest.raises(ValueError, match="at least 2 episodes"):
            split_by_episode(np.zeros(4, int), 0.2, 0)


# ----------------------------------------------------------------------------------------------------------------------
# Frozen encoder
# ----------------------------------------------------------------------------------------------------------------------


def small_encoder(variant="cmrl", max_range_m=10.0, seed=0):
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        vae = VAE(64, 64, 64)
        mem = Memory(64, 256) if variant in ("merl", "cmrl") else None
    return FrozenEncoder(vae, mem, variant=variant, max_range_m=max_range_m, horizon_steps=10 if mem else None)


class TestFrozenEncoder:
    def test_features_and_reset(self):
        enc = small_encoder()
        assert enc.feature_dim == 256
        depth = torch.from_numpy(rectangles(8, 64))
        for k in range(3):
            f = enc(depth[2 * k:2 * k + 2], torch.zeros(2, dtype=torch.bool))
        assert f.shape == (2, 256) and not f.requires_grad and not f.is_inference()
        twin = copy.deepcopy(enc)
        h = enc(depth[6:8], torch.tensor([True, False]))
        no_reset = twin(depth[6:8], torch.zeros(2, dtype=torch.bool))
        fresh = small_encoder()(depth[6:8], torch.ones(2, dtype=torch.bool))
        torch.testing.assert_close(h[0], fresh[0], rtol=0, atol=0)  # reset env = a fresh encoder's features
        torch.testing.assert_close(h[1], no_reset[1], rtol=0, atol=0)  # the other env is untouched
        assert not torch.allclose(h[1], fresh[1])  # ... and it does remember

    def test_memoryless_variant_is_mu(self):
        enc = small_encoder("carl")
        depth = torch.from_numpy(rectangles(2, 64))
        f = enc(depth, torch.zeros(2, dtype=torch.bool))
        assert f.shape == (2, 64) and enc.feature_dim == 64
        torch.testing.assert_close(f, enc.vae.encode_mu(normalize_depth(depth, 10.0)[:, None]))

    def test_select_and_batch_change(self):
        enc = small_encoder()
        depth = torch.from_numpy(rectangles(3, 64))
        enc(depth, torch.zeros(3, dtype=torch.bool))
        h_before = enc._state[0][:, [2, 0]].clone()
        enc.select(torch.tensor([2, 0]))
        torch.testing.assert_close(enc._state[0], h_before)
        with pytest.raises(ValueError, match="select"):
            enc(depth, torch.zeros(3, dtype=torch.bool))
        enc.reset_all()
        assert enc(depth, torch.zeros(3, dtype=torch.bool)).shape == (3, 256)

    def test_bad_input_refused(self):
        enc = small_encoder()
        with pytest.raises(ValueError, match="shape"):
            enc(torch.zeros(2, 32, 32), torch.zeros(2, dtype=torch.bool))
        with pytest.raises(ValueError, match="bool"):
            enc(torch.zeros(2, 64, 64), torch.zeros(2))

    def test_random_is_seeded(self):
        a = FrozenEncoder.random(64, 64, 10.0, seed=3)
        b = FrozenEncoder.random(64, 64, 10.0, seed=3)
        c = FrozenEncoder.random(64, 64, 10.0, seed=4)
        depth = torch.from_numpy(rectangles(2, 64))
        r = torch.ones(2, dtype=torch.bool)
        fa, fb, fc = a(depth, r), b(depth, r), c(depth, r)
        assert torch.equal(fa, fb) and not torch.equal(fa, fc)
        assert a.variant == "random" and a.target is None and a.feature_dim == 256

    def test_save_load_round_trip(self, tmp_path):
        enc = small_encoder()
        enc.save(tmp_path / "enc")
        cfg = json.loads((tmp_path / "enc" / "encoder.json").read_text())
        assert cfg["variant"] == "cmrl" and cfg["target"] == "ca" and cfg["hidden_dim"] == 256
        assert cfg["height_px"] == 64 and cfg["horizon_steps"] == 10 and len(cfg["content_sha256"]) == 64
        back = FrozenEncoder.load(tmp_path / "enc", camera=CPU, variant="cmrl")
        depth = torch.from_numpy(rectangles(4, 64))
        r = torch.tensor([True, True, False, True])
        for _ in range(2):
            torch.testing.assert_close(enc(depth, r), back(depth, r), rtol=0, atol=0)

    def test_mismatch_refused(self, tmp_path):
        small_encoder().save(tmp_path / "enc")
        with pytest.raises(ValueError, match=r"trained at 64x64, the camera is 256x256 \(profile 'paper'\)"):
            FrozenEncoder.load(tmp_path / "enc", camera=PAPER)
        with pytest.raises(ValueError, match="max range of 10.0 m, the camera's is 12.0 m"):
            FrozenEncoder.load(tmp_path / "enc", camera=dataclasses.replace(CPU, max_range_m=12.0))
        with pytest.raises(ValueError, match="variant 'cmrl', expected 'merl'"):
            FrozenEncoder.load(tmp_path / "enc", camera=CPU, variant="merl")

    def test_tampering_detected(self, tmp_path):
        folder = small_encoder().save(tmp_path / "enc")
        weights = torch.load(folder / "encoder.pt", weights_only=True)
        weights["memory"]["head.bias"][0] += 1e-3
        torch.save(weights, folder / "encoder.pt")
        with pytest.raises(ValueError, match="content hash"):
            FrozenEncoder.load(folder, camera=CPU)
        (folder / "encoder.pt").write_bytes(b"garbage")
        with pytest.raises(ValueError, match="corrupted"):
            FrozenEncoder.load(folder, camera=CPU)

    def test_edited_config_detected(self, tmp_path):
        folder = small_encoder().save(tmp_path / "enc")
        cfg = json.loads((folder / "encoder.json").read_text())
        cfg["horizon_steps"] = 5
        (folder / "encoder.json").write_text(json.dumps(cfg))
        with pytest.raises(ValueError, match="content hash"):
            FrozenEncoder.load(folder, camera=CPU)

    def test_variant_needs_matching_memory(self):
        with pytest.raises(ValueError, match="needs LSTM memory"):
            FrozenEncoder(VAE(32, 32, 8), None, variant="cmrl", max_range_m=10.0)
        with pytest.raises(ValueError, match="takes no LSTM"):
            FrozenEncoder(VAE(32, 32, 8), Memory(8, 4), variant="vanilla", max_range_m=10.0)


# ----------------------------------------------------------------------------------------------------------------------
# Training loops end to end
# ----------------------------------------------------------------------------------------------------------------------


def tiny_dataset(episodes=4, steps=16, size=32):
    raw = rectangles(episodes * steps, size, seed=1)
    ca = np.clip(raw - 0.15, 0.0, None)
    return raw, ca, np.repeat(np.arange(episodes), steps), np.tile(np.arange(steps), episodes)


def test_train_vae_and_memory_end_to_end(tmp_path):
    raw, ca, episode, step = tiny_dataset()
    cfg = VAEConfig(latent_dim=8, batch_size=16, max_epochs=3, patience=2, val_fraction=0.25)
    m = train_vae(raw, ca, episode, 10.0, cfg, tmp_path / "vae", progress=False, meta_extra={"target": "ca"})
    assert (tmp_path / "vae" / "vae.pt").is_file() and any((tmp_path / "vae" / "tb").iterdir())
    assert m["val_episodes"] == 1 and m["train_frames"] == 48 and 1 <= m["epochs"] <= 3
    assert np.isfinite(m["best_val_loss"]) and m["val_recon_mse_m2"] > 0
    _vae, meta = load_vae(tmp_path / "vae" / "vae.pt")
    assert (meta["height_px"], meta["width_px"], meta["latent_dim"], meta["target"]) == (32, 32, 8, "ca")
    again = train_vae(raw, ca, episode, 10.0, cfg, tmp_path / "vae2", progress=False, log_images_every=0)
    assert again["best_val_loss"] == m["best_val_loss"]  # seeded CPU runs repeat exactly

    mcfg = MemoryConfig(hidden_dim=16, horizon_steps=3, sequence_length=8, batch_size=4, max_epochs=2, patience=1)
    mm = train_memory(raw, ca, episode, step, tmp_path / "vae" / "vae.pt", 10.0, mcfg, tmp_path / "mem",
                      progress=False, val_fraction=0.25)
    assert (tmp_path / "mem" / "memory.pt").is_file() and np.isfinite(mm["best_val_loss"])
    assert mm["carry_state"] and mm["train_episodes"] == 3 and mm["val_episodes"] == 1
    windowed = train_memory(raw, ca, episode, step, tmp_path / "vae" / "vae.pt", 10.0,
                            dataclasses.replace(mcfg, carry_state=False), tmp_path / "mem-w", progress=False,
                            val_fraction=0.25)
    assert windowed["train_windows"] == 9  # 16-step episodes: windows at 0, 5, 8
    assert windowed["best_val_loss"] != mm["best_val_loss"] and np.isfinite(windowed["best_val_loss"])
    short = train_memory(raw, ca, episode, step, tmp_path / "vae" / "vae.pt", 10.0,
                         dataclasses.replace(mcfg, max_epochs=50, patience=50, time_budget_s=1e-3), tmp_path / "mem-b",
                         progress=False, val_fraction=0.25)
    assert short["epochs"] == 1 and short["stopped_by"] == "time_budget"
    enc = FrozenEncoder.from_checkpoints(tmp_path / "vae" / "vae.pt", tmp_path / "mem" / "memory.pt", variant="cmrl")
    assert enc.feature_dim == 16 and enc.horizon_steps == 3
    assert enc(torch.from_numpy(raw[:3]), torch.ones(3, dtype=torch.bool)).shape == (3, 16)
    with pytest.raises(ValueError, match="'raw' targets"):
        FrozenEncoder.from_checkpoints(tmp_path / "vae" / "vae.pt", tmp_path / "mem" / "memory.pt", variant="merl")
    with pytest.raises(ValueError, match="trained on 32x32 at 10.0 m"):
        train_memory(raw, ca, episode, step, tmp_path / "vae" / "vae.pt", 12.0, mcfg, tmp_path / "m2", progress=False)


def test_checkpoints_carry_a_content_hash_that_loading_checks(tmp_path):
    import torch as _torch

    raw, ca, episode, _step = tiny_dataset()
    train_vae(raw, ca, episode, 10.0, VAEConfig(latent_dim=8, batch_size=16, max_epochs=1, val_fraction=0.25),
              tmp_path / "vae", progress=False, log_images_every=0)
    path = tmp_path / "vae" / "vae.pt"
    ckpt = _torch.load(path, weights_only=True)
    assert len(ckpt["content_sha256"]) == 64
    load_vae(path)
    ckpt["meta"]["max_range_m"] = 12.0  # edited metadata: refused
    _torch.save(ckpt, path)
    with pytest.raises(ValueError, match="content hash"):
        load_vae(path)


def test_killed_fit_resumes_at_its_next_epoch_and_matches_an_uninterrupted_one(tmp_path, monkeypatch):
    from cmrl_ti.represent import training

    raw, ca, episode, _step = tiny_dataset()
    cfg = VAEConfig(latent_dim=8, batch_size=16, max_epochs=3, patience=5, val_fraction=0.25)
    whole = train_vae(raw, ca, episode, 10.0, cfg, tmp_path / "whole", progress=False, log_images_every=0)
    real_eval, calls = training._vae_eval, []

    def dies_in_epoch_two(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_eval(*a, **k)

    monkeypatch.setattr(training, "_vae_eval", dies_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        train_vae(raw, ca, episode, 10.0, cfg, tmp_path / "killed", progress=False, log_images_every=0)
    assert (tmp_path / "killed" / training.RESUME_FILE).is_file()
    monkeypatch.setattr(training, "_vae_eval", real_eval)
    resumed = train_vae(raw, ca, episode, 10.0, cfg, tmp_path / "killed", progress=False, log_images_every=0)
    assert resumed["epochs"] == whole["epochs"] == 3 and resumed["best_val_loss"] == whole["best_val_loss"]
    assert not (tmp_path / "killed" / training.RESUME_FILE).exists()
    # Another fit in the same folder does not pick up a stale resume file.
    other = train_vae(raw, ca, episode, 10.0, dataclasses.replace(cfg, max_epochs=1), tmp_path / "killed",
                      progress=False, log_images_every=0)
    assert other["epochs"] == 1


def test_actor_hash_covers_its_weights(tmp_path):
    """Zeroing an actor's weights (or editing one value) fails Actor.load itself, not only the manifest."""
    from cmrl_ti.agent.actor import Actor

    actor = Actor(20, (8, 8), "relu", 4)
    actor.save(tmp_path / "actor.pt", tmp_path / "actor.json")
    Actor.load(tmp_path / "actor.pt", tmp_path / "actor.json")  # intact: loads
    weights = torch.load(tmp_path / "actor.pt", weights_only=True)
    for tampered in ({k: torch.zeros_like(v) for k, v in weights.items()},
                     {**weights, "obs_mean": weights["obs_mean"] + 1.0}):
        torch.save(tampered, tmp_path / "actor.pt")
        with pytest.raises(ValueError, match="fails its content hash check"):
            Actor.load(tmp_path / "actor.pt", tmp_path / "actor.json")


@pytest.mark.parametrize("mode, rows", [("latent_past", slice(0, 8)), ("latent_now", slice(8, 16)),
                                        ("latent_both", slice(0, 16))])
def test_latent_features_are_the_vae_mean_and_the_lstm_head_rows(tmp_path, mode, rows):
    """``memory_features="latent_*"``: the actor sees [mu_t, rows of head(h_t)] (z~_{t-T}, z~_t or both) from the
    same LSTM state as the paper's h_t; it survives save/load, and an encoder at the paper's ``hidden`` keeps its
    old config (hash)."""
    cam = dataclasses.replace(CPU, width_px=32, height_px=32)
    hidden = FrozenEncoder.random(32, 32, cam.max_range_m, seed=3, latent_dim=8, hidden_dim=16)
    latent = hidden.with_memory_features(mode)
    n_feat = 8 + len(range(16)[rows])
    assert "memory_features" not in hidden.config() and latent.feature_dim == n_feat
    gen = torch.Generator().manual_seed(0)
    no_reset = torch.zeros(2, dtype=torch.bool)
    for _ in range(3):  # both carry their own state through the same frames
        depth = torch.rand(2, 32, 32, generator=gen) * 8.0
        h, feats = hidden(depth, no_reset), latent(depth, no_reset)
    assert feats.shape == (2, n_feat)
    mu = hidden.vae.encode_mu(normalize_depth(depth, cam.max_range_m).unsqueeze(1))
    assert torch.allclose(feats[:, :8], mu, atol=1e-6)
    assert torch.allclose(feats[:, 8:], hidden.memory.head(h)[:, rows], atol=1e-6)
    assert not torch.allclose(feats[:, 8:16], mu, atol=1e-3)  # the LSTM's latents, not the current mean
    back = FrozenEncoder.load(latent.save(tmp_path / "enc"), camera=cam)
    assert back.memory_features == mode and back.feature_dim == n_feat
    with pytest.raises(ValueError, match="hidden without an LSTM"):
        FrozenEncoder(hidden.vae, None, variant="carl", max_range_m=10.0, memory_features=mode)
