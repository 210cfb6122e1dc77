"""Pictures people would rather look at than read: depth images and top views of scenes and flights.

matplotlib is imported inside the functions with the Agg backend, so importing this module costs nothing and
works without a display.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def pyplot():
    """Matplotlib's pyplot on the headless Agg backend (figures are written to files, never shown)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def depth_to_rgb(depth_m: np.ndarray, max_range_m: float) -> np.ndarray:
    """Colour-map a depth image (near = bright). Shape: (H, W) -> (H, W, 3) uint8."""
    plt = pyplot()
    norm = np.clip(np.asarray(depth_m, np.float32) / max_range_m, 0.0, 1.0)
    rgb = plt.get_cmap("turbo_r")(norm)[..., :3]
    rgb[np.asarray(depth_m) <= 0.0] = 0.0  # invalid pixels black
    return (rgb * 255).astype(np.uint8)


def save_depth_png(depth_m: np.ndarray, path: str | Path, max_range_m: float, title: str | None = None) -> None:
    """Write a depth image with a colour bar in metres."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.2, 3.6), dpi=120)
    im = ax.imshow(depth_m, cmap="turbo_r", vmin=0.0, vmax=max_range_m, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="depth [m]")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_top_view(ax, scene, *, trajectories: Sequence[np.ndarray] = (), speeds: Sequence[np.ndarray] = (),
                  failures: Sequence[bool] = (), starts: np.ndarray | None = None, goals: np.ndarray | None = None,
                  polyline: np.ndarray | None = None, path_label: str | None = None, title: str | None = None,
                  speed_range_mps: tuple[float, float] = (0.0, 4.0), legend: bool = True):
    """Draw the top view of a scene and flights onto a given matplotlib Axes (see :func:`plot_top_view`).

    Args:
        ax: The matplotlib Axes to draw on.
        scene: A :class:`cmrl_ti.sim.scene.Scene`.
        trajectories: Flown positions, each of shape (T, 2 or 3), metres; rows that are not finite (NaN after
            the end of a flight) are dropped.
        speeds: Speed along each trajectory, shape (T,), m/s (colours the line; missing -> 0).
        failures: Per trajectory, True marks its end with a red circle.
        starts, goals: Per-flight endpoints when they differ from the scene's, shape (F, 3).
        polyline: Shortest path, shape (M, 2).
        path_label: Legend entry of the polyline.
        title: Axes title; default names preset, radius and seed.
        speed_range_mps: Colour scale of the speed (shared between panels so colours compare).
        legend: Draw the start/goal legend.

    Returns:
        The last trajectory's ``LineCollection`` (a colour-bar mappable), or None when no flight was drawn.
    """
    plt = pyplot()
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle, Rectangle

    lo, hi = scene.room_min_m, scene.room_max_m
    ax.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, lw=1.5, color="k"))
    cyl = np.asarray(scene.cylinders_m).reshape(-1, 3)
    ax.add_collection(PatchCollection([Circle((x, y), r) for x, y, r in cyl], facecolor="0.35", edgecolor="0.1",
                                      lw=0.3))
    thin = cyl[cyl[:, 2] < 0.05]  # centimetre poles would vanish at this scale: mark them with a dot
    ax.plot(thin[:, 0], thin[:, 1], ".", color="0.35", ms=2.5)
    if polyline is not None and len(polyline) > 1:
        ax.plot(polyline[:, 0], polyline[:, 1], "--", color="tab:green", lw=1.0, label=path_label or "shortest path")
    norm = plt.Normalize(*speed_range_mps)
    line = None
    for k, traj in enumerate(trajectories):
        traj = np.asarray(traj, dtype=np.float64)
        if traj.ndim != 2 or traj.shape[1] not in (2, 3):
            raise ValueError(f"trajectories[{k}]: expected shape (T, 2 or 3), got {traj.shape}")
        sp = np.asarray(speeds[k], dtype=np.float64).reshape(-1) if k < len(speeds) else np.zeros(len(traj))
        if len(sp) != len(traj):
            raise ValueError(f"speeds[{k}]: expected {len(traj)} values (one per position), got {len(sp)}")
        keep = np.isfinite(traj[:, :2]).all(axis=1)
        if keep.sum() < 2:
            continue
        traj, sp = traj[keep], np.nan_to_num(sp[keep])
        segs = np.stack([traj[:-1, :2], traj[1:, :2]], 1)
        line = LineCollection(segs, cmap="viridis", norm=norm, lw=1.4)
        line.set_array(sp[:-1])
        ax.add_collection(line)
        if k < len(failures) and failures[k]:
            ax.plot(traj[-1, 0], traj[-1, 1], "o", mfc="none", mec="red", ms=9, mew=1.5)
    starts = np.asarray([scene.start_m] if starts is None else starts).reshape(-1, 3)
    goals = np.asarray([scene.goal_m] if goals is None else goals).reshape(-1, 3)
    ax.plot(starts[:, 0], starts[:, 1], "^", color="tab:blue", ms=7, ls="none", label="start")
    ax.plot(goals[:, 0], goals[:, 1], "*", color="tab:orange", ms=11, ls="none", label="goal")
    ax.set_xlim(lo[0] - 0.5, hi[0] + 0.5)
    ax.set_ylim(lo[1] - 0.5, hi[1] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if legend:
        ax.legend(loc="lower right", fontsize=7)
    ax.set_title(title or f"{scene.preset}, radius {scene.radius_m:g} m, seed {scene.seed}", fontsize=9)
    return line


def plot_top_view(scene, path: str | Path, *, trajectories: Sequence[np.ndarray] = (),
                  speeds: Sequence[np.ndarray] = (), failures: Sequence[bool] = (),
                  starts: np.ndarray | None = None, goals: np.ndarray | None = None,
                  polyline: np.ndarray | None = None, path_label: str | None = None,
                  title: str | None = None) -> None:
    """Top view of a scene: room, cylinders to scale, start, goal, optional flights coloured by speed.

    A one-panel figure around :func:`draw_top_view`, which documents the arguments; ``path`` is the PNG to write.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 8.0), dpi=110)
    line = draw_top_view(ax, scene, trajectories=trajectories, speeds=speeds, failures=failures, starts=starts,
                         goals=goals, polyline=polyline, path_label=path_label, title=title)
    if line is not None:
        fig.colorbar(line, ax=ax, label="speed [m/s]", shrink=0.6)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)



