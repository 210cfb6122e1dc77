"""Outputs of ``cmrl eval``: results.json, flights.csv, the paper's table, density and trajectory figures.

Everything here works on plain data the evaluation loop already computed (paper Section 5.1 protocol,
AvoidBench metrics): per-flight ``rows`` (columns :data:`FLIGHT_COLUMNS`), the aggregated ``summary``
(``results.schema.json``, documented in docs/results.md) and a few sample trajectories. Nothing imports the
simulator; matplotlib and jsonschema are imported inside the functions that need them. Every file is written
to a temporary name next to its target and moved into place with ``os.replace``, so a reader never sees half a
file.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..fileio import atomic_write, atomic_write_text

RESULTS_FORMAT = "cmrl-results/1"
"""Value of the ``"format"`` key of results.json."""

FLIGHT_COLUMNS: tuple[str, ...] = (
    "policy", "preset", "radius_m", "repetition", "flight", "scene_seed",
    "start_x", "start_y", "start_z", "goal_x", "goal_y", "goal_z", "shortest_path_m",
    "outcome", "success", "time_s", "path_m", "mean_speed_mps", "jerk_sum_mps2", "end_distance_m",
    "start_goal_distance_m",
)
"""Columns of flights.csv, in order (one row per flight per policy)."""


PRESET_DISPLAY_NAMES: dict[str, str] = {
    "ultra-small": "Ultra-small", "small": "Small", "medium": "Medium", "large": "Large",
    "extra-large": "Extra-large", "mixed": "Mixed", "nominal": "Nominal",
}
"""Preset -> environment name in the paper's tables and figures."""

_STR_COLUMNS = frozenset({"policy", "preset", "outcome"})
_INT_COLUMNS = frozenset({"repetition", "flight", "scene_seed"})
_BOOL_COLUMNS = frozenset({"success"})
_DASH = "\u2013"  # en dash: "no value" in the table
_SPEED_MAX_MPS = 4.0  # shared colour scale of the trajectory figure


# ----------------------------------------------------------------------------------------------------------------------
# results.json: schema, validation, writing
# ----------------------------------------------------------------------------------------------------------------------


def load_schema() -> dict:
    """The JSON Schema (draft 2020-12) of results.json, read from the installed package."""
    text = resources.files("cmrl_ti.evaluate").joinpath("results.schema.json").read_text(encoding="utf-8")
    return json.loads(text)


def _json_path(parts: Iterable[Any]) -> str:
    """``$.results["policies/cmrl"]["ultra-small"].success_rate.mean`` from path components."""
    out = "$"
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        elif re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", str(part)):
            out += f".{part}"
        else:
            out += f"[{json.dumps(str(part))}]"
    return out


def _to_plain(obj: Any, null_nonfinite: bool, path: tuple = (), bad: list | None = None) -> tuple[Any, list]:
    """JSON-ready copy (numpy scalars and arrays to Python) and the paths of non-finite numbers found."""
    bad = [] if bad is None else bad
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, dict):
        return {k: _to_plain(v, null_nonfinite, (*path, k), bad)[0] for k, v in obj.items()}, bad
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v, null_nonfinite, (*path, i), bad)[0] for i, v in enumerate(obj)], bad
    if isinstance(obj, float) and not math.isfinite(obj):
        bad.append((path, obj))
        return (None if null_nonfinite else obj), bad
    return obj, bad


