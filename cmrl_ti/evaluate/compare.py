"""Variants compared over several training runs: ``cmrl eval compare``.

One ``cmrl eval`` scores one trained policy, and with 16,000 flights per preset its binomial error (about
0.0015 at 0.97) is far below the spread between two trainings that differ only in their PPO seed (0.005-0.02
in docs/experiments.md, E19, E24a, E25). Whether one variant beats another is therefore a question about
runs, not flights: this module groups the success rates of several runs by a label (``CMRL``, ``CaRL``...),
gives each label's mean, standard deviation and range over its runs per preset, and a Welch t-test of every
label against the first one. Runs are only compared on identical flights: every entry of one preset must
come from the same protocol (name, seed, repetitions, flights) and camera.

The same flights also allow a second, paired question: is a difference the luck of the layouts drawn? A
preset's failures cluster in a few layouts (one (radius, repetition) pair each), so the effective sample is
the layouts, not the flights. For every label against the first, :func:`compare` pairs the per-layout success
rates (averaged over each label's runs) and gives the mean per-layout difference with a bootstrap 95 %
interval over layouts and a Wilcoxon signed-rank p-value. That interval speaks for the layouts of this
protocol seed only; the Welch test speaks for the training runs.

Everything here works on results.json documents (:func:`cmrl_ti.evaluate.report.validate_results`); nothing
imports the simulator. matplotlib and scipy are imported inside the functions that need them.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .report import _DASH, _bold_best, _markdown, _save, policy_display_names, preset_display_name, validate_results

COMPARE_FORMAT = "cmrl-compare/1"
"""Value of the ``"format"`` key of compare.json."""


@dataclass(frozen=True)
class RunScore:
    """One trained policy's success rate at one preset, as one ``cmrl eval`` measured it."""

    label: str
    """The group it counts for (a variant name, e.g. ``CMRL``)."""
    source: str
    """``RESULTS_DIR:POLICY`` it was read from."""
    preset: str
    success_rate: float
    """Mean over repetitions of the per-repetition success rate (results.json ``success_rate.mean``)."""
    protocol: tuple
    """(name, seed, repetitions, flights, camera profile, width, height, sampling): equal means equal flights."""
    layout_rates: tuple[float, ...] = ()
    """Success rate per layout, radii in ascending order and repetitions within each (results.json
    ``radii[*].success_rate.per_repetition``); empty when the document lacks them."""


def parse_run_spec(text: str) -> tuple[str, Path, str | None]:
    """``LABEL=RESULTS_DIR[:POLICY]`` -> (label, results.json path, policy or None).

    ``POLICY`` picks one of several policies evaluated together; it may be left out when the results hold one,
    and may be given by its full name or its last path component (``policies/cmrl`` or ``cmrl``). A folder whose
    name holds a colon is taken whole when it exists.
    """
    label, sep, rest = text.partition("=")
    if not sep or not label.strip() or not rest:
        raise ValueError(f"--run: expected LABEL=RESULTS_DIR[:POLICY], got {text!r}")
    folder, policy = rest, ""
    if ":" in rest and not Path(rest).exists():
        folder, _, policy = rest.rpartition(":")
    path = Path(folder)
    if path.is_dir():
        path = path / "results.json"
    return label.strip(), path, policy or None


def _pick_policy(policies: Sequence[str], wanted: str | None, where: str) -> str:
    if wanted is None:
        if len(policies) != 1:
            raise ValueError(f"{where}: holds {len(policies)} policies {list(policies)}; name one as "
                             f"RESULTS_DIR:POLICY")
        return policies[0]
    for full, short in zip(policies, policy_display_names(policies)):
        if wanted in (full, short):
            return full
    raise ValueError(f"{where}: no policy {wanted!r}; it holds {list(policies)}")


def scores_from_results(label: str, summary: dict, policy: str | None, where: str) -> list[RunScore]:
    """Every preset's success rate of one policy in one results document (validated first)."""
    try:
        validate_results(summary)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    name = _pick_policy(summary["policies"], policy, where)
    proto, cam = summary["protocol"], summary["camera"]
    key = (proto["name"], proto["seed"], proto["repetitions"], proto["flights"],
           cam["profile"], cam["width_px"], cam["height_px"], cam["sampling"])
    results = summary["results"][name]
    return [RunScore(label, f"{where}:{name}", preset, float(results[preset]["success_rate"]["mean"]), key,
                     _layout_rates(results[preset]))
            for preset in proto["presets"] if preset in results]  # in protocol order, as cmrl eval's table


