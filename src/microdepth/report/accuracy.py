"""Figures of one estimator's accuracy and of the Cramer-Rao bound (matplotlib, PNG).

- `plot_predictions`: predicted vs true and residual vs depth.
- `draw_against_bound` / `plot_against_bound`: RMSE per depth band beside
  the bound (`microdepth.evaluate.BoundComparison`).
- `evaluation_figures`: all of these for one `microdepth.evaluate.EvalResult`,
  the figures ``microdepth evaluate`` writes.
- `plot_bound`: the bound against depth, pose known and unknown, at full
  resolution and at the network's input (``microdepth limit``'s figure).
"""

from __future__ import annotations

import math
import os
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter

from microdepth._errors import ConfigError
from microdepth.evaluate import BandBound, BoundComparison, EvalResult, format_ratio
from microdepth.simulate import DepthBound

__all__ = [
    "draw_against_bound",
    "evaluation_figures",
    "plot_against_bound",
    "plot_bound",
    "plot_predictions",
]


def plot_predictions(
    predicted: np.ndarray, true: np.ndarray, out_dir: str | os.PathLike[str], *, title: str = ""
) -> list[Path]:
    """Write ``pred_vs_true.png`` and ``residual_vs_depth.png`` into ``out_dir``.

    Parameters
    ----------
    predicted, true : (N,) array-like
        Depths in um.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = np.asarray(predicted, np.float64)
    t = np.asarray(true, np.float64)
    lo, hi = float(min(p.min(), t.min())), float(max(p.max(), t.max()))
    paths = [out / "pred_vs_true.png", out / "residual_vs_depth.png"]

    fig = Figure(figsize=(4.5, 4.5), dpi=120)
    ax = fig.subplots()
    ax.plot([lo, hi], [lo, hi], color="0.6", lw=1, label="ideal")
    ax.scatter(t, p, s=6, alpha=0.6)
    ax.set_xlabel("true depth (um)")
    ax.set_ylabel("predicted depth (um)")
    ax.set_title(title or "predicted vs true")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(paths[0])

    fig = Figure(figsize=(6, 3.5), dpi=120)
    ax = fig.subplots()
    ax.axhline(0.0, color="0.6", lw=1)
    ax.scatter(t, p - t, s=6, alpha=0.6)
    ax.set_xlabel("true depth (um)")
    ax.set_ylabel("residual, predicted - true (um)")
    ax.set_title(title or "residual vs depth")
    fig.tight_layout()
    fig.savefig(paths[1])
    return paths


def draw_against_bound(
    ax: Axes, bound: DepthBound, series: Sequence[tuple[str, Sequence[BandBound]]]
) -> None:
    """Draw RMSE per band (one marker per band, its width as a bar) and the bound, log y.

    Parameters
    ----------
    ax : matplotlib Axes
    bound : DepthBound
        Drawn against depth at the network input, pose unknown (solid) and known (dotted).
    series : sequence of (label, rows)
        One estimator's `BandBound` rows each; bands without frames are left out.
    """
    s = bound.settings
    for values, style, what in ((bound.input_full_um, "-", "unknown"),
                                (bound.input_known_um, ":", "known")):  # fmt: skip
        finite = np.isfinite(values) & (values > 0)
        if np.any(finite):
            ax.plot(bound.depths_um[finite], values[finite], style, color="k", lw=1.2,
                    label=f"bound, {s.image_size} px input, pose {what}")  # fmt: skip
    shown = False
    for k, (label, rows) in enumerate(series):
        kept = [r for r in rows if r.n > 0 and np.isfinite(r.rmse_um) and r.rmse_um > 0]
        if not kept:
            continue
        if not shown:  # what RMSE / bound divides by: the bound's RMS over each band
            ends = np.array([(r.lo_um, r.hi_um, r.bound_full_um) for r in kept])
            ax.hlines(ends[:, 2], ends[:, 0], ends[:, 1], colors="0.5", lw=3, alpha=0.5,
                      label="bound over each band (RMS)")  # fmt: skip
            shown = True
        half = np.array([(r.hi_um - r.lo_um) / 2 for r in kept])
        # series side by side within a band, so that equal values do not hide each other
        shift = (k - (len(series) - 1) / 2) * 0.12 / max(len(series), 1)
        mid = np.array([(r.lo_um + r.hi_um) / 2 for r in kept]) + shift * 2 * half
        ax.errorbar(mid, [r.rmse_um for r in kept], xerr=half, fmt="o", ms=4, capsize=2,
                    color=f"C{k % 10}", label=f"{label} RMSE")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("depth z (um)", fontsize=8)
    ax.set_ylabel("RMSE and Cramer-Rao bound on z (um)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6)


def plot_against_bound(
    comparison: BoundComparison, path: str | os.PathLike[str], *, name: str = "model"
) -> Path:
    """PNG of one estimator's RMSE per depth band and the bound against depth (log y).

    The title is the bound's label (what it was computed for) and the
    median ratio RMSE / bound over the bands with frames.
    """
    fig = Figure(figsize=(6.4, 4.6), dpi=120)
    ax = fig.subplots()
    draw_against_bound(ax, comparison.bound, [(name, comparison.bands)])
    ratios = [b.ratio for b in comparison.bands if b.n > 0 and math.isfinite(b.ratio)]
    median = format_ratio(float(np.median(ratios))) if ratios else ""
    head = f"{name}: RMSE / bound {median} (median over the bands)" if ratios else name
    ax.set_title("\n".join([head, *textwrap.wrap(comparison.label, 110)]), fontsize=6)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def plot_bound(bound: DepthBound, path: str | os.PathLike[str]) -> Path:
    """PNG of the bound against depth: pose known and unknown, both resolutions.

    Top: the bounds in nm on a log axis. Bottom: each bound over the
    full-resolution, pose-known one, which shows what the nuisance parameters
    and the network's input cost.
    """
    s = bound.settings
    fig = Figure(figsize=(6.4, 5.6), dpi=120)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1.0))
    reference = bound.crlb_known_um
    curves = [
        (bound.crlb_known_um, f"{s.size} px, pose known", "C0", "-"),
        (bound.crlb_full_um, f"{s.size} px, pose unknown", "C0", "--"),
        (bound.input_known_um, f"input {s.image_size} px, pose known", "C1", "-"),
        (bound.input_full_um, f"input {s.image_size} px, pose unknown", "C1", "--"),
    ]
    for values, label, colour, style in curves:
        finite = np.isfinite(values)
        if not np.any(finite):
            continue
        nm = np.where(finite, values * 1e3, np.nan)
        top.plot(bound.depths_um, nm, style, color=colour, marker=".", label=label)
        with np.errstate(invalid="ignore", divide="ignore"):
            bottom.plot(bound.depths_um, values / reference, style, color=colour, marker=".")
    top.set_yscale("log")
    top.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    top.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    top.set_ylabel("Cramer-Rao bound on z (nm)")
    top.set_title(f"{s.robot}, {s.photons_per_pixel:.0f} photons per background pixel")
    top.legend(fontsize=8)
    bottom.set_ylabel(f"over {s.size} px known")
    bottom.set_xlabel("depth z (um)")
    for ax in (top, bottom):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def evaluation_figures(
    result: EvalResult, out_dir: str | os.PathLike[str] | None = None
) -> list[Path]:
    """Draw the figures of an evaluation and list them in its ``evaluation.json``.

    ``pred_vs_true.png`` and ``residual_vs_depth.png`` (`plot_predictions`),
    and ``rmse_vs_bound.png`` (`plot_against_bound`) when the bound was
    computed, into ``out_dir`` (default ``result.out_dir``). The paths are
    appended to ``result.plots`` and ``evaluation.json`` is written again
    (`microdepth.evaluate.EvalResult.write_json`). Returns the new paths.
    """
    out = Path(out_dir) if out_dir is not None else result.out_dir
    if out is None:
        raise ConfigError("evaluation_figures: the result has no out_dir; pass out_dir")
    paths = plot_predictions(result.predicted, result.true, out, title=result.model)
    if result.bound is not None:
        paths.append(plot_against_bound(result.bound, out / "rmse_vs_bound.png", name=result.model))
    result.plots.extend(paths)
    if result.out_dir is not None:
        result.write_json()
    return paths