def validate_results(summary: dict) -> None:
    """Check a results document against ``results.schema.json`` and the cross-references the schema cannot state.

    Raises:
        ValueError: naming the failing JSON path (``$.results["p"]["mixed"].collision_rate: 1.2 is greater than
            the maximum of 1``); NaN and infinity are always rejected (null means "no value").
    """
    if not isinstance(summary, dict):
        raise ValueError(f"results: expected a JSON object (dict), got {type(summary).__name__}")
    plain, bad = _to_plain(summary, null_nonfinite=False)
    if bad:
        where = ", ".join(_json_path(p) for p, _ in bad[:3]) + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
        raise ValueError(f"results: non-finite number at {where}; use null (None) for 'no value'")
    from jsonschema import Draft202012Validator
    from jsonschema.exceptions import best_match

    errors = list(Draft202012Validator(load_schema()).iter_errors(plain))
    if errors:
        err = best_match(errors)
        more = f" (and {len(errors) - 1} more error{'s' * (len(errors) > 2)})" if len(errors) > 1 else ""
        raise ValueError(f"results: {_json_path(err.absolute_path)}: {err.message}{more}")
    policies, results = plain["policies"], plain["results"]
    if set(results) != set(policies):
        raise ValueError(f"results: $.results: policies {sorted(results)} do not match $.policies {policies}")
    presets = plain["protocol"]["presets"]
    for policy, by_preset in results.items():
        for preset in by_preset:
            if preset not in presets:
                raise ValueError(f"results: {_json_path(('results', policy, preset))}: preset {preset!r} is not in "
                                 f"$.protocol.presets {presets}")


def write_results_json(summary: dict, path: str | Path) -> None:
    """Validate and write results.json (sorted keys, 2-space indent, trailing newline).

    NaN and infinity become null first (the "no value" of nullable metrics, e.g. the average speed of a
    preset without a successful flight); where null is not allowed the validation fails and says so.
    """
    text = _results_text(summary)
    atomic_write_text(path, text)


def _results_text(summary: dict) -> str:
    plain, bad = _to_plain(summary, null_nonfinite=True)
    try:
        validate_results(plain)
    except ValueError as exc:
        if not bad:
            raise
        where = ", ".join(_json_path(p) for p, _ in bad[:3])
        raise ValueError(f"{exc} (non-finite values were turned into null at {where})") from None
    return json.dumps(plain, indent=2, sort_keys=True, allow_nan=False) + "\n"


# ----------------------------------------------------------------------------------------------------------------------
# flights.csv
# ----------------------------------------------------------------------------------------------------------------------


def _outcomes() -> tuple[str, ...]:
    """The flight outcomes (:data:`cmrl_ti.task.rollout.OUTCOMES`), imported on first use: the rollout module
    pulls in torch and the simulator, which reading or comparing results documents does not need.
    """
    from ..task.rollout import OUTCOMES

    return OUTCOMES


def _csv_cell(column: str, value: Any, where: str) -> str:
    if column in _STR_COLUMNS:
        if not isinstance(value, str) or not value:
            raise ValueError(f"{where}: {column}: expected a non-empty string, got {value!r}")
        if column == "outcome" and value not in _outcomes():
            raise ValueError(f"{where}: outcome: expected one of {', '.join(_outcomes())}, got {value!r}")
        return value
    if column in _BOOL_COLUMNS:
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{where}: {column}: expected a bool, got {value!r}")
        return "true" if value else "false"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}: {column}: expected a number, got {value!r}")
    if column in _INT_COLUMNS:
        if int(value) != value:
            raise ValueError(f"{where}: {column}: expected an integer, got {value!r}")
        return str(int(value))
    return repr(float(value))  # shortest text that reads back to the same float; nan / inf stay readable


def write_flights_csv(rows: Sequence[dict], path: str | Path) -> None:
    """Write one line per flight, header :data:`FLIGHT_COLUMNS`; booleans as ``true``/``false``.

    Raises:
        ValueError: a row with missing or extra keys, a value of the wrong type, an unknown outcome, or
            ``success`` that disagrees with ``outcome == "arrive"``.
    """
    text = _flights_csv_text(rows)
    atomic_write_text(path, text)


