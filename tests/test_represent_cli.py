"""The representation commands end to end on a tiny dataset: train vae, train lstm, eval repr, bench encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmrl_ti.cli.main import main
from cmrl_ti.represent.dataset import DatasetWriter


@pytest.fixture
def tiny_dataset(tmp_path):
    rng = np.random.default_rng(0)
    w = DatasetWriter(tmp_path / "data", manifest_extra={"camera": {"profile": "cpu", "width_px": 64, "height_px": 64,
                                                                     "hfov_deg": 70.0, "max_range_m": 10.0}})
    for e in range(4):
        raw = np.full((14, 64, 64), 8.0, np.float32)
        for t in range(14):  # a pole drifting across the view
            c = 10 + 3 * t + e
            raw[t, :, c:c + 2] = 3.0
        w.add_episode(raw, np.clip(raw - 0.15, 0, None), rng.normal(size=(14, 14)), rng.uniform(-1, 1, (14, 4)), e)
    w.close()
    return tmp_path / "data"


FAST = ["--threads", "1", "--set", "represent.vae.max_epochs=2", "--set", "represent.vae.batch_size=16",
        "--set", "represent.memory.max_epochs=1", "--set", "represent.memory.sequence_length=12"]


def test_train_vae_lstm_and_eval_repr(rt, tiny_dataset, tmp_path, capsys):
    vae = tmp_path / "runs" / "vae"
    assert main(["train", "vae", "--data", str(tiny_dataset), "--target", "ca", "--out", str(vae), *FAST]) == 0
    assert (vae / "vae.pt").is_file()
    lstm = tmp_path / "runs" / "lstm"
    assert main(["train", "lstm", "--data", str(tiny_dataset), "--vae", str(vae), "--out", str(lstm), *FAST]) == 0
    assert (lstm / "memory.pt").is_file()
    capsys.readouterr()
    report = tmp_path / "repr.json"
    assert main(["eval", "repr", "--vae", str(vae), "--data", str(tiny_dataset), "--frames", "8", "--out",
                 str(report), "--threads", "1"]) == 0
    r = json.loads(report.read_text())[0]
    assert r["target"] == "ca" and r["heldout_frames"] > 0 and r["heldout_mse_m2"] >= 0
    assert 0.0 <= r["thin_obstacle_score"] <= 1.0 and r["thin_pixels"] > 0
    assert "thin-obstacle score" in capsys.readouterr().out


def test_train_refuses_a_dataset_of_another_resolution(rt, tiny_dataset, tmp_path, capsys):
    assert main(["train", "vae", "--data", str(tiny_dataset), "--target", "raw", "--profile", "paper",
                 "--out", str(tmp_path / "v")]) == 2
    assert "64x64" in capsys.readouterr().err and not (tmp_path / "v").exists()


def test_thin_obstacle_masks_cover_poles(rt):
    from cmrl_ti.config import Config
    from cmrl_ti.evaluate.representation import thin_obstacle_frames

    depth, mask = thin_obstacle_frames(Config(), frames_per_preset=16)
    assert depth.shape == (32, 64, 64) and mask.shape == depth.shape
    frac = mask.float().mean().item()
    assert 0.002 < frac < 0.5  # poles occupy some, not most, pixels


def test_bench_encoder_prints_json(rt, capsys):
    assert main(["bench", "encoder", "--envs", "16", "--steps", "2", "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mu_lstm_steps_per_s"] > 0 and out["height_px"] == 64
