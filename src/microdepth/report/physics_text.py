"""The reproduction report's sections on the physics: the bound, focus measures, probe, knockout.

What the physical limit and the physics features say about depth, one
function per section (re-exported by `microdepth.report.text`): the test
RMSE against the Cramer-Rao bound (`bound_section`), the focus measures
against depth (`focus_section`), the linear probe of the physics features
(`probe_section`) and the fusion knockout (`knockout_section`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from microdepth.evaluate import BandBound, format_ratio
from microdepth.report._markdown import Lines, markdown_table
from microdepth.report.records import (
    BoundRow,
    FocusCorrelation,
    KnockoutSummary,
    ProbeScore,
    RobotBound,
)

__all__ = ["bound_section", "focus_section", "knockout_section", "probe_section"]


def bound_section(bounds: Sequence[RobotBound], rows: Sequence[BoundRow]) -> Lines:
    """Test RMSE per depth band of every Table I cell against its robot's Cramer-Rao bound.

    Empty without rows. Per robot: what the bound was computed for, then a
    table with the bound (pose unknown, at the runs' input) and each cell's
    RMSE and RMSE / bound per band.
    """
    if not rows:
        return []
    s = bounds[0].bound.settings
    lines = [
        "## Against the physical limit",
        "",
        "The Cramer-Rao lower bound on z (`docs/crlb.md`) of each robot's simulated setup, "
        f"at the runs' {s.image_size} px input with the pose and lamp gain unknown: no "
        "unbiased estimator of the depth from one frame has a smaller RMSE. Each cell's test "
        "predictions are pooled over its seeds; the bands cut the robot's depths into equal "
        "parts; a cell reads: RMSE in um (RMSE / bound, frames in the band)."
        + _smallest_ratio(rows),
        "",
    ]
    for rb in bounds:
        cells = [r for r in rows if r.robot == rb.robot]
        if not cells:
            continue
        bands = [c.band for c in cells[: len(rb.edges_um) - 1]]
        header = ["method", "split", *(f"{b.lo_um:.1f}..{b.hi_um:.1f} um" for b in bands)]
        table = [["bound (nm)", "", *(_nm(b.bound_full_um) for b in bands)]]
        keys = list(dict.fromkeys((c.method, c.split, c.n_seeds) for c in cells))
        for method, split, n_seeds in keys:
            mine = [c.band for c in cells if (c.method, c.split) == (method, split)]
            table.append([f"{method} ({n_seeds} seed(s))", split, *(_ratio(b) for b in mine)])
        lines += [f"### {rb.robot}", "", rb.label + ".", "", markdown_table(header, table), ""]
    return [*lines, "![test RMSE against the bound](figures/bound.png)", ""]


def _nm(um: float) -> str:
    return f"{1e3 * um:.3g}" if math.isfinite(um) else "-"


def _ratio(band: BandBound) -> str:
    """``RMSE (RMSE / bound, n)`` of a band, ``-`` for a band without frames."""
    if not math.isfinite(band.rmse_um):
        return "-"
    return f"{band.rmse_um:.3g} ({format_ratio(band.ratio)}, {band.n})"


def _smallest_ratio(rows: Sequence[BoundRow]) -> str:
    """The sentence on the smallest RMSE / bound of any band (empty when none is finite)."""
    ratios = [r.band.ratio for r in rows if math.isfinite(r.band.ratio)]
    if not ratios:
        return ""
    best = min(rows, key=lambda r: r.band.ratio if math.isfinite(r.band.ratio) else math.inf)
    return (
        f" The smallest ratio is {format_ratio(min(ratios))} ({best.method}, {best.split} split, "
        f"{best.robot}, {best.band.lo_um:.1f}..{best.band.hi_um:.1f} um): a ratio of 1 would "
        "be an estimator that uses every photon; a large one says that the error comes from "
        "elsewhere (the variation of robots, poses, optics and cameras between scans, and "
        "what the model makes of it), not from the camera's noise."
    )


def focus_section(correlations: Sequence[FocusCorrelation]) -> Lines:
    """How each focus measure on the robot box follows z and |z|, with the figure."""
    rows = [
        [r.robot, r.measure, f"{r.spearman_z:+.2f}", f"{r.spearman_abs_z:+.2f}"]
        for r in correlations
        if r.region == "robot box"
    ]
    return [
        "## What the focus measures know about depth",
        "",
        "Spearman correlation of each measure, pooled on the robot box, with the depth z and "
        "with |z| over all frames of each robot. A focus measure peaks at focus and falls off on "
        "both sides, so it tracks |z|; the sign of z must come from elsewhere (the asymmetry of "
        "the defocused image: bright focal spot on one side, dark core on the other).",
        "",
        markdown_table(["robot", "measure", "rho(z)", "rho(|z|)"], rows),
        "",
        "![focus measures vs depth](figures/focus_vs_depth.png)",
        "",
    ]


def probe_section(scores: Sequence[ProbeScore]) -> Lines:
    """The ridge probe from the physics features to z and |z|."""
    rows = [
        [r.robot, r.image_size, r.split, r.target, f"{r.mse:.3f}", f"{r.r2:.3f}"] for r in scores
    ]
    header = ["robot", "input (px)", "split", "target", "test MSE (um^2)", "R^2"]
    return [
        "### A linear probe of the physics features",
        "",
        "Ridge regression from the 312 adaptive-grid features (log1p, standardised on the "
        "training frames) to z and to |z|, fitted on the training frames of seed 0, penalty "
        "chosen on its validation frames, scored on its test frames; at the training input "
        "side and at the paper's 224 px. A focus measure is even in z, so a high |z| score "
        "beside a low z score means the features tell the distance from focus, not the side.",
        "",
        markdown_table(header, rows),
        "",
    ]


def knockout_section(rows: Sequence[KnockoutSummary]) -> Lines:
    """What the fused models take from their physics features; empty without fused runs."""
    if not rows:
        return []
    cells = [
        [r.method, r.robot, r.split, r.n_seeds, f"{r.mse:.3f}", f"{r.mse_physics_off:.3f}",
         f"{r.sd_deep_um:.2f}", f"{r.sd_physics_um:.2f}"]
        for r in rows
    ]  # fmt: skip
    header = [
        "method",
        "robot",
        "split",
        "seeds",
        "MSE",
        "MSE, physics at 0",
        "sd deep part",
        "sd physics part",
    ]
    return [
        "### What the fused models use",
        "",
        "The fused head is linear: depth = w_deep . deep + w_phys . phys + b. On each fused "
        "Table I run's test frames: the MSE as trained, the MSE with the physics features "
        "set to 0 (their training mean), and the spread (sd over the test frames, um) of "
        "each part's contribution to the prediction; means over the seeds.",
        "",
        markdown_table(header, cells),
        "",
    ]