def _flights_csv_text(rows: Sequence[dict]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(FLIGHT_COLUMNS)
    for i, row in enumerate(rows):
        where = f"flights row {i}"
        missing = [c for c in FLIGHT_COLUMNS if c not in row]
        extra = sorted(set(row) - set(FLIGHT_COLUMNS))
        if missing or extra:
            raise ValueError(f"{where}: missing columns {missing}, unexpected columns {extra}")
        cells = [_csv_cell(c, row[c], where) for c in FLIGHT_COLUMNS]
        if bool(row["success"]) != (row["outcome"] == "arrive"):
            raise ValueError(f"{where}: success={row['success']} disagrees with outcome {row['outcome']!r}")
        writer.writerow(cells)
    return buf.getvalue()


def _parse_cell(column: str, text: str, where: str) -> Any:
    try:
        if column in _STR_COLUMNS:
            return text
        if column in _BOOL_COLUMNS:
            return {"true": True, "false": False, "1": True, "0": False}[text.strip().lower()]
        if column in _INT_COLUMNS:
            return int(text)
        return float(text)
    except (KeyError, ValueError):
        raise ValueError(f"{where}: {column}: cannot read {text!r}") from None


def read_flights_csv(path: str | Path) -> list[dict]:
    """Read flights.csv back into rows with their types (str, int, float, bool).

    Raises:
        ValueError: a header other than :data:`FLIGHT_COLUMNS` or a cell that does not parse, naming the line.
    """
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = tuple(next(reader, ()))
        if header != FLIGHT_COLUMNS:
            raise ValueError(f"{path}: header must be {','.join(FLIGHT_COLUMNS)}, got {','.join(header)}")
        rows = []
        for line, cells in enumerate(reader, start=2):
            if len(cells) != len(FLIGHT_COLUMNS):
                raise ValueError(f"{path}:{line}: expected {len(FLIGHT_COLUMNS)} cells, got {len(cells)}")
            rows.append({c: _parse_cell(c, t, f"{path}:{line}") for c, t in zip(FLIGHT_COLUMNS, cells)})
    return rows


# ----------------------------------------------------------------------------------------------------------------------
# The paper's table
# ----------------------------------------------------------------------------------------------------------------------


def preset_display_name(preset: str) -> str:
    """``extra-large`` -> ``Extra-large`` (the paper's environment names; others capitalised)."""
    return PRESET_DISPLAY_NAMES.get(preset, preset[:1].upper() + preset[1:])


def policy_display_names(policies: Sequence[str]) -> list[str]:
    """Last path component of each policy (``policies/cmrl`` -> ``cmrl``); full names if that is ambiguous."""
    short = [re.split(r"[\\/]", p.rstrip("/\\"))[-1] or p for p in policies]
    return short if len(set(short)) == len(short) else list(policies)


def _bold_best(values: Sequence[float | None], texts: list[str], decimals: int = 2) -> list[str]:
    """Bold the cells whose value, as displayed (``decimals`` decimals), is the row's highest; ties all bold."""
    shown = [None if v is None else round(v, decimals) for v in values]
    best = max((v for v in shown if v is not None), default=None)
    return [f"**{t}**" if v is not None and v == best else t for v, t in zip(shown, texts)]


def _markdown(header: list[str], body: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    rule = [":" + "-" * (widths[0] - 1)] + ["-" * (w - 1) + ":" for w in widths[1:]]

    def line(cells: list[str], first_left: bool = True) -> str:
        padded = [c.ljust(w) if i == 0 and first_left else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))]
        return "| " + " | ".join(padded) + " |"

    return [line(header), "| " + " | ".join(rule) + " |", *(line(r) for r in body)]


def format_table(summary: dict) -> str:
    """Markdown table in the layout of the paper's Table (baseline comparison).

    Rows are environments in protocol order; a "Success rate" group (mean ± std over repetitions) and an
    "Average speed (m/s)" group (successful flights), one column per policy; the best of each row in each group
    is bold, '–' marks no value. A one-line caption with the protocol follows the table.
    """
    summary = _to_plain(summary, null_nonfinite=True)[0]  # NaN shows as '–', never as 'nan'
    policies = list(summary["policies"])
    names = policy_display_names(policies)
    results = summary["results"]
    present = {preset for by_preset in results.values() for preset in by_preset}
    presets = [p for p in summary["protocol"]["presets"] if p in present]
    header = ["Environment"] + [f"Success rate: {n}" for n in names] + [f"Average speed (m/s): {n}" for n in names]
    body = []
    for preset in presets:
        res = [results.get(policy, {}).get(preset) for policy in policies]
        sr = [None if r is None else r["success_rate"] for r in res]
        sr_text = [_DASH if s is None else f"{s['mean']:.2f} ± {s['std']:.2f}" for s in sr]
        speed = [None if r is None else r["avg_speed_mps"] for r in res]
        speed_text = [_DASH if v is None else f"{v:.2f}" for v in speed]
        means = [None if s is None else s["mean"] for s in sr]
        body.append([preset_display_name(preset), *_bold_best(means, sr_text), *_bold_best(speed, speed_text)])
    proto = summary["protocol"]
    caption = (f"Protocol `{proto['name']}` (seed {proto['seed']}): {proto['repetitions']} repetitions × "
               f"{proto['flights']} flights per layout and radius. Success rate: mean ± population std over "
               "repetitions of the per-repetition success rate averaged over radii; average speed over successful "
               "flights; best per row in bold.")
    camera = summary.get("camera") or {}
    if "sampling" in camera:
        caption += f" Depth {camera.get('width_px')} × {camera.get('height_px')} px, {camera['sampling']} sampling."
    return "\n".join(_markdown(header, body)) + "\n\n" + caption + "\n"


