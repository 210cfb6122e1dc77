"""``cmrl eval compare``: variants grouped over training runs, on results.json documents written by cmrl eval."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import ttest_ind, wilcoxon
from test_report import make_summary

from cmrl_ti.cli.main import main
from cmrl_ti.evaluate import compare, report


def one_run(tmp_path, name, rates, *, seed=0, policy="runs/x/policy", layouts=None):
    """A results folder holding one policy whose success rate per preset is ``rates[preset]``; ``layouts``
    (preset -> one list of per-repetition rates per radius, ascending) sets the per-layout rates."""
    summary = make_summary()
    entry = summary["results"]["policies/cmrl"]
    summary["policies"] = [policy]
    summary["protocol"]["seed"] = seed
    summary["results"] = {policy: {}}
    for preset, rate in rates.items():
        res = copy.deepcopy(entry[preset])
        res["success_rate"] = {"mean": rate, "std": 0.0, "per_repetition": [rate, rate]}
        for radius_rates, key in zip((layouts or {}).get(preset, ()), sorted(res["radii"], key=float)):
            res["radii"][key]["success_rate"]["per_repetition"] = list(radius_rates)
        summary["results"][policy][preset] = res
    folder = tmp_path / name
    folder.mkdir()
    report.write_results_json(summary, folder / "results.json")
    return folder


RUNS = {  # label -> success rate per run, at (ultra-small, extra-large)
    "CMRL": [(0.968, 0.997), (0.975, 0.976), (0.970, 0.990)],
    "CaRL": [(0.973, 0.999), (0.983, 0.995)],
}


def write_runs(tmp_path):
    specs = []
    for label, runs in RUNS.items():
        for i, (us, xl) in enumerate(runs):
            folder = one_run(tmp_path, f"{label}-{i}", {"ultra-small": us, "extra-large": xl})
            specs.append(f"{label}={folder}")
    return specs


def test_groups_runs_by_label_with_mean_std_range_and_welch_test(tmp_path):
    result = compare.compare(compare.load_scores(write_runs(tmp_path)))
    assert result["labels"] == ["CMRL", "CaRL"]
    assert result["presets"] == ["ultra-small", "extra-large"]
    for j, preset in enumerate(result["presets"]):
        cmrl = [r[j] for r in RUNS["CMRL"]]
        carl = [r[j] for r in RUNS["CaRL"]]
        ref, other = result["results"][preset]["CMRL"], result["results"][preset]["CaRL"]
        assert ref["runs"] == 3 and other["runs"] == 2
        assert ref["mean"] == pytest.approx(sum(cmrl) / 3)
        mean = sum(cmrl) / 3
        assert ref["std"] == pytest.approx((sum((v - mean) ** 2 for v in cmrl) / 2) ** 0.5)  # sample std
        assert (ref["min"], ref["max"]) == (min(cmrl), max(cmrl))
        assert "diff_vs_reference" not in ref
        assert other["diff_vs_reference"] == pytest.approx(sum(carl) / 2 - mean)
        assert other["p_vs_reference"] == pytest.approx(ttest_ind(carl, cmrl, equal_var=False).pvalue)


def test_table_bolds_the_best_mean_and_shows_the_difference(tmp_path):
    text = compare.format_compare_table(compare.compare(compare.load_scores(write_runs(tmp_path))))
    us = next(line for line in text.splitlines() if line.startswith("| Ultra-small"))
    cells = [c.strip() for c in us.strip("|").split("|")]
    assert cells[1].startswith("0.971 ± 0.004 [0.968–0.975] (3)")
    assert cells[2] == "**0.978 ± 0.007 [0.973–0.983] (2)**"
    assert cells[3].startswith("+0.007 (p=")


def test_single_runs_have_no_spread_and_no_test(tmp_path):
    a = one_run(tmp_path, "a", {"ultra-small": 0.9})
    b = one_run(tmp_path, "b", {"ultra-small": 0.8})
    result = compare.compare(compare.load_scores([f"A={a}", f"B={b}"]))
    assert result["results"]["ultra-small"]["A"]["std"] is None
    assert result["results"]["ultra-small"]["B"]["p_vs_reference"] is None
    line = next(x for x in compare.format_compare_table(result).splitlines() if x.startswith("| Ultra-small"))
    assert "**0.900 (1)**" in line and "-0.100" in line and "p=" not in line
    c = one_run(tmp_path, "c", {"ultra-small": 0.8969})
    d = one_run(tmp_path, "d", {"ultra-small": 0.8991})  # equal at two decimals, not at the three shown
    line = next(x for x in compare.format_compare_table(compare.compare(compare.load_scores([f"C={c}", f"D={d}"])))
                .splitlines() if x.startswith("| Ultra-small"))
    assert "| 0.897 (1) |" in line and "**0.899 (1)**" in line


def test_pairs_layouts_and_tests_their_differences(tmp_path):
    # two radii x two repetitions per preset in make_summary; the layouts are (radius, repetition) pairs
    a = one_run(tmp_path, "a", {"extra-large": 0.95}, layouts={"extra-large": [[1.0, 0.8], [1.0, 1.0]]})
    b1 = one_run(tmp_path, "b1", {"extra-large": 0.98}, layouts={"extra-large": [[1.0, 1.0], [0.9, 1.0]]})
    b2 = one_run(tmp_path, "b2", {"extra-large": 0.98}, layouts={"extra-large": [[1.0, 0.9], [1.0, 1.0]]})
    result = compare.compare(compare.load_scores([f"A={a}", f"B={b1}", f"B={b2}"]))
    lay = result["results"]["extra-large"]["B"]["layouts_vs_reference"]
    diff = np.array([1.0, 0.95, 0.95, 1.0]) - np.array([1.0, 0.8, 1.0, 1.0])  # B's runs averaged per layout
    assert lay["layouts"] == 4
    assert lay["mean_diff"] == pytest.approx(diff.mean())
    assert lay["p"] == pytest.approx(wilcoxon(diff[diff != 0]).pvalue)
    lo, hi = lay["ci95"]
    assert diff.min() <= lo <= lay["mean_diff"] <= hi <= diff.max()
    assert "layouts_vs_reference" not in result["results"]["extra-large"]["A"]
    line = next(x for x in compare.format_compare_table(result).splitlines() if x.startswith("| Extra-large"))
    assert line.rstrip(" |").endswith(f"[{lo:+.4f}, {hi:+.4f}] (p={lay['p']:.2f}), 4")


def test_layout_pairing_is_left_out_when_layouts_tie_or_do_not_match():
    assert compare._layout_paired([(1.0, 0.5)], [(1.0, 0.5)])["p"] is None  # every layout ties: no test
    assert compare._layout_paired([(1.0, 0.5)], [(1.0, 0.5, 1.0)]) is None
    assert compare._layout_paired([()], [()]) is None
    assert (compare._p_text(0.001), compare._p_text(0.07)) == ("p<0.01", "p=0.07")


def test_refuses_runs_flown_on_different_flights(tmp_path):
    a = one_run(tmp_path, "a", {"ultra-small": 0.9}, seed=3)
    b = one_run(tmp_path, "b", {"ultra-small": 0.8}, seed=4)
    with pytest.raises(ValueError, match="not flown on the same flights"):
        compare.compare(compare.load_scores([f"A={a}", f"B={b}"]))


def test_picks_one_policy_of_several_by_short_name(tmp_path):
    folder = tmp_path / "both"
    folder.mkdir()
    report.write_results_json(make_summary(), folder / "results.json")  # baseline/reactive and policies/cmrl
    with pytest.raises(ValueError, match="holds 2 policies"):
        compare.load_scores([f"X={folder}"])
    scores = compare.load_scores([f"X={folder}:cmrl", f"Y={folder}:baseline/reactive"])
    by = {(s.label, s.preset): s.success_rate for s in scores}
    assert by["X", "ultra-small"] == 0.77 and by["Y", "ultra-small"] == 0.30
    with pytest.raises(ValueError, match="no policy 'vanilla'"):
        compare.load_scores([f"X={folder}:vanilla"])


def test_refuses_a_run_given_twice_and_names_the_file_of_a_broken_one(tmp_path):
    a = one_run(tmp_path, "a", {"ultra-small": 0.9})
    with pytest.raises(ValueError, match="already given as 'A="):
        compare.load_scores([f"A={a}", f"B={a}/results.json"])
    broken = json.loads((a / "results.json").read_text())
    broken["format"] = "other"
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "results.json").write_text(json.dumps(broken))
    with pytest.raises(ValueError, match=r"b: results: \$\.format"):
        compare.load_scores([f"B={tmp_path / 'b'}"])


@pytest.mark.parametrize("spec, message", [("CMRL", "expected LABEL=RESULTS_DIR"), ("=x", "expected LABEL")])
def test_bad_run_specs_are_named(spec, message):
    with pytest.raises(ValueError, match=message):
        compare.parse_run_spec(spec)


def test_run_spec_splits_the_policy_off_the_last_colon(tmp_path):
    assert compare.parse_run_spec("A=missing") == ("A", Path("missing"), None)
    assert compare.parse_run_spec("A=r/x:runs/p") == ("A", Path("r/x"), "runs/p")
    odd = tmp_path / "a:b"
    odd.mkdir()
    assert compare.parse_run_spec(f" A ={odd}") == ("A", odd / "results.json", None)


def test_cli_prints_and_writes_table_json_and_plot(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["eval", "compare", *[a for s in write_runs(tmp_path) for a in ("--run", s)],
                 "--envs", "extra-large", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| Extra-large" in printed and "Ultra-small" not in printed
    assert json.loads((out / "compare.json").read_text())["presets"] == ["extra-large"]
    assert (out / "compare.md").read_text().startswith("| Environment")
    assert (out / "compare.png").stat().st_size > 5000


def test_cli_unknown_preset_is_one_line_and_creates_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["eval", "compare", "--run", f"A={one_run(tmp_path, 'a', {'ultra-small': 0.9})}",
                 "--envs", "mixed", "--out", str(out)]) == 2
    assert "no run was evaluated at ['mixed']" in capsys.readouterr().err
    assert not out.exists()