def save_depth_pairs_png(raw_m: np.ndarray, processed_m: np.ndarray, path: str | Path, max_range_m: float,
                         titles: Sequence[str] | None = None,
                         columns: tuple[str, str] = ("raw", "collision-aware"), max_pairs: int = 8) -> None:
    """Write a grid of image pairs (e.g. raw and collision-aware depth side by side), four pairs per row.

    Args:
        raw_m: Left image of each pair. Shape: (H, W) or (N, H, W), metres; 0 or NaN (invalid) drawn black.
        processed_m: Right image of each pair, same shape as ``raw_m``.
        path: PNG to write.
        max_range_m: Top of the shared colour scale.
        titles: One title per pair (e.g. episode and step); default: the pair's index.
        columns: Labels of the left and right image of every pair.
        max_pairs: At most this many pairs (the first ones) are drawn.

    Raises:
        ValueError: the stacks differ in shape or are not (H, W) / (N, H, W), or ``titles`` is too short.
    """
    raw = np.asarray(raw_m, np.float32)
    proc = np.asarray(processed_m, np.float32)
    if raw.shape != proc.shape or raw.ndim not in (2, 3) or raw.size == 0:
        raise ValueError(f"need two (H, W) or (N, H, W) stacks of one shape, got {raw.shape} and {proc.shape}")
    if raw.ndim == 2:
        raw, proc = raw[None], proc[None]
    count = min(len(raw), max_pairs)
    titles = [str(k) for k in range(count)] if titles is None else [str(t) for t in titles]
    if len(titles) < count:
        raise ValueError(f"need one title per pair ({count}), got {len(titles)}")
    per_row = min(count, 4)
    rows = (count + per_row - 1) // per_row
    plt = pyplot()
    fig, axes = plt.subplots(rows, 2 * per_row, figsize=(2.0 * 2 * per_row + 1.0, 2.3 * rows), dpi=110,
                             squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for k in range(count):
        for c, img in enumerate((raw[k], proc[k])):
            ax = axes[k // per_row, 2 * (k % per_row) + c]
            rgb = depth_to_rgb(np.nan_to_num(img, nan=0.0), max_range_m)
            ax.imshow(rgb, interpolation="nearest")
            ax.set_title(f"{titles[k]}\n{columns[c]}" if c == 0 else f"\n{columns[c]}", fontsize=7)
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    scale = ScalarMappable(norm=Normalize(0.0, max_range_m), cmap="turbo_r")  # the colours of depth_to_rgb
    fig.colorbar(scale, ax=axes, label="depth [m]", shrink=0.8)
    fig.savefig(path)
    plt.close(fig)