# ----------------------------------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------------------------------


def _pick(wanted: Sequence[str], available: Sequence[str]) -> list[str]:
    """``wanted`` that are available, in that order; all of ``available`` when none is."""
    chosen = [p for p in wanted if p in available]
    return chosen or list(available)


def _save(fig, path: str | Path) -> None:
    from matplotlib import pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png"))
    plt.close(fig)


def plot_density(summary: dict, path: str | Path,
                 presets: Sequence[str] = ("ultra-small", "extra-large", "mixed")) -> None:
    """Success rate per Poisson radius, box plots over repetitions, one colour per policy (paper Fig. box_density).

    One panel per preset of ``presets`` present in the summary (all presets of the summary when none is), x from
    dense (small radius) to sparse.
    """
    from cmrl_ti.viz import pyplot

    plt = pyplot()
    summary = _to_plain(summary, null_nonfinite=True)[0]
    policies = list(summary["policies"])
    names = policy_display_names(policies)
    results = summary["results"]
    present = [p for p in summary["protocol"]["presets"] if any(p in results[q] for q in policies)]
    chosen = _pick(presets, present)
    colours = [plt.get_cmap("tab10")(i % 10) for i in range(len(policies))]
    fig, axes = plt.subplots(1, max(len(chosen), 1), figsize=(4.2 * max(len(chosen), 1), 3.6), dpi=110,
                             squeeze=False, layout="constrained")
    width = 0.8 / max(len(policies), 1)
    for k, (ax, preset) in enumerate(zip(axes[0], chosen)):
        radii = {key: r["radius_m"] for q in policies for key, r in results[q].get(preset, {}).get("radii", {}).items()}
        keys = sorted(radii, key=radii.get)
        for j, policy in enumerate(policies):
            by_radius = results[policy].get(preset, {}).get("radii", {})
            pos = [i - 0.4 + width * (j + 0.5) for i, key in enumerate(keys) if key in by_radius]
            data = [by_radius[key]["success_rate"]["per_repetition"] for key in keys if key in by_radius]
            if not data:
                continue
            ax.boxplot(data, positions=pos, widths=width * 0.85, patch_artist=True, manage_ticks=False,
                       boxprops={"facecolor": (*colours[j][:3], 0.45), "edgecolor": colours[j]},
                       medianprops={"color": colours[j]}, whiskerprops={"color": colours[j]},
                       capprops={"color": colours[j]}, flierprops={"markeredgecolor": colours[j], "markersize": 3})
            for x, values in zip(pos, data):  # the repetitions themselves: visible even with one or two of them
                ax.plot([x] * len(values), values, ".", color=colours[j], ms=3)
        ax.set_xticks(range(len(keys)), [f"{radii[key]:g}" for key in keys])
        ax.set_xlim(-0.6, max(len(keys), 1) - 0.4)
        ax.set_ylim(0.0, 1.05)
        ax.grid(axis="y", alpha=0.3)
        ax.set_xlabel("Poisson radius [m] (dense → sparse)")
        ax.set_ylabel("success rate")
        ax.set_title(f"({chr(ord('a') + k)}) {preset_display_name(preset)}", fontsize=10)
    if not chosen:
        axes[0, 0].text(0.5, 0.5, "no results", ha="center", va="center", fontsize=14)
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=(*c[:3], 0.45), edgecolor=c, label=n) for c, n in zip(colours, names)]
    axes[0, -1].legend(handles=handles, loc="lower right", fontsize=8)
    _save(fig, path)


