"""Figures: grid overlays, prediction panels, metric bars and curves, focus curves, the bound.

Every figure is a `matplotlib.figure.Figure` written straight to a PNG file
(no pyplot, no backend switch), so plotting works on machines without a
screen and changes nothing process-wide.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from microdepth._errors import ConfigError
from microdepth.evaluate import BandBound
from microdepth.io import read_frame
from microdepth.physics.grids import adaptive_grid, parse_grid, uniform_cells
from microdepth.physics.preprocess import preprocess_frame
from microdepth.report.accuracy import draw_against_bound
from microdepth.simulate import DepthBound

__all__ = [
    "grid_overlay_for_file",
    "plot_bound_panels",
    "plot_focus_vs_depth",
    "plot_grid_comparison",
    "plot_grid_overlay",
    "plot_metric_bars",
    "plot_metric_curves",
    "plot_prediction_panels",
]

FINE_COLOUR = "#00e5ff"
COARSE_COLOUR = "#ffb000"
BOX_COLOUR = "#ff2d55"


def _draw_grid(
    ax: Axes,
    frame: np.ndarray,
    cells: np.ndarray,
    box: tuple[int, int, int, int],
    *,
    num_fine: int,
    draw_box: bool = True,
) -> None:
    ax.imshow(frame, cmap="gray", interpolation="nearest")
    for k, (r0, c0, r1, c1) in enumerate(np.asarray(cells)):
        fine = k < num_fine
        ax.add_patch(
            Rectangle(
                (c0 - 0.5, r0 - 0.5),
                c1 - c0,
                r1 - r0,
                fill=False,
                lw=0.6 if fine else 1.0,
                ec=FINE_COLOUR if fine else COARSE_COLOUR,
                ls="-" if fine else "--",
            )
        )
    if draw_box:
        r0, c0, r1, c1 = box
        ax.add_patch(
            Rectangle((c0 - 0.5, r0 - 0.5), c1 - c0, r1 - r0, fill=False, lw=1.6, ec=BOX_COLOUR)
        )
    ax.set_axis_off()


def plot_grid_overlay(
    frame: np.ndarray,
    cells: np.ndarray,
    box: tuple[int, int, int, int],
    path: str | os.PathLike[str],
    *,
    num_fine: int = 36,
    found: bool = True,
    title: str | None = None,
) -> Path:
    """Draw the robot box and the grid cells over a frame (the paper's Fig. 4).

    Parameters
    ----------
    frame : (H, W) array, gray
    cells : (N, 4) cell boxes (row0, col0, row1, col1); the first
        ``num_fine`` are fine cells (drawn in cyan), the rest coarse (amber)
    box : robot box, drawn in red
    path : output PNG
    found : whether the robot was found (said in the title when not)

    Returns
    -------
    The path written.
    """
    h, w = frame.shape
    fig = Figure(figsize=(5, 5 * h / w), dpi=150)
    ax = fig.subplots()
    _draw_grid(ax, frame, cells, box, num_fine=num_fine)
    label = title or ""
    if not found:
        label = (label + "  " if label else "") + "(no robot found: whole frame)"
    ax.set_title(label, fontsize=8)
    return _save(fig, path)


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.02)
    return out


def _finish(fig: Figure, path: str | os.PathLike[str], title: str) -> Path:
    """Title the figure (when ``title``), lay it out tight and write it."""
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _metric_panels(n: int) -> tuple[Figure, np.ndarray]:
    """A figure with ``n`` metric panels side by side; axes (1, n)."""
    fig = Figure(figsize=(4.2 * n, 3.2), dpi=120)
    return fig, fig.subplots(1, n, squeeze=False)


def grid_overlay_for_file(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    grid: str = "adaptive",
    preprocess: bool = True,
) -> tuple[Path, bool]:
    """Read a frame file, build its grid and draw the overlay.

    With ``preprocess`` the frame goes through the preprocessing chain first
    (robot-centred ROI, 224x224), as the model sees it.

    Returns
    -------
    (path written, whether the robot was found)
    """
    frame = read_frame(path)
    if preprocess:
        frame = preprocess_frame(frame, source=path).image
    spec = parse_grid(grid)
    h, w = frame.shape
    if spec.kind == "adaptive":
        g = adaptive_grid(frame, fine=spec.fine, coarse=spec.coarse)
        cells, box, found, n_fine = g.cells, g.box, g.found, spec.fine**2
    else:
        cells, box, found, n_fine = uniform_cells((h, w), spec.n), (0, 0, h, w), True, spec.n**2
    title = f"{Path(path).name}  grid {spec.name}"
    return plot_grid_overlay(
        frame, cells, box, out, num_fine=n_fine, found=found, title=title
    ), found


def plot_grid_comparison(
    frames: Sequence[tuple[str, np.ndarray]],
    grids: Sequence[str],
    path: str | os.PathLike[str],
) -> Path:
    """One row per frame, one column per grid: the paper's Fig. 4 for several frames.

    Parameters
    ----------
    frames : sequence of (label, (H, W) gray frame)
        Frames as the model sees them (preprocessed).
    grids : sequence of str
        Grid names (`microdepth.physics.grids.parse_grid`), e.g. ``"uniform:4"``, ``"adaptive"``.
    path : output PNG

    Returns
    -------
    The path written.
    """
    n_rows, n_cols = len(frames), len(grids)
    fig = Figure(figsize=(2.0 * n_cols, 2.0 * n_rows + 0.3), dpi=80)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for i, (label, frame) in enumerate(frames):
        h, w = frame.shape
        for j, grid in enumerate(grids):
            spec = parse_grid(grid)
            ax = axes[i][j]
            if spec.kind == "adaptive":
                g = adaptive_grid(frame, fine=spec.fine, coarse=spec.coarse)
                _draw_grid(ax, frame, g.cells, g.box, num_fine=spec.fine**2)
                name = spec.name + ("" if g.found else " (not found)")
            else:
                cells = uniform_cells((h, w), spec.n)
                _draw_grid(ax, frame, cells, (0, 0, h, w), num_fine=len(cells), draw_box=False)
                name = f"uniform {spec.n}x{spec.n}"
            if i == 0:
                ax.set_title(name, fontsize=8)
            if j == 0:
                ax.text(
                    -0.04, 0.5, label, transform=ax.transAxes, rotation=90,
                    ha="right", va="center", fontsize=7,
                )  # fmt: skip
    return _finish(fig, path, "")


def plot_prediction_panels(
    panels: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]],
    path: str | os.PathLike[str],
    *,
    kind: str = "pred_vs_true",
    title: str = "",
) -> Path:
    """Scatter panels of test predictions, one row per robot, one column per method.

    Parameters
    ----------
    panels : mapping (row label, column label) -> (true, predicted)
        Depths in um, (N,) each.
    kind : {"pred_vs_true", "residual"}
        Predicted against true depth (with the identity line), or the
        residual predicted - true against true depth.
    """
    if kind not in ("pred_vs_true", "residual"):
        raise ConfigError(f"kind must be 'pred_vs_true' or 'residual', got {kind!r}")
    rows = list(dict.fromkeys(r for r, _ in panels))
    cols = list(dict.fromkeys(c for _, c in panels))
    fig = Figure(figsize=(2.3 * len(cols), 2.2 * len(rows) + 0.4), dpi=120)
    axes = fig.subplots(len(rows), len(cols), squeeze=False, sharex="row", sharey="row")
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            ax = axes[i][j]
            if (r, c) not in panels:
                ax.set_axis_off()
                continue
            t, p = (np.asarray(a, np.float64) for a in panels[(r, c)])
            mse = float(np.mean((p - t) ** 2)) if t.size else float("nan")
            if kind == "pred_vs_true":
                lo, hi = float(t.min()), float(t.max())
                ax.plot([lo, hi], [lo, hi], color="0.6", lw=0.8)
                ax.scatter(t, p, s=4, alpha=0.6, lw=0)
            else:
                ax.axhline(0.0, color="0.6", lw=0.8)
                ax.scatter(t, p - t, s=4, alpha=0.6, lw=0)
            ax.text(
                0.03, 0.97, f"MSE {mse:.3g}", transform=ax.transAxes, va="top", fontsize=7
            )  # fmt: skip
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(c, fontsize=8)
            if j == 0:
                ylabel = "predicted (um)" if kind == "pred_vs_true" else "residual (um)"
                ax.set_ylabel(f"{r}\n{ylabel}", fontsize=7)
            if i == len(rows) - 1:
                ax.set_xlabel("true depth (um)", fontsize=7)
    return _finish(fig, path, title)


def plot_metric_bars(
    categories: Sequence[str],
    values: Mapping[str, Mapping[str, Sequence[tuple[float, float]]]],
    path: str | os.PathLike[str],
    *,
    title: str = "",
) -> Path:
    """Grouped bars with error bars, one panel per metric (the paper's Fig. 5).

    Parameters
    ----------
    categories : the bar groups along x (e.g. grids)
    values : mapping metric -> series -> [(mean, spread) per category]
        One panel per metric, one bar colour per series (e.g. split).
    """
    metrics = list(values)
    fig, axes = _metric_panels(len(metrics))
    x = np.arange(len(categories))
    for k, metric in enumerate(metrics):
        ax = axes[0][k]
        series = list(values[metric])
        width = 0.8 / max(len(series), 1)
        for s_i, s in enumerate(series):
            mv = np.asarray(values[metric][s], np.float64).reshape(-1, 2)
            offset = (s_i - (len(series) - 1) / 2) * width
            ax.bar(x + offset, mv[:, 0], width, yerr=mv[:, 1], capsize=2, label=s)
        ax.set_xticks(x, list(categories), fontsize=7)
        ax.set_ylabel(metric, fontsize=8)
        ax.tick_params(labelsize=7)
        if len(series) > 1:
            ax.legend(fontsize=7)
    return _finish(fig, path, title)


def plot_metric_curves(
    x: Sequence[float],
    curves: Mapping[str, Mapping[str, Sequence[tuple[float, float]]]],
    path: str | os.PathLike[str],
    *,
    xlabel: str = "training data (%)",
    title: str = "",
) -> Path:
    """Lines with error bars, one panel per metric (the paper's Fig. 6).

    Parameters
    ----------
    x : the x values (e.g. training fractions in %)
    curves : mapping metric -> series label -> [(mean, spread) per x]
    """
    metrics = list(curves)
    fig, axes = _metric_panels(len(metrics))
    for k, metric in enumerate(metrics):
        ax = axes[0][k]
        for label, points in curves[metric].items():
            mv = np.asarray(points, np.float64).reshape(-1, 2)
            ax.errorbar(x, mv[:, 0], yerr=mv[:, 1], marker="o", ms=3, capsize=2, label=label)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(metric, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.invert_xaxis()
        ax.legend(fontsize=7)
    return _finish(fig, path, title)


def plot_focus_vs_depth(
    depth_um: Mapping[str, np.ndarray],
    features: Mapping[str, Mapping[str, np.ndarray]],
    path: str | os.PathLike[str],
    *,
    title: str = "",
) -> Path:
    """Focus measures against depth, one panel per measure, one colour per robot.

    Parameters
    ----------
    depth_um : mapping robot -> (N,) depths
    features : mapping measure -> robot -> (N,) values (any scale; each robot's
        values are standardised so that the robots share an axis)
    """
    names = list(features)
    n_cols = min(3, len(names))
    n_rows = -(-len(names) // n_cols)
    fig = Figure(figsize=(3.2 * n_cols, 2.5 * n_rows), dpi=120)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for k, name in enumerate(names):
        ax = axes[k // n_cols][k % n_cols]
        for robot, values in features[name].items():
            v = np.asarray(values, np.float64)
            z = (v - v.mean()) / (v.std() or 1.0)
            ax.scatter(depth_um[robot], z, s=3, alpha=0.5, lw=0, label=robot)
        ax.axvline(0.0, color="0.6", lw=0.8)
        ax.set_title(name, fontsize=8)
        ax.set_xlabel("depth (um)", fontsize=7)
        ax.set_ylabel("standardised value", fontsize=7)
        ax.tick_params(labelsize=6)
    for k in range(len(names), n_rows * n_cols):
        axes[k // n_cols][k % n_cols].set_axis_off()
    axes[0][0].legend(fontsize=6, markerscale=3)
    return _finish(fig, path, title)


def plot_bound_panels(
    panels: Mapping[str, tuple[DepthBound, Sequence[tuple[str, Sequence[BandBound]]]]],
    path: str | os.PathLike[str],
    *,
    title: str = "",
) -> Path:
    """RMSE per depth band of several estimators and the bound, one panel per robot (log y).

    Parameters
    ----------
    panels : mapping robot -> (bound, [(series label, BandBound rows), ...])
        Each panel as `microdepth.report.accuracy.draw_against_bound` draws it.
    """
    fig, axes = _metric_panels(max(len(panels), 1))
    fig.set_size_inches(5.0 * max(len(panels), 1), 4.2)
    for k, (robot, (bound, series)) in enumerate(panels.items()):
        ax = axes[0][k]
        draw_against_bound(ax, bound, series)
        ax.set_title(robot, fontsize=8)
    return _finish(fig, path, title)
