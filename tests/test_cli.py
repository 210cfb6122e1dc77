"""The ``cmrl`` command, run in-process through its entry point: real files in, real files out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmrl_ti.cli.main import main
from cmrl_ti.sim.scene import Scene, generate_scene


def test_scene_generate_and_show(tmp_path, capsys):
    out, png = tmp_path / "scene.json", tmp_path / "top.png"
    assert main(["scene", "generate", "--preset", "mixed", "--seed", "4", "--out", str(out), "--png", str(png)]) == 0
    line = capsys.readouterr().out.strip()
    assert "cylinders" in line and "shortest path" in line and len(line.splitlines()) == 1
    assert Scene.load(out) == generate_scene("mixed", 4.5, 4)  # radius defaults to the preset's
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["scene", "show", "--scene", str(out)]) == 0


@pytest.mark.parametrize("argv,message", [
    (["scene", "generate", "--preset", "huge", "--out", "x.json"], "unknown preset 'huge'"),
    (["scene", "generate", "--radius", "-1", "--out", "x.json"], "--radius must be positive"),
    (["render", "--scene", "missing.json", "--pose=0,5,3,0,0,0", "--out", "d.npy"], "missing.json"),
    (["scene", "generate", "--set", "airframe.body_radius_m=-1", "--out", "x.json"], "airframe.body_radius_m"),
])
def test_bad_input_is_one_clear_line(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("cmrl: error:") and message in err and "Traceback" not in err
    assert not (tmp_path / "x.json").exists()


def test_render_with_negative_pose_values(rt, tmp_path, capsys):
    scene = tmp_path / "scene.json"
    generate_scene("nominal", 3.5, 1).save(scene)
    out, png = tmp_path / "depth.npy", tmp_path / "depth.png"
    assert main(["render", "--scene", str(scene), "--pose=-3,5,1.5,0,0,1.57", "--out", str(out), "--png", str(png)]) == 0
    depth = np.load(out)
    assert depth.shape == (64, 64) and depth.dtype == np.float32
    assert 0.0 < depth.min() and depth.max() <= 10.0
    assert png.stat().st_size > 1000
    assert main(["render", "--scene", str(scene), "--pose=0,5,3,0,0,0", "--profile", "paper", "--out", str(out)]) == 0
    assert np.load(out).shape == (256, 256)
    capsys.readouterr()
    assert main(["render", "--scene", str(scene), "--pose=0,5,30,0,0,0", "--out", str(out)]) == 2
    assert "outside the room" in capsys.readouterr().err


def test_bench_sim_prints_json(rt, capsys):
    assert main(["bench", "sim", "--envs", "8", "--steps", "2", "--reference-steps", "1", "--pool", "2"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("env_steps_per_s", "render_frames_per_s", "reference_env_steps_per_s", "speedup_vs_reference"):
        assert report[key] > 0, key
    assert report["envs"] == 8 and report["profile"] == "cpu"


def test_demo_renders_and_flies(rt, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--flights", "2", "--seed", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flights"] == 2 and sum(summary["outcomes"].values()) == 2
    for name in ("depth_start.png", "flights.png", "scene.json", "depth_start.npy"):
        assert (out / name).stat().st_size > 0, name
    assert "success rate" in capsys.readouterr().out


def test_train_from_stage_offers_every_pipeline_stage():
    """``--from-stage`` lists the pipeline's stages, in order (the refit round included)."""
    from cmrl_ti.cli.main import build_parser
    from cmrl_ti.train.pipeline import STAGES

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    action = next(a for a in sub.choices["train"]._actions if a.dest == "from_stage")
    assert tuple(action.choices) == STAGES


def test_dataset_collect_with_coverage_records_the_configured_mix(rt, tmp_path, capsys):
    """``--coverage`` flies ``train.coverage``'s kinds; without it every episode is the policy's own."""
    from cmrl_ti.represent.dataset import read_manifest

    common = ["dataset", "collect", "--policy", "baseline/reactive", "--episodes", "4", "--envs", "4", "--pool", "2",
              "--set", "episode.max_episode_s=1.0", "--set", "camera.width_px=32", "--set", "camera.height_px=32"]
    mix = ["--set", "train.coverage.noisy_fraction=0.25", "--set", "train.coverage.yaw_fraction=0.0",
           "--set", "train.coverage.wall_fraction=0.5"]
    assert main(common + mix + ["--coverage", "--out", str(tmp_path / "mixed")]) == 0
    assert "plain 1, noisy 1, wall 2" in capsys.readouterr().out
    manifest = read_manifest(tmp_path / "mixed")
    assert manifest["kinds"] == {"plain": 1, "noisy": 1, "yaw": 0, "wall": 2} and manifest["collect"]["coverage"]
    assert main(common + mix + ["--out", str(tmp_path / "own")]) == 0
    assert read_manifest(tmp_path / "own")["kinds"] == {"plain": 4, "noisy": 0, "yaw": 0, "wall": 0}
