"""The calibrate stage's parts: the folded gain, the choice among gains, the memory columns, resuming."""

from __future__ import annotations

import pytest
import torch

from cmrl_ti.agent.actor import Actor, average_actors
from cmrl_ti.config import ConfigError
from cmrl_ti.config.io import load_config
from cmrl_ti.represent.encoder import FrozenEncoder
from cmrl_ti.train.calibrate import (
    applied_calibration,
    calibrate,
    calibration_key,
    choose_gain,
    memory_inputs,
    scale_memory_input,
)


def _actor(obs_dim: int = 30, seed: int = 0) -> Actor:
    torch.manual_seed(seed)
    actor = Actor(obs_dim, (16, 8), "elu")
    actor.obs_mean.copy_(torch.randn(obs_dim))
    actor.obs_std.copy_(torch.rand(obs_dim) + 0.2)
    return actor.eval()


@pytest.mark.parametrize("gain", [0.0, 0.5, 1.0, 1.5])
def test_folded_gain_equals_scaling_the_inputs_around_the_normaliser_mean(gain):
    actor = _actor()
    cols = slice(22, 30)
    x = torch.randn(1000, 30) * 3
    scaled = x.clone()
    scaled[:, cols] = actor.obs_mean[cols] + gain * (x[:, cols] - actor.obs_mean[cols])
    with torch.no_grad():
        expected = actor(scaled)
        got = scale_memory_input(actor, cols, gain)(x)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    assert torch.equal(actor(x), _actor()(x))  # the actor given is left as it was


