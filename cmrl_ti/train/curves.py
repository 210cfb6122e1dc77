"""Training curves: ``curve.csv`` (one row per periodic evaluation) and the paper's training-curve figure.

The figure (paper Section 5.3) shows, per run, the evaluated success rate against environment steps: the mean
over the 6 repetitions as a line and +- one standard deviation as a band. matplotlib is imported only when
plotting.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..fileio import atomic_write_text

CURVE = "curve.csv"
CURVE_COLUMNS = ("iteration", "env_steps", "wall_s", "success_mean", "success_std", "collision_rate",
                 "timeout_rate", "train_success_rate")
"""Columns of curve.csv: iteration (completed PPO iterations), environment steps so far, training wall-clock
seconds so far, evaluated success rate (mean and population std over the repetitions), pooled collision and
timeout rates of the evaluation, and the success rate of the training episodes that ended in the last
iteration (empty when none ended)."""


def write_curve(rows: Sequence[dict[str, Any]], path: str | Path) -> None:
    """Write curve rows (keys :data:`CURVE_COLUMNS`) to ``path`` atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CURVE_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]))
                    for k in CURVE_COLUMNS})
    atomic_write_text(path, buf.getvalue())


def read_curve(path: str | Path) -> list[dict[str, float]]:
    """Rows of a curve.csv as floats (empty cells -> NaN). Raises ``ValueError`` on missing columns."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("env_steps", "success_mean", "success_std") if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path} is not a training curve: missing column(s) {', '.join(missing)}")
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in row.items()} for row in reader]


def find_curve(folder: str | Path) -> Path:
    """``curve.csv`` of a run folder (``runs/NAME``) or a policy folder, or the file itself."""
    p = Path(folder)
    if p.is_file():
        return p
    if (p / CURVE).is_file():
        return p / CURVE
    raise ValueError(f"{folder} has no {CURVE} (a run folder of `cmrl train`, or a policy folder)")


def plot_curves(runs: Sequence[str | Path], path: str | Path, *, labels: Sequence[str] | None = None,
                x: str = "env_steps") -> Path:
    """The training-curve figure for ``runs`` (folders or curve files) as a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    curves = [(Path(r), read_curve(find_curve(r))) for r in runs]
    labels = list(labels) if labels else [r.name if r.is_dir() else r.parent.name for r, _ in curves]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=150)
    for label, (_, rows) in zip(labels, curves):
        xs = np.array([r[x] for r in rows])
        m = np.array([r["success_mean"] for r in rows])
        s = np.nan_to_num(np.array([r["success_std"] for r in rows]))
        scale = 1e6 if x == "env_steps" else 1.0
        line, = ax.plot(xs / scale, m, label=label, lw=1.6)
        ax.fill_between(xs / scale, np.clip(m - s, 0, 1), np.clip(m + s, 0, 1), color=line.get_color(), alpha=0.2)
    ax.set_xlabel("environment steps (millions)" if x == "env_steps" else x.replace("_", " "))
    ax.set_ylabel("success rate (nominal)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
