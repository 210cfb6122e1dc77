"""The outputs of ``cmrl eval``: schema, flights.csv round trip, the paper's table, figures, write_report."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from cmrl_ti.evaluate import report
from cmrl_ti.sim.scene import generate_scene

POLICIES = ["baseline/reactive", "policies/cmrl"]
RADII = {"ultra-small": [1.8, 2.2], "extra-large": [6.0, 7.0], "mixed": [4.0, 5.0]}


def _rate(per_rep):
    return {"mean": float(np.mean(per_rep)), "std": float(np.std(per_rep)), "per_repetition": list(per_rep)}


def _preset_result(mean, std, speed, radii, good):
    """A (policy, preset) entry whose headline success rate is ``mean ± std`` (set by hand for the table test)."""
    per_radius = {f"{r:g}": {"radius_m": r, "flights": 4, "avg_speed_mps": speed,
                             "success_rate": _rate([min(1.0, good * (0.6 + 0.1 * i + 0.05 * k)) for k in range(2)])}
                  for i, r in enumerate(radii)}
    return {"success_rate": {"mean": mean, "std": std, "per_repetition": [mean - std, mean + std]},
            "collision_rate": 1.0 - mean, "exceed_rate": 0.0, "timeout_rate": 0.0, "avg_speed_mps": speed,
            "path_excess": None if speed is None else 0.12, "avg_goal_velocity_mps": speed,
            "energy": None if speed is None else 3.5, "relative_end_distance": 0.2, "flights": 8, "radii": per_radius}


def make_summary():
    table = {  # (mean, std, speed) per policy, per preset
        "ultra-small": [(0.30, 0.05, 1.22), (0.77, 0.04, 2.08)],
        "extra-large": [(0.50, 0.10, None), (0.50, 0.02, 1.68)],  # a tie in success, a missing speed
        "mixed": [(0.58, 0.03, 1.90), (0.81, 0.06, 1.89)],
    }
    results = {p: {preset: _preset_result(*table[preset][j], RADII[preset], good=0.5 + 0.4 * j)
                   for preset in RADII} for j, p in enumerate(POLICIES)}
    return {
        "format": "cmrl-results/1",
        "protocol": {"name": "quick", "repetitions": 2, "flights": 2, "seed": 0, "presets": list(RADII),
                     "radii_m": RADII},
        "camera": {"profile": "cpu", "width_px": 64, "height_px": 64, "hfov_deg": 90.0, "max_range_m": 10.0,
                   "sampling": "center"},
        "policies": list(POLICIES),
        "results": results,
    }


def make_rows():
    rng = np.random.default_rng(0)
    rows = []
    for policy in POLICIES:
        for preset, radii in RADII.items():
            for radius in radii:
                for rep in range(2):
                    for flight in range(2):
                        outcome = ["arrive", "collision", "exceed", "timeout", "diverged"][int(rng.integers(5))]
                        t, length = float(rng.uniform(5, 20)), float(rng.uniform(28, 40))
                        rows.append({
                            "policy": policy, "preset": preset, "radius_m": radius, "repetition": rep,
                            "flight": flight, "scene_seed": int(rng.integers(2**62)),
                            "start_x": float(rng.normal()), "start_y": 1.0, "start_z": 3.0, "goal_x": 0.1 / 3,
                            "goal_y": 29.0, "goal_z": 3.0, "shortest_path_m": 28.0 + 1e-9, "outcome": outcome,
                            "success": outcome == "arrive", "time_s": t, "path_m": length,
                            "mean_speed_mps": length / t, "jerk_sum_mps2": float(rng.uniform(50, 100)),
                            "end_distance_m": float(rng.uniform(0, 20)), "start_goal_distance_m": 28.0,
                        })
    return rows


def make_samples():
    scenes = {"ultra-small": generate_scene("ultra-small", 2.0, 0),
              "extra-large": generate_scene("extra-large", 6.5, 0), "mixed": generate_scene("mixed", 4.5, 0)}
    samples = []
    for j, policy in enumerate(POLICIES):
        for preset, scene in scenes.items():
            for flight in range(2):
                start, goal = np.array(scene.start_m), np.array(scene.goal_m)
                s = np.linspace(0.0, 1.0 if flight == 0 else 0.6, 80)
                pos = start + s[:, None] * (goal - start)
                pos[:, 0] += 2.0 * (j + 1) * np.sin(6.0 * s) * (1 if flight == 0 else -1)  # a visible detour
                samples.append({"policy": policy, "preset": preset, "radius_m": scene.radius_m, "repetition": 0,
                                "flight": flight, "scene": scene, "positions_m": pos,
                                "speeds_mps": np.linspace(0.5, 3.5, len(pos)), "success": flight == 0,
                                "start_m": scene.start_m, "goal_m": scene.goal_m})
    return samples


def _assert_image(path, min_std=0.05):
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert float(img[..., :3].std()) > min_std, f"{path.name} looks blank"


def _table_cells(text):
    lines = [line for line in text.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


# ----------------------------------------------------------------------------------------------------------------------


def test_schema_is_draft_2020_12_and_accepts_the_valid_summary():
    from jsonschema import Draft202012Validator

    schema = report.load_schema()
    Draft202012Validator.check_schema(schema)
    assert schema["properties"]["format"] == {"const": report.RESULTS_FORMAT}
    report.validate_results(make_summary())


def _break(path, value=None, delete=False):
    summary = make_summary()
    node = summary
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return summary


@pytest.mark.parametrize("path,value,delete,message", [
    (["results", "policies/cmrl", "mixed", "collision_rate"], 1.2, False,
     '$.results["policies/cmrl"].mixed.collision_rate: 1.2 is greater than the maximum of 1'),
    (["results", "baseline/reactive", "ultra-small", "success_rate", "per_repetition", 1], -0.1, False,
     '$.results["baseline/reactive"]["ultra-small"].success_rate.per_repetition[1]'),
    (["results", "policies/cmrl", "extra-large", "radii", "6", "flights"], None, True,
     """$.results["policies/cmrl"]["extra-large"].radii["6"]: 'flights' is a required property"""),
    (["camera", "max_range_m"], None, True, "$.camera: 'max_range_m' is a required property"),
    (["format"], "cmrl-results/2", False, "$.format: 'cmrl-results/1' was expected"),
    (["protocol", "extra"], 1, False, "$.protocol: Additional properties are not allowed"),
    (["timing"], {"wall_s": 1.0}, False, "Additional properties are not allowed"),
    (["results", "policies/cmrl", "mixed", "avg_speed_mps"], float("nan"), False,
     '$.results["policies/cmrl"].mixed.avg_speed_mps'),
    (["policies"], ["policies/cmrl"], False, "do not match $.policies"),
])
def test_schema_rejects_broken_summaries_naming_the_path(path, value, delete, message):
    with pytest.raises(ValueError) as info:
        report.validate_results(_break(path, value, delete))
    assert message in str(info.value)


def test_results_json_is_sorted_validated_and_never_nan(tmp_path):
    summary = make_summary()
    summary["results"]["policies/cmrl"]["mixed"]["avg_speed_mps"] = float("nan")  # no successful flight
    summary["results"]["policies/cmrl"]["mixed"]["energy"] = np.float64("nan")
    summary["results"]["policies/cmrl"]["mixed"]["flights"] = np.int64(8)
    path = tmp_path / "results.json"
    report.write_results_json(summary, path)
    text = path.read_text()
    assert "NaN" not in text and "nan" not in text.lower().replace("name", "") and text.endswith("}\n")
    back = json.loads(text)
    assert back["results"]["policies/cmrl"]["mixed"]["avg_speed_mps"] is None
    assert back["results"]["policies/cmrl"]["mixed"]["energy"] is None
    assert back["results"]["policies/cmrl"]["mixed"]["flights"] == 8
    assert text == json.dumps(back, indent=2, sort_keys=True) + "\n"
    report.validate_results(back)

    bad = make_summary()
    bad["results"]["policies/cmrl"]["mixed"]["success_rate"]["mean"] = float("nan")  # null is not allowed here
    with pytest.raises(ValueError, match=r"success_rate\.mean.*turned into null"):
        report.write_results_json(bad, tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temporary file left behind


def test_flights_csv_round_trip(tmp_path):
    rows = make_rows()
    rows[0]["time_s"] = float("nan")
    rows[1]["scene_seed"] = np.int64(2**62 + 3)
    rows[2]["success"] = np.bool_(rows[2]["outcome"] == "arrive")
    path = tmp_path / "flights.csv"
    report.write_flights_csv(rows, path)
    assert path.read_text().splitlines()[0] == ",".join(report.FLIGHT_COLUMNS)
    back = report.read_flights_csv(path)
    assert len(back) == len(rows)
    assert math.isnan(back[0]["time_s"])
    back[0]["time_s"] = rows[0]["time_s"] = 0.0
    for got, want in zip(back, rows):
        assert list(got) == list(report.FLIGHT_COLUMNS)
        assert got == want
        assert type(got["repetition"]) is int and type(got["success"]) is bool and type(got["radius_m"]) is float
    assert back[1]["scene_seed"] == 2**62 + 3 and back[0]["goal_x"] == 0.1 / 3  # exact, not rounded


@pytest.mark.parametrize("change,message", [
    ({"outcome": "crashed"}, "outcome: expected one of"),
    ({"success": True, "outcome": "collision"}, "disagrees with outcome"),
    ({"repetition": 1.5}, "repetition: expected an integer"),
    ({"extra": 1}, "unexpected columns ['extra']"),
])
def test_flights_csv_rejects_bad_rows(tmp_path, change, message):
    rows = make_rows()
    rows[3].update(change)
    with pytest.raises(ValueError, match="flights row 3") as info:
        report.write_flights_csv(rows, tmp_path / "f.csv")
    assert message in str(info.value)
    assert not (tmp_path / "f.csv").exists()


def test_table_layout_bold_and_dashes():
    text = report.format_table(make_summary())
    cells = _table_cells(text)
    assert cells[0] == ["Environment", "Success rate: reactive", "Success rate: cmrl",
                        "Average speed (m/s): reactive", "Average speed (m/s): cmrl"]
    assert all(c.endswith(":") for c in cells[1][1:]) and cells[1][0].startswith(":")
    body = {row[0]: row[1:] for row in cells[2:]}
    assert [row[0] for row in cells[2:]] == ["Ultra-small", "Extra-large", "Mixed"]  # protocol order
    assert body["Ultra-small"] == ["0.30 ± 0.05", "**0.77 ± 0.04**", "1.22", "**2.08**"]
    assert body["Extra-large"] == ["**0.50 ± 0.10**", "**0.50 ± 0.02**", "–", "**1.68**"]  # tie, missing speed
    assert body["Mixed"] == ["0.58 ± 0.03", "**0.81 ± 0.06**", "**1.90**", "1.89"]
    assert "Protocol `quick`" in text


def test_table_keeps_full_names_when_short_ones_collide():
    summary = make_summary()
    summary["policies"] = ["a/cmrl", "b/cmrl"]
    summary["results"] = dict(zip(summary["policies"], summary["results"].values()))
    assert _table_cells(report.format_table(summary))[0][1:3] == ["Success rate: a/cmrl", "Success rate: b/cmrl"]


def test_density_plot_is_not_blank(tmp_path):
    path = tmp_path / "density.png"
    report.plot_density(make_summary(), path)
    _assert_image(path)


def test_density_plot_falls_back_to_the_presets_present(tmp_path):
    summary = make_summary()
    summary["protocol"]["presets"] = ["nominal"]
    summary["protocol"]["radii_m"] = {"nominal": [3.5]}
    for policy in POLICIES:
        entry = copy.deepcopy(summary["results"][policy]["mixed"])
        entry["radii"] = {"3.5": {**entry["radii"]["4"], "radius_m": 3.5}}
        summary["results"][policy] = {"nominal": entry}
    report.validate_results(summary)
    path = tmp_path / "density.png"
    report.plot_density(summary, path)
    _assert_image(path)


def test_trajectory_plot_is_not_blank(tmp_path):
    path = tmp_path / "traj.png"
    report.plot_trajectories(make_samples(), path)
    _assert_image(path)
    only_mixed = [s for s in make_samples() if s["preset"] == "mixed"]  # no ultra-small / extra-large: fall back
    report.plot_trajectories(only_mixed, tmp_path / "mixed.png")
    _assert_image(tmp_path / "mixed.png")


def test_write_report_writes_all_five_files(tmp_path):
    out = tmp_path / "eval" / "run"
    summary = make_summary()
    summary["results"]["baseline/reactive"]["mixed"]["path_excess"] = float("nan")
    paths = report.write_report(out, summary, make_rows(), make_samples())
    names = {"results": "results.json", "flights": "flights.csv", "table": "table.md", "density": "density.png",
             "trajectories": "trajectories.png"}
    assert {k: p.name for k, p in paths.items()} == names
    assert sorted(p.name for p in out.iterdir()) == sorted(names.values())  # nothing else, no temporary files
    text = paths["results"].read_text()
    assert "NaN" not in text and json.loads(text)["results"]["baseline/reactive"]["mixed"]["path_excess"] is None
    assert report.read_flights_csv(paths["flights"]) == make_rows()
    assert paths["table"].read_text() == report.format_table(summary)
    _assert_image(paths["density"])
    _assert_image(paths["trajectories"])


def test_write_report_checks_before_writing(tmp_path):
    broken = make_summary()
    broken["format"] = "cmrl-results/0"
    with pytest.raises(ValueError, match=r"\$\.format"):
        report.write_report(tmp_path / "out", broken, make_rows(), make_samples())
    assert not (tmp_path / "out").exists()