def test_averaged_actors_fly_the_mean_of_their_members_outputs():
    """Members with their own normalisers and widths; the result is one plain actor that saves and reloads."""
    members = [_actor(seed=s) for s in range(3)]
    torch.manual_seed(9)
    wide = Actor(30, (24, 4), "elu")
    wide.obs_mean.copy_(torch.randn(30))
    members.append(wide.eval())
    merged = average_actors(members)
    assert merged.hidden_dims == (16 * 3 + 24, 8 * 3 + 4)
    x = torch.randn(2000, 30) * 3
    with torch.no_grad():
        expected = torch.stack([m(x) for m in members]).mean(0)
        torch.testing.assert_close(merged(x), expected, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(merged.obs_mean, torch.stack([m.obs_mean for m in members]).mean(0))
        # the shared normaliser keeps the memory gain meaningful: gain 0 on the ensemble silences those inputs
        cols = slice(22, 30)
        silenced = x.clone()
        silenced[:, cols] = merged.obs_mean[cols]
        torch.testing.assert_close(scale_memory_input(merged, cols, 0.0)(x), merged(silenced), atol=1e-5, rtol=1e-5)


def test_averaging_refuses_a_single_actor_or_members_that_do_not_fit():
    with pytest.raises(ValueError, match="at least two"):
        average_actors([_actor()])
    with pytest.raises(ValueError, match="differ"):
        average_actors([_actor(), _actor(obs_dim=31)])
    with pytest.raises(ValueError, match="differ"):
        average_actors([_actor(), Actor(30, (16,), "elu")])


def test_folded_gain_rejects_negative_gains():
    with pytest.raises(ValueError, match="gain"):
        scale_memory_input(_actor(), slice(22, 30), -0.5)


def test_choose_gain_keeps_the_largest_gain_within_noise_of_the_fewest_failures():
    cmrl = {1.0: 13, 0.75: 5, 0.5: 0, 0.25: 4, 0.0: 3}  # E27c's counts (4,000 flights each)
    assert choose_gain(cmrl, 2.0) == 0.5
    merl = {1.0: 88, 0.5: 27, 0.25: 24, 0.0: 22}
    assert choose_gain(merl, 2.0) == 0.5 and choose_gain(merl, 0.0) == 0.0
    assert choose_gain({1.0: 3, 0.5: 3, 0.0: 5}, 0.0) == 1.0  # ties go to the larger gain
    assert choose_gain({1.0: 0, 0.5: 0}, 2.0) == 1.0
    assert choose_gain(cmrl, 100.0) == 1.0
    with pytest.raises(ValueError):
        choose_gain({}, 2.0)


def _encoder(variant: str, features: str = "latent_past") -> FrozenEncoder:
    enc = FrozenEncoder.random(32, 32, 10.0, seed=0, latent_dim=8, hidden_dim=16)
    if variant in ("carl", "vanilla"):
        return FrozenEncoder(enc.vae, None, variant=variant, max_range_m=10.0)
    return FrozenEncoder(enc.vae, enc.memory, variant=variant, max_range_m=10.0, horizon_steps=4,
                         memory_features=features)


def test_memory_inputs_are_the_lstm_columns_after_the_state():
    assert memory_inputs(_encoder("carl")) is None
    assert memory_inputs(_encoder("cmrl", "latent_past")) == slice(14 + 8, 14 + 16)  # [s, mu_t, z~_{t-T}]
    assert memory_inputs(_encoder("merl", "hidden")) == slice(14, 14 + 16)  # [s, h_t]


def test_applied_calibration_folds_only_memory_variants():
    actor = _actor(14 + 16)
    same, record = applied_calibration(_encoder("cmrl"), actor, {"gain": 1.0, "failures": {"1": 2}, "flights": 9})
    assert same is actor and record == {"gain": 1.0, "failures": {"1": 2}, "flights": 9}
    folded, _ = applied_calibration(_encoder("cmrl"), actor, {"gain": 0.0})
    w0, w = folded.mlp[0].weight, actor.mlp[0].weight
    assert torch.equal(w0[:, 22:], torch.zeros_like(w0[:, 22:])) and torch.equal(w0[:, :22], w[:, :22])
    kept, record = applied_calibration(_encoder("cmrl"), actor, None)  # no calibration record
    assert kept is actor and record["gain"] == 1.0
    carl_actor = _actor(14 + 8)
    kept, _ = applied_calibration(_encoder("carl"), carl_actor, {"gain": 0.5})  # no memory columns to scale
    assert kept is carl_actor


def test_calibration_key_follows_the_actor_the_settings_and_the_seed():
    cfg = load_config(None, [])
    a, b = _actor(), _actor(seed=1)
    key = calibration_key(a, cfg.train.calibrate, 20_000)
    assert key == calibration_key(_actor(), cfg.train.calibrate, 20_000)
    assert key != calibration_key(b, cfg.train.calibrate, 20_000)
    assert key != calibration_key(a, cfg.train.calibrate, 20_001)
    other = load_config(None, ["train.calibrate.gains=[1.0,0.5]"]).train.calibrate
    assert key != calibration_key(a, other, 20_000)


def test_calibrate_resumes_flying_only_the_gains_not_yet_flown(rt):
    cfg = load_config(None, ["camera.width_px=32", "camera.height_px=32", "episode.max_episode_s=2.0",
                             "train.calibrate.gains=[1.0,0.5,0.0]", "train.calibrate.repetitions=1",
                             "train.calibrate.flights=1"])
    encoder = _encoder("cmrl")
    flown = []
    result = calibrate(encoder, _actor(14 + 16), cfg, device=rt.torch_device, done={1.0: 4, 0.75: 1},
                       on_gain=lambda g, f, w: flown.append(g))
    assert flown == [0.5, 0.0]  # 1.0 was flown before; 0.75 is not a gain of these settings
    assert set(result["failures"]) == {"1.0", "0.5", "0.0"} and result["failures"]["1.0"] == 4
    assert result["flights"] == 4 and all(0 <= f <= 4 for f in result["failures"].values())


def test_calibrate_flies_nothing_without_a_memory_or_with_one_gain(rt):
    cfg = load_config(None, ["camera.width_px=32", "camera.height_px=32"])
    assert calibrate(_encoder("carl"), _actor(14 + 8), cfg)["flights"] == 0
    one = load_config(None, ["camera.width_px=32", "camera.height_px=32", "train.calibrate.gains=[0.5]"])
    result = calibrate(_encoder("cmrl"), _actor(14 + 16), one)
    assert result["flights"] == 0 and result["gain"] == 0.5


@pytest.mark.parametrize("value", ["[]", "[1.0,1.0]", "[-0.5]"])
def test_bad_gains_fail_naming_the_key(value):
    with pytest.raises(ConfigError, match="train.calibrate.gains"):
        load_config(None, [f"train.calibrate.gains={value}"])