def _same_scene(a: Any, b: Any) -> bool:
    return a is b or a == b


def plot_trajectories(samples: Sequence[dict], path: str | Path,
                      presets: Sequence[str] = ("ultra-small", "extra-large")) -> None:
    """Top views with sample flights coloured by speed, rows = presets, columns = policies (paper Fig. traj).

    Each row shows one layout (its first sample's scene) so policies compare on the same obstacles; a policy
    with no sample in that layout shows its own first one. Failed flights end in a red circle; one shared colour
    bar (0-4 m/s).
    """
    from cmrl_ti.viz import draw_top_view, pyplot

    plt = pyplot()
    policies = list(dict.fromkeys(s["policy"] for s in samples))
    chosen = _pick(presets, list(dict.fromkeys(s["preset"] for s in samples)))
    names = dict(zip(policies, policy_display_names(policies)))
    nrows, ncols = max(len(chosen), 1), max(len(policies), 1)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.3 * ncols + 0.8, 5.2 * nrows), dpi=100, squeeze=False,
                             layout="constrained")
    for i, preset in enumerate(chosen):
        row_scene = next(s["scene"] for s in samples if s["preset"] == preset)
        for j, policy in enumerate(policies):
            mine = [s for s in samples if s["preset"] == preset and s["policy"] == policy]
            own = not mine or any(_same_scene(s["scene"], row_scene) for s in mine)
            scene = row_scene if own else mine[0]["scene"]
            mine = [s for s in mine if _same_scene(s["scene"], scene)]
            draw_top_view(axes[i, j], scene, trajectories=[s["positions_m"] for s in mine],
                          speeds=[s["speeds_mps"] for s in mine], failures=[not s["success"] for s in mine],
                          starts=np.array([s["start_m"] for s in mine]).reshape(-1, 3) if mine else None,
                          goals=np.array([s["goal_m"] for s in mine]).reshape(-1, 3) if mine else None,
                          title=f"{names[policy]} — {preset_display_name(preset)}"
                                + (f" (r {scene.radius_m:g} m)" if scene.radius_m else ""),
                          speed_range_mps=(0.0, _SPEED_MAX_MPS), legend=(i == 0 and j == 0))
    if not samples:
        axes[0, 0].text(0.5, 0.5, "no sample flights", ha="center", va="center", fontsize=14,
                        transform=axes[0, 0].transAxes)
    else:
        mappable = plt.cm.ScalarMappable(norm=plt.Normalize(0.0, _SPEED_MAX_MPS), cmap="viridis")
        fig.colorbar(mappable, ax=axes.ravel().tolist(), label="speed [m/s]", shrink=0.5)
    _save(fig, path)


# ----------------------------------------------------------------------------------------------------------------------
# Everything at once
# ----------------------------------------------------------------------------------------------------------------------


def write_report(out_dir: str | Path, summary: dict, rows: Sequence[dict], samples: Sequence[dict]) -> dict[str, Path]:
    """Write results.json, flights.csv, table.md, density.png and trajectories.png into ``out_dir`` (created).

    The summary and the rows are checked before anything is written, so invalid input leaves ``out_dir`` as it was.

    Returns:
        ``{"results", "flights", "table", "density", "trajectories"}`` -> path written.
    """
    out = Path(out_dir)
    paths = {"results": out / "results.json", "flights": out / "flights.csv", "table": out / "table.md",
             "density": out / "density.png", "trajectories": out / "trajectories.png"}
    results_text, csv_text, table = _results_text(summary), _flights_csv_text(rows), format_table(summary)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(paths["results"], results_text)
    atomic_write_text(paths["flights"], csv_text)
    atomic_write_text(paths["table"], table)
    plot_density(summary, paths["density"])
    plot_trajectories(samples, paths["trajectories"])
    return paths
