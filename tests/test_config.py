"""Typed configuration: defaults, YAML round trip, overrides, and errors that name the key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from cmrl_ti.config import CAMERA_PROFILES, SCENE_PRESETS, Config, ConfigError, ScenePreset
from cmrl_ti.config.io import from_dict, load_config, save_yaml, to_dict


def test_defaults_match_the_paper_and_release():
    cfg = Config()
    assert cfg.reward.r_collision == -10.0 and cfg.reward.lambda_d == -0.01 and cfg.reward.v_max_mps == 3.0
    assert cfg.dynamics.accel_limit_mps2 == (4.0, 4.0, 1.0) and cfg.dynamics.yaw_rate_limit_radps == 0.6
    assert cfg.dynamics.control_hz * cfg.dynamics.substeps >= 100
    assert cfg.episode.arrive_radius_m == 0.4 and cfg.airframe.body_radius_m == 0.15
    assert cfg.scene.resolved_radius_m == 3.5 and cfg.camera.profile == "cpu"
    assert CAMERA_PROFILES["paper"].width_px == 256 and CAMERA_PROFILES["paper"].hfov_deg == 70.0
    assert set(SCENE_PRESETS) == {"nominal", "ultra-small", "small", "medium", "large", "extra-large", "mixed"}
    assert SCENE_PRESETS["ultra-small"].diameter_range_m == (0.01, 0.05)
    assert SCENE_PRESETS["mixed"].diameter_range_m == (0.01, 5.0)


def test_presets_keep_traversable_gaps():
    # Densest radius minus the largest diameter leaves more than a metre between two cylinders of one preset,
    # except `mixed`, whose generator shrinks cylinders to keep the gap (tested in test_scene).
    for p in SCENE_PRESETS.values():
        if p.name != "mixed":
            assert p.density_radii_m[0] - p.diameter_range_m[1] >= 1.0, p.name


def test_yaml_round_trip(tmp_path):
    cfg = dataclasses.replace(Config(), num_envs=7).with_profile("paper")
    path = tmp_path / "cfg.yaml"
    save_yaml(cfg, path)
    assert load_config(path) == cfg
    assert from_dict(Config, to_dict(cfg)) == cfg


def test_overrides_and_profile_precedence(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("camera:\n  profile: paper\n  max_range_m: 12.0\nnum_envs: 3\n")
    cfg = load_config(path, ["dynamics.substeps=20", "scene.preset=mixed"])
    assert cfg.camera.width_px == 256 and cfg.camera.max_range_m == 12.0 and cfg.num_envs == 3
    assert cfg.dynamics.substeps == 20 and cfg.scene.preset == "mixed"
    assert load_config(path, profile="cpu").camera.width_px == 64


@pytest.mark.parametrize("overrides,key", [
    (["airframe.body_radius_m=-0.1"], "airframe.body_radius_m"),
    (["camera.hfov_deg=200"], "camera.hfov_deg"),
    (["scene.preset=tiny"], "scene.preset"),
    (["scene.radius_m=-2"], "scene.radius_m"),
    (["dynamics.lag_time_constant_range_s=[0.3, 0.1]"], "dynamics.lag_time_constant_range_s"),
    (["camera.widht_px=10"], "camera.widht_px"),
    (["reward.lambda_d=fast"], "reward.lambda_d"),
    (["num_envs=0"], "num_envs"),
    (["camera.sampling=bilinear"], "camera.sampling"),
    (["train.memory_swap=0.6", "train.memory_hold=0.5"], "train.memory_hold"),
    (["train.memory_gain_range=[0.5, 0.2]"], "train.memory_gain_range"),
])
def test_bad_values_fail_naming_the_key(overrides, key):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=overrides)
    assert str(exc.value).startswith(key + ":"), str(exc.value)


def test_preset_diameter_range_upside_down():
    with pytest.raises(ConfigError, match="upside down"):
        ScenePreset(name="x", diameter_range_m=(0.5, 0.1), density_radii_m=(2.0,), default_radius_m=2.0)


def test_unknown_top_level_key_and_bad_file(tmp_path):
    with pytest.raises(ConfigError, match="^rewards: unknown key"):
        from_dict(Config, {"rewards": {}})
    bad = tmp_path / "bad.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")


def test_partial_sections_keep_their_defaults(tmp_path):
    """A YAML section that names one field of a nested block keeps that block's other defaults."""
    path = tmp_path / "partial.yaml"
    path.write_text("train:\n  final:\n    select: last\n")
    cfg = load_config(path)
    assert cfg.train.final.select == "last"
    assert cfg.train.final.max_iterations == Config().train.final.max_iterations


def test_paper_configuration_undoes_every_departure():
    root = Path(__file__).resolve().parents[1]
    paper = load_config(root / "assets" / "configs" / "paper.yaml")
    default = Config()
    assert default.scene.radius_range_m is not None and paper.scene.radius_range_m is None
    assert paper.scene.resolved_radius_m == 3.5
    assert default.train.final_radius_range_m is not None and paper.train.final_radius_range_m is None
    assert (paper.train.final.select, paper.train.eval_protocol) == ("last", "training")
    assert paper.train.coverage.noisy_fraction == paper.train.coverage.wall_fraction == 0.0
    assert paper.represent.memory.carry_state is False
    assert default.train.final_rows.fraction > 0 and paper.train.final_rows.fraction == 0
    assert (default.train.memory_features, paper.train.memory_features) == ("latent_now", "hidden")
    assert default.train.memory_swap > 0 and paper.train.memory_swap == 0
    assert len(default.train.calibrate.gains) > 1 and paper.train.calibrate.gains == (1.0,)
