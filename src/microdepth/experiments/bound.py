"""Table I against the physical limit: test RMSE per depth band beside each robot's bound.

`robot_bounds` computes, once per robot, the Cramer-Rao bound of the robot's
simulated setup (`microdepth.simulate.dataset_setup`: the dataset's
``simulation.json``, or the simulated robot nearest to a recording) at the
runs' input, on depths dense in `N_BANDS` bands of equal width over the
robot's depths. `bound_rows` sets the test predictions of each Table I cell
(robot, split, method), pooled over its seeds, against it band by band
(`microdepth.evaluate.against_bound`); `write_bound_table` writes
``bound.csv`` (`BOUND_COLUMNS`) and `bound_figure` the figure. `STUDY` is
the study.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microdepth.data import Preprocessing
from microdepth.evaluate import BandBound, against_bound, band_edges, input_bound
from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.runner import RunRecord
from microdepth.experiments.study import Study, StudyContext
from microdepth.experiments.table1 import table_records
from microdepth.io import read_dataset, write_csv
from microdepth.metrics import depth_bands
from microdepth.report import plot_bound_panels
from microdepth.report import text as md
from microdepth.report.records import BOUND_COLUMNS, BoundRow, RobotBound
from microdepth.simulate import dataset_setup

__all__ = [
    "N_BANDS",
    "STUDY",
    "BoundStudy",
    "bound_figure",
    "bound_rows",
    "robot_bounds",
    "write_bound_table",
]

#: Depth bands of the comparison, of equal width over each robot's depths.
N_BANDS = 5


def robot_bounds(cfg: ReproduceConfig, datasets: Mapping[str, Path]) -> dict[str, RobotBound]:
    """Robot -> the bound of its simulated setup at the runs' input (none with ``bound_depths`` 0).

    About ``cfg.bound_depths`` depths over the `N_BANDS` bands of the robot's
    depths (all frames of its dataset); the setup is the median of all of
    its scans (`microdepth.simulate.recorded_setup`).
    """
    if not cfg.bound_depths:
        return {}
    recipe = cfg.recipe
    pre = Preprocessing(recipe.preprocess, recipe.roi_size, recipe.input_size)
    out = {}
    for robot, path in datasets.items():
        index = read_dataset(path)
        depths = index.depth_um
        edges = band_edges(depth_bands(depths, depths, N_BANDS))
        setup = dataset_setup(index, np.arange(len(index)))
        bound = input_bound(setup, edges, pre, total_depths=cfg.bound_depths, progress=cfg.progress)
        out[robot] = RobotBound(robot, setup.label, bound, edges)
    return out


def bound_rows(records: Sequence[RunRecord], bounds: Mapping[str, RobotBound]) -> list[BoundRow]:
    """Each Table I cell's test RMSE per band against its robot's bound, seeds pooled."""
    cells: dict[tuple[str, str, str], list[RunRecord]] = {}
    for r in table_records(records):
        if r.robot in bounds:
            cells.setdefault((r.robot, r.split, r.method), []).append(r)
    rows = []
    for (robot, split, method), runs in cells.items():
        true = np.concatenate([r.predictions.true_um for r in runs])
        pred = np.concatenate([r.predictions.predicted_um for r in runs])
        rb = bounds[robot]
        for band in against_bound(pred, true, rb.bound, rb.edges_um):
            rows.append(BoundRow(robot, split, method, len(runs), band))
    return rows


def write_bound_table(path: Path, rows: Sequence[BoundRow]) -> Path:
    """``bound.csv``: one row per (robot, split, method, band) (`BOUND_COLUMNS`)."""
    return write_csv(path, BOUND_COLUMNS, (r.values() for r in rows))


def bound_figure(
    rows: Sequence[BoundRow], bounds: Mapping[str, RobotBound], path: Path
) -> Path | None:
    """One panel per robot: each cell's test RMSE per band and the bound (None without rows)."""
    if not rows:
        return None
    panels = {}
    for robot, rb in bounds.items():
        series: dict[str, list[BandBound]] = {}
        for r in rows:
            if r.robot == robot:
                series.setdefault(f"{r.method}, {r.split}", []).append(r.band)
        if series:
            panels[robot] = (rb.bound, list(series.items()))
    return plot_bound_panels(panels, path, title="test RMSE per depth band against the bound")


@dataclass(frozen=True)
class BoundStudy:
    """Each robot's bound (none with ``bound_depths`` 0) and every Table I cell's rows beside it."""

    bounds: dict[str, RobotBound]
    rows: list[BoundRow]


def _rows(ctx: StudyContext) -> BoundStudy:
    bounds = robot_bounds(ctx.cfg, ctx.datasets)
    return BoundStudy(bounds, bound_rows(ctx.runs, bounds))


def _figure(ctx: StudyContext, found: BoundStudy) -> dict[str, Path]:
    png = bound_figure(found.rows, found.bounds, ctx.fig_dir / "bound.png")
    return {} if png is None else {"bound_figure": png}


#: Table I against the physical limit (no runs of its own).
STUDY = Study(
    "bound",
    rows=_rows,
    table=lambda ctx, found: {"bound": write_bound_table(ctx.out / "bound.csv", found.rows)},
    figure=_figure,
    section=lambda ctx, found: md.bound_section(list(found.bounds.values()), found.rows),
)