def _layout_rates(preset_result: dict) -> tuple[float, ...]:
    """Per-layout success rates of one preset entry, radii ascending, repetitions in order."""
    radii = sorted(preset_result.get("radii", {}).values(), key=lambda r: r["radius_m"])
    return tuple(float(v) for r in radii for v in r["success_rate"]["per_repetition"])


def load_scores(specs: Sequence[str]) -> list[RunScore]:
    """The scores of every ``LABEL=RESULTS_DIR[:POLICY]`` spec; a missing or invalid file raises naming it."""
    scores: list[RunScore] = []
    seen: dict[str, str] = {}
    for spec in specs:
        label, path, policy = parse_run_spec(spec)
        try:
            summary = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from None
        mine = scores_from_results(label, summary, policy, str(path.parent))
        if mine and mine[0].source in seen:  # one run counted twice would shrink every spread
            raise ValueError(f"--run {spec!r}: {mine[0].source} is already given as {seen[mine[0].source]!r}")
        if mine:
            seen[mine[0].source] = spec
        scores.extend(mine)
    return scores


def _stats(values: Sequence[float]) -> dict:
    std = statistics.stdev(values) if len(values) > 1 else None  # sample std (n - 1)
    return {"runs": len(values), "mean": statistics.fmean(values), "std": std, "min": min(values),
            "max": max(values), "values": list(values)}


