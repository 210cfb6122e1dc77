"""Evaluation: metrics on hand-built and flown flights, identical scenes across policies, the protocol end to end."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import make_scene

from cmrl_ti.config import Config, EpisodeConfig, SceneConfig
from cmrl_ti.evaluate.metrics import aggregate


def row(**kw):
    base = {"policy": "p", "preset": "small", "radius_m": 2.0, "repetition": 0, "flight": 0, "scene_seed": 1,
            "start_x": 0.0, "start_y": 1.0, "start_z": 3.0, "goal_x": 0.0, "goal_y": 29.0, "goal_z": 3.0,
            "shortest_path_m": 28.0, "outcome": "arrive", "success": True, "time_s": 14.0, "path_m": 28.0,
            "mean_speed_mps": 2.0, "jerk_sum_mps2": 5.6, "end_distance_m": 0.3, "start_goal_distance_m": 28.0}
    base.update(kw)
    base["success"] = base["outcome"] == "arrive"
    return base


def test_aggregate_on_hand_built_flights():
    rows = [
        # repetition 0: a straight flight of known length and time, and a collision
        row(repetition=0, flight=0),
        row(repetition=0, flight=1, outcome="collision", time_s=3.0, path_m=6.0, mean_speed_mps=2.0,
            end_distance_m=21.0),
        # repetition 1: a detour 10 % longer in 16 s, and a timeout
        row(repetition=1, flight=0, path_m=30.8, time_s=16.0, mean_speed_mps=30.8 / 16.0, jerk_sum_mps2=8.4),
        row(repetition=1, flight=1, outcome="timeout", time_s=100.0, path_m=2.0, mean_speed_mps=0.02,
            end_distance_m=26.0),
    ]
    a = aggregate(rows, radii_m=[2.0], repetitions=2)
    assert a["success_rate"] == {"mean": 0.5, "std": 0.0, "per_repetition": [0.5, 0.5]}
    assert a["collision_rate"] == 0.25 and a["timeout_rate"] == 0.25 and a["exceed_rate"] == 0.0
    # Over the two successful flights only:
    assert a["avg_speed_mps"] == pytest.approx((2.0 + 30.8 / 16.0) / 2)
    assert a["path_excess"] == pytest.approx((0.0 + 0.1) / 2)
    assert a["avg_goal_velocity_mps"] == pytest.approx((28 / 14 + 28 / 16) / 2)
    assert a["energy"] == pytest.approx((5.6 / 28 + 8.4 / 28) / 2)
    # Over all flights:
    assert a["relative_end_distance"] == pytest.approx((0.3 + 21 + 0.3 + 26) / 4 / 28)
    assert a["radii"]["2"]["flights"] == 4


def test_success_rate_averages_radii_per_repetition_then_repetitions():
    rows = [row(radius_m=1.8, repetition=0), row(radius_m=2.2, repetition=0, outcome="collision"),
            row(radius_m=1.8, repetition=1), row(radius_m=2.2, repetition=1)]
    a = aggregate(rows, radii_m=[1.8, 2.2], repetitions=2)
    assert a["success_rate"]["per_repetition"] == [0.5, 1.0]
    assert a["success_rate"]["mean"] == 0.75 and a["success_rate"]["std"] == 0.25
    assert a["radii"]["2.2"]["success_rate"]["per_repetition"] == [0.0, 1.0]


class StraightAhead:
    """Accelerates toward the goal up to 2 m/s and holds altitude: a flight of known shape."""

    name = "test/straight"

    def __call__(self, depth_m, state):
        v_fwd = state[:, 5:7].norm(dim=-1)
        act = torch.zeros(state.shape[0], 4)
        act[:, 0] = ((2.0 - v_fwd) * 2.0 / 4.0).clamp(-1, 1)
        return act


def fly_world(cylinders=(), n=1, max_episode_s=100.0):
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(scene=SceneConfig(randomize_endpoints=False), episode=EpisodeConfig(max_episode_s=max_episode_s))
    return World(cfg, pack_scenes([make_scene(list(cylinders))]), num_envs=n)


def test_flown_straight_flight_collision_and_timeout(rt):
    from cmrl_ti.evaluate.flights import fly

    rec = fly(fly_world(), StraightAhead(), record=[0])
    assert rec.outcome == ["arrive"]
    # Start (0, 1, 3), goal (0, 29, 3): arrival 0.4 m short of the goal, along a straight line.
    assert rec.path_m[0] == pytest.approx(28.0 - 0.4, abs=0.06)
    assert rec.end_distance_m[0] < 0.4
    positions, speeds = rec.trajectories[0]
    assert np.abs(positions[:, 0]).max() < 1e-3 and speeds.max() == pytest.approx(2.0, abs=0.05)
    assert rec.time_s[0] == pytest.approx(rec.steps[0] * 0.1)
    rec = fly(fly_world([[0.0, 10.0, 0.01]]), StraightAhead())
    assert rec.outcome == ["collision"] and rec.path_m[0] == pytest.approx(9.0 - 0.16, abs=0.05)
    rec = fly(fly_world(max_episode_s=3.0), lambda d, s: torch.zeros(s.shape[0], 4))
    assert rec.outcome == ["timeout"] and rec.steps[0] == 30 and rec.path_m[0] == 0.0


def test_compaction_gives_the_same_flights(rt):
    from cmrl_ti.evaluate.flights import fly

    w = fly_world([[0.5, 12.0, 0.5]], n=6)
    starts = torch.tensor([[x, 1.0, 3.0] for x in (-6, -3, 0, 1, 3, 6)], dtype=torch.float32)
    goals = starts + torch.tensor([0.0, 28.0, 0.0])
    kw = dict(scene_ids=torch.zeros(6, dtype=torch.long), start_m=starts, goal_m=goals)
    a = fly(w, StraightAhead(), compact_below=0.0, **kw)
    b = fly(w, StraightAhead(), compact_below=0.99, **kw)
    assert a.outcome == b.outcome and "collision" in a.outcome and "arrive" in a.outcome
    assert np.array_equal(a.steps, b.steps) and np.allclose(a.path_m, b.path_m)
    assert np.allclose(a.jerk_sum_mps2, b.jerk_sum_mps2)


def test_protocol_is_deterministic_and_policies_fly_identical_scenes(rt, tmp_path):
    from cmrl_ti.agent.manifest import write_manifest
    from cmrl_ti.evaluate.protocol import build_plan, make_protocol
    from cmrl_ti.evaluate.runner import evaluate

    cfg = dataclasses.replace(Config(), episode=EpisodeConfig(max_episode_s=15.0))
    spec = make_protocol("quick", ("ultra-small", "extra-large"), seed=3, repetitions=1, flights=3)
    plan = build_plan(spec, cfg)
    again = build_plan(spec, cfg)
    assert np.array_equal(plan.start_m, again.start_m) and np.array_equal(plan.goal_m, again.goal_m)
    assert [s.to_json_text() for s in plan.scenes] == [s.to_json_text() for s in again.scenes]
    assert plan.size == 2 * 4 * 3 and len(plan.scenes) == 8
    assert np.all(plan.shortest_path_m >= np.linalg.norm(plan.goal_m - plan.start_m, axis=1) - 1e-6)
    folder = tmp_path / "slow-reactive"
    folder.mkdir()
    write_manifest(folder, name="slow", kind="reactive", camera=cfg.camera, params={"cruise_speed_mps": 1.0})
    rows, samples, _ = evaluate(["baseline/reactive", str(folder)], plan, cfg, batch_envs=10)
    by_policy = {p: [r for r in rows if r["policy"] == p] for p in ("baseline/reactive", str(folder))}
    keys = ("preset", "radius_m", "repetition", "flight", "scene_seed", "start_x", "start_y", "goal_x", "goal_y",
            "shortest_path_m")
    a, b = by_policy.values()
    assert len(a) == len(b) == plan.size
    assert [tuple(r[k] for k in keys) for r in a] == [tuple(r[k] for k in keys) for r in b]
    # The slower variant really flew differently (it is not the same policy twice).
    assert np.mean([r["mean_speed_mps"] for r in b]) < np.mean([r["mean_speed_mps"] for r in a])
    assert samples and all(len(s["positions_m"]) >= 2 for s in samples)


def test_policy_folder_missing_or_for_another_camera_is_refused(rt, tmp_path):
    from cmrl_ti.agent.base import PolicyError
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.manifest import write_manifest
    from cmrl_ti.config import CAMERA_PROFILES

    cfg = Config()
    with pytest.raises(PolicyError, match="does not exist"):
        load_policy(str(tmp_path / "nope"), cfg)
    folder = tmp_path / "paper-policy"
    folder.mkdir()
    (folder / "weights.bin").write_bytes(b"\x00" * 16)
    write_manifest(folder, name="x", kind="reactive", camera=CAMERA_PROFILES["paper"], files=["weights.bin"])
    with pytest.raises(PolicyError, match="trained for camera profile 'paper'.*--profile paper"):
        load_policy(str(folder), cfg)
    assert load_policy(str(folder), cfg.with_profile("paper")).name == str(folder)
    (folder / "weights.bin").write_bytes(b"\x01" * 16)
    with pytest.raises(PolicyError, match="sha256"):
        load_policy(str(folder), cfg.with_profile("paper"))


def test_other_depth_sampling_is_refused_unless_asked_for(rt, tmp_path, capsys):
    from dataclasses import replace

    from cmrl_ti.agent.base import PolicyError
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.manifest import write_manifest
    from cmrl_ti.cli.main import main

    cfg = Config()
    assert cfg.camera.sampling == "footprint"
    folder = tmp_path / "footprint-policy"
    folder.mkdir()
    write_manifest(folder, name="x", kind="reactive", camera=cfg.camera)
    point = replace(cfg, camera=replace(cfg.camera, sampling="point"))
    with pytest.raises(PolicyError, match="footprint sampling.*point sampling.*--set camera.sampling=footprint"):
        load_policy(str(folder), point)
    assert load_policy(str(folder), point, check_sampling=False).name == str(folder)
    narrow = replace(point, camera=replace(point.camera, width_px=32))
    with pytest.raises(PolicyError, match="trained for camera profile"):  # only the sampling may differ
        load_policy(str(folder), narrow, check_sampling=False)
    argv = ["eval", "--policy", str(folder), "--envs", "ultra-small", "--repetitions", "1", "--flights", "2",
            "--set", "episode.max_episode_s=5", "--plan-cache", str(tmp_path / "plans")]
    assert main([*argv, "--set", "camera.sampling=point", "--out", str(tmp_path / "refused")]) == 2
    assert "--set camera.sampling=footprint" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()  # nothing written for a refused policy
    assert not list((tmp_path / "plans").glob("*"))  # refused before any layout was built
    assert main([*argv, "--sampling", "point", "--out", str(tmp_path / "stress")]) == 0
    summary = json.loads((tmp_path / "stress" / "results.json").read_text())
    assert summary["camera"]["sampling"] == "point"
    assert "point sampling" in (tmp_path / "stress" / "table.md").read_text()


def test_eval_cli_writes_every_output_deterministically(rt, tmp_path, capsys):
    from cmrl_ti.cli.main import main
    from cmrl_ti.evaluate.report import validate_results

    argv = ["eval", "--policy", "baseline/reactive", "--envs", "ultra-small,extra-large,mixed", "--repetitions", "1",
            "--flights", "2", "--set", "episode.max_episode_s=20"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "Ultra-small" in out and "Success rate" in out
    a = tmp_path / "a"
    for name in ("results.json", "flights.csv", "table.md", "density.png", "trajectories.png"):
        assert (a / name).stat().st_size > 0, name
    assert (a / "results.json").read_bytes() == (tmp_path / "b" / "results.json").read_bytes()
    summary = json.loads((a / "results.json").read_text())
    validate_results(summary)
    res = summary["results"]["baseline/reactive"]
    assert set(res) == {"ultra-small", "extra-large", "mixed"}
    assert res["mixed"]["flights"] == 4 * 2
    import matplotlib.image as mpimg

    for png in ("density.png", "trajectories.png"):
        img = mpimg.imread(a / png)
        assert img.ndim == 3 and img.std() > 0.05, png


def test_eval_plan_only_fills_the_cache_that_evaluations_read(rt, tmp_path, capsys):
    from cmrl_ti.cli.main import main

    plans = tmp_path / "plans"
    argv = ["eval", "--envs", "ultra-small", "--repetitions", "1", "--flights", "2", "--plan-cache", str(plans)]
    assert main([*argv, "--plan-only", "--no-progress"]) == 0
    first = capsys.readouterr().out
    entries = list(plans.glob("quick-*.npz"))
    assert len(entries) == 1 and "built" in first and entries[0].stem.split("-", 1)[1] in first
    assert "8 flights in 4 layouts" in first  # ultra-small's four radii x one repetition x two flights
    stamp = entries[0].stat().st_mtime_ns
    assert main([*argv, "--plan-only", "--no-progress"]) == 0
    assert "found in the cache" in capsys.readouterr().out
    assert entries[0].stat().st_mtime_ns == stamp  # not rebuilt
    out = tmp_path / "run"
    assert main([*argv, "--policy", "baseline/reactive", "--set", "episode.max_episode_s=5", "--no-progress",
                 "--out", str(out)]) == 0
    assert json.loads((out / "timing.json").read_text())["plan_cached"] == 1.0  # the evaluation used the entry
    assert list(plans.glob("*")) == entries


def test_eval_cli_flies_a_user_scene(rt, tmp_path, capsys):
    from cmrl_ti.cli.main import main

    scene = tmp_path / "mine.json"
    scene.write_text(json.dumps({"format": "cmrl-scene/1", "cylinders": [[0.0, 12.0, 1.0], [3.0, 20.0, 0.02]],
                                 "room": {"min_m": [-10, -2, 0], "max_m": [10, 38, 6]},
                                 "start_m": [0, 1, 3], "goal_m": [0, 29, 3], "shortest_path_m": None}))
    out = tmp_path / "scene-run"
    assert main(["eval", "--policy", "baseline/reactive", "--scene", str(scene), "--flights", "3", "--out", str(out)]) == 0
    summary = json.loads((out / "results.json").read_text())
    assert summary["protocol"]["name"] == "scene"
    assert summary["results"]["baseline/reactive"]["custom"]["flights"] == 3
    assert (out / "trajectories.png").stat().st_size > 0
    assert "flying baseline/reactive" in capsys.readouterr().err  # the progress bar, on stderr
    quiet = tmp_path / "quiet"
    assert main(["eval", "--policy", "baseline/reactive", "--scene", str(scene), "--flights", "3", "--no-progress",
                 "--out", str(quiet)]) == 0
    captured = capsys.readouterr()
    assert "flying" not in captured.err and "Success rate" in captured.out
    assert (quiet / "results.json").read_bytes() == (out / "results.json").read_bytes()


def test_eval_cli_refuses_bad_policy_before_flying(rt, tmp_path, capsys):
    from cmrl_ti.cli.main import main

    assert main(["eval", "--policy", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()





def test_plan_cache_returns_the_identical_plan(tmp_path):
    from cmrl_ti.evaluate.plan_cache import cached_plan, plan_key
    from cmrl_ti.evaluate.protocol import build_plan, make_protocol

    cfg = Config()
    spec = make_protocol("quick", ("mixed",), seed=5, repetitions=1, flights=2)
    calls = []

    def build():
        calls.append(1)
        return build_plan(spec, cfg, workers=1)

    a = cached_plan(spec, cfg, tmp_path, build)
    b = cached_plan(spec, cfg, tmp_path, build)
    assert len(calls) == 1 and b.timing_s.get("plan_cached") == 1.0
    for name in ("scene_index", "radius_m", "repetition", "flight", "start_m", "goal_m", "shortest_path_m"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.preset == b.preset and [s.to_json_text() for s in a.scenes] == [s.to_json_text() for s in b.scenes]
    # Another seed is another key; a corrupt entry is rebuilt.
    other = make_protocol("quick", ("mixed",), seed=6, repetitions=1, flights=2)
    assert plan_key(other, cfg) != plan_key(spec, cfg)
    entry = next(tmp_path.iterdir())
    entry.write_bytes(b"not a plan")
    cached_plan(spec, cfg, tmp_path, build)
    assert len(calls) == 2


def test_plan_cache_key_follows_the_preset_definition_and_the_endpoint_code(monkeypatch):
    """A changed diameter range, or a changed draw_endpoints (sim/plans.py), must not reuse an old entry."""
    import dataclasses
    from pathlib import Path

    from cmrl_ti.config import sim as sim_config
    from cmrl_ti.evaluate.plan_cache import plan_key
    from cmrl_ti.evaluate.protocol import make_protocol
    from cmrl_ti.sim import plans

    cfg = Config()
    spec = make_protocol("quick", ("mixed",), seed=5, repetitions=1, flights=2)
    before = plan_key(spec, cfg)
    presets = dict(sim_config.SCENE_PRESETS)  # read-only mapping: swap in an edited copy
    wider = dataclasses.replace(presets["mixed"], diameter_range_m=(0.01, 6.0))
    monkeypatch.setattr(sim_config, "SCENE_PRESETS", {**presets, "mixed": wider})
    assert plan_key(spec, cfg) != before
    same = dataclasses.replace(wider, diameter_range_m=presets["mixed"].diameter_range_m)
    monkeypatch.setattr(sim_config, "SCENE_PRESETS", {**presets, "mixed": same})
    assert plan_key(spec, cfg) == before  # the same definition again: the same key
    source = Path(plans.__file__).read_bytes()
    real_read = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda self: source + b"# edited" if self == Path(plans.__file__)
                        else real_read(self))
    assert plan_key(spec, cfg) != before


def test_single_obstacle_plan_puts_one_cylinder_on_the_line():
    from cmrl_ti.config import Config
    from cmrl_ti.evaluate.single_obstacle import build_single_obstacle_plan

    cfg = Config()
    sop = build_single_obstacle_plan(cfg, flights=1, seed=3, diameters_m=(0.01, 1.0, 5.0), distances_m=(8.0, 20.0),
                                     offset_fractions=(0.0, 0.5, -0.5))
    plan = sop.plan
    assert plan.size == 3 * 2 * 3 and len(plan.scenes) == plan.size
    body, clearance = cfg.airframe.body_radius_m, cfg.arena.endpoint_clearance_m
    for f in range(plan.size):
        cyl = plan.scenes[plan.scene_index[f]].cylinders_m
        assert cyl.shape == (1, 3) and cyl[0, 2] == sop.diameter_m[f] / 2
        s, g, c = plan.start_m[f], plan.goal_m[f], cyl[0, :2]
        u = (g - s)[:2] / np.linalg.norm((g - s)[:2])
        along = float(np.dot(c - s[:2], u))
        across = float(u[0] * (c - s[:2])[1] - u[1] * (c - s[:2])[0])  # positive: left of the line
        assert along == pytest.approx(sop.distance_m[f], abs=1e-9)
        assert across == pytest.approx(sop.offset_m[f], abs=1e-9)
        assert abs(across) < cyl[0, 2] + body  # a straight flight would hit it
        for p in (s, g):
            assert np.hypot(*(p[:2] - c)) - cyl[0, 2] >= clearance
        assert plan.shortest_path_m[f] > np.linalg.norm(g - s)  # the path has to go around
    with pytest.raises(ValueError, match="closer than arena.endpoint_clearance_m"):
        build_single_obstacle_plan(cfg, flights=1, diameters_m=(5.0,), distances_m=(3.0,), offset_fractions=(0.0,))


def test_single_obstacle_summary_counts_per_diameter(tmp_path):
    from cmrl_ti.config import Config
    from cmrl_ti.evaluate.single_obstacle import (
        build_single_obstacle_plan,
        format_single_obstacle,
        summarize_single_obstacle,
        write_single_obstacle,
    )

    sop = build_single_obstacle_plan(Config(), flights=2, diameters_m=(0.01, 5.0), distances_m=(8.0,),
                                     offset_fractions=(0.0,))
    rows = [row(policy="p", flight=f, outcome="arrive" if sop.diameter_m[f] < 1 or f % 2 else "collision")
            for f in range(sop.plan.size)]
    summary = summarize_single_obstacle(sop, rows, ["p"])
    assert summary["policies"]["p"]["by_diameter"]["0.01"]["success"] == 1.0
    assert summary["policies"]["p"]["by_diameter"]["5"]["success"] == 0.5
    assert "| 1 cm | 1.00 |" in format_single_obstacle(summary)
    paths = write_single_obstacle(tmp_path, summary, rows)
    assert all(p.is_file() for p in paths.values())