def _welch_p(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Two-sided Welch t-test p-value of equal means; None with fewer than two runs on a side or no spread."""
    if len(a) < 2 or len(b) < 2 or (len(set(a)) == 1 and len(set(b)) == 1):
        return None
    from scipy.stats import ttest_ind

    return float(ttest_ind(a, b, equal_var=False).pvalue)


def _layout_paired(values: Sequence[Sequence[float]], reference: Sequence[Sequence[float]], *,
                   resamples: int = 10_000, seed: int = 0) -> dict | None:
    """Per-layout success of a label (its runs averaged) minus the reference's, paired by layout.

    Returns ``{"layouts", "mean_diff", "ci95", "p"}`` (bootstrap percentile interval over layouts, Wilcoxon
    signed-rank p over the non-zero differences, None when every layout ties), or None when the layouts are
    missing or differ in number.
    """
    import numpy as np

    if not values or not reference or any(len(v) != len(reference[0]) for v in (*values, *reference)) \
            or not reference[0]:
        return None
    diff = np.mean(np.asarray(values, float), axis=0) - np.mean(np.asarray(reference, float), axis=0)  # (L,)
    rng = np.random.default_rng(seed)
    boot = diff[rng.integers(0, len(diff), (resamples, len(diff)))].mean(axis=1)
    nonzero = diff[diff != 0]
    p = None
    if len(nonzero):
        from scipy.stats import wilcoxon

        p = float(wilcoxon(nonzero).pvalue)
    return {"layouts": len(diff), "mean_diff": float(diff.mean()),
            "ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))], "p": p}


def compare(scores: Sequence[RunScore], presets: Sequence[str] | None = None) -> dict:
    """Group ``scores`` by label and preset.

    Returns a JSON-ready dict (format :data:`COMPARE_FORMAT`): ``labels`` in first-seen order, ``presets``, and
    ``results[preset][label]`` with ``runs``, ``mean``, ``std`` (sample std over runs, None for one run),
    ``min``, ``max``, ``values``, ``sources`` and, for every label but the first, ``diff_vs_reference`` (its mean
    minus the first label's), ``p_vs_reference`` (Welch, None where it cannot be computed) and
    ``layouts_vs_reference`` (:func:`_layout_paired`: the difference paired over layouts, or None).

    Raises:
        ValueError: when no score is left, a requested preset has none, or the entries of one preset were
            measured on different protocols or cameras (not the same flights).
    """
    if not scores:
        raise ValueError("nothing to compare: no run scores")
    labels = list(dict.fromkeys(s.label for s in scores))
    available = list(dict.fromkeys(s.preset for s in scores))
    chosen = list(presets) if presets else available
    missing = [p for p in chosen if p not in available]
    if missing:
        raise ValueError(f"no run was evaluated at {missing}; the results hold {available}")
    results: dict[str, dict] = {}
    for preset in chosen:
        here = [s for s in scores if s.preset == preset]
        protocols = {s.protocol for s in here}
        if len(protocols) > 1:
            shown = "; ".join(f"{s.source}: {s.protocol}" for s in here)
            raise ValueError(f"{preset}: the runs were not flown on the same flights (protocol name, seed, "
                             f"repetitions, flights, camera differ): {shown}")
        by_label = {}
        reference: list[float] | None = None
        reference_layouts: list[tuple[float, ...]] = []
        for label in labels:
            mine = [s for s in here if s.label == label]
            if not mine:
                continue
            values = [s.success_rate for s in mine]
            entry = _stats(values) | {"sources": [s.source for s in mine]}
            if label == labels[0]:
                reference, reference_layouts = values, [s.layout_rates for s in mine]
            elif reference is not None:
                entry["diff_vs_reference"] = entry["mean"] - statistics.fmean(reference)
                entry["p_vs_reference"] = _welch_p(values, reference)
                entry["layouts_vs_reference"] = _layout_paired([s.layout_rates for s in mine], reference_layouts)
            by_label[label] = entry
        results[preset] = by_label
    return {"format": COMPARE_FORMAT, "labels": labels, "presets": chosen, "results": results}


def _p_text(p: float) -> str:
    return f"p={p:.2f}" if p >= 0.005 else "p<0.01"


def format_compare_table(comparison: dict) -> str:
    """Markdown: one row per preset, one column per label (mean ± std [min-max], n), best mean in bold, then the
    difference of every other label to the first with its Welch p-value.
    """
    labels, ref = comparison["labels"], comparison["labels"][0]
    others = labels[1:]
    header = (["Environment"] + [f"{lab} (runs)" for lab in labels] + [f"{lab} − {ref} (p)" for lab in others]
              + [f"{lab} − {ref} by layout: 95 % (p)" for lab in others])
    body = []
    for preset in comparison["presets"]:
        res = comparison["results"][preset]
        cells, means = [], []
        for lab in labels:
            e = res.get(lab)
            means.append(None if e is None else e["mean"])
            if e is None:
                cells.append(_DASH)
                continue
            spread = "" if e["std"] is None else f" ± {e['std']:.3f}"
            rng = "" if e["runs"] == 1 else f" [{e['min']:.3f}–{e['max']:.3f}]"
            cells.append(f"{e['mean']:.3f}{spread}{rng} ({e['runs']})")
        diffs = []
        for lab in others:
            e = res.get(lab)
            if e is None or "diff_vs_reference" not in e:
                diffs.append(_DASH)
                continue
            p = e["p_vs_reference"]
            diffs.append(f"{e['diff_vs_reference']:+.3f}" + (f" ({_p_text(p)})" if p is not None else ""))
        paired = []
        for lab in others:
            lay = (res.get(lab) or {}).get("layouts_vs_reference")
            if lay is None:
                paired.append(_DASH)
                continue
            lo, hi = lay["ci95"]
            paired.append(f"[{lo:+.4f}, {hi:+.4f}]" + (f" ({_p_text(lay['p'])})" if lay["p"] is not None else "")
                          + f", {lay['layouts']}")
        body.append([preset_display_name(preset), *_bold_best(means, cells, 3), *diffs, *paired])
    caption = ("Success rate over training runs: mean ± sample std [min–max] (number of runs) of each run's "
               "success rate on the same flights; best mean in bold. Then the difference of means to "
               f"{ref}, and the two-sided Welch t-test p-value over runs (shown with at least two runs on each "
               "side). Last, the same difference paired over layouts (each label's runs averaged per layout): "
               "bootstrap 95 % interval of the mean per-layout difference, Wilcoxon signed-rank p, number of "
               "layouts. It measures the luck of this protocol seed's layouts, not of the training runs.")
    return "\n".join(_markdown(header, body)) + "\n\n" + caption + "\n"


def plot_compare(comparison: dict, path: str | Path) -> None:
    """One panel per preset: every run's success rate as a dot per label, the label's mean as a bar."""
    from matplotlib import pyplot as plt

    presets, labels = comparison["presets"], comparison["labels"]
    fig, axes = plt.subplots(1, len(presets), figsize=(2.2 + 1.0 * len(labels) * len(presets), 3.4),
                             squeeze=False, constrained_layout=True)
    for ax, preset in zip(axes[0], presets):
        res = comparison["results"][preset]
        for i, lab in enumerate(labels):
            e = res.get(lab)
            if e is None:
                continue
            ax.scatter([i] * e["runs"], e["values"], s=22, color=f"C{i}", zorder=3)
            ax.hlines(e["mean"], i - 0.3, i + 0.3, color=f"C{i}", linewidth=2)
        ax.set_xticks(range(len(labels)), labels, rotation=30)
        ax.set_xlim(-0.6, len(labels) - 0.4)
        ax.set_title(preset_display_name(preset))
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("success rate (one dot per run)")
    _save(fig, path)
