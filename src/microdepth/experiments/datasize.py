"""Training-data size (the paper's Fig. 6): methods on nested shares of robot 1's training split.

`datasize_rows` summarises its runs per (robot, split, method, fraction)
(``datasize.csv``, `DATASIZE_COLUMNS`); `datasize_figure` draws MSE and R^2
against the share; `datasize_claim` checks that the fused model on the
smallest share beats ResNet50 on all of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from microdepth.experiments.config import DataSizeSettings
from microdepth.experiments.runner import RunRecord
from microdepth.experiments.summary import (
    FIGURE_METRICS,
    count,
    mean_and_sd,
    per_seed,
    summarise,
    summary_columns,
    write_summaries,
)
from microdepth.report import plot_metric_curves
from microdepth.report.records import Claim, SeedSummary

__all__ = [
    "DATASIZE_COLUMNS",
    "datasize_claim",
    "datasize_figure",
    "datasize_rows",
    "write_datasize",
]

DATASIZE_KEYS = ("robot", "split", "method", "fraction")
DATASIZE_COLUMNS = summary_columns(DATASIZE_KEYS)


def datasize_rows(settings: DataSizeSettings, records: Sequence[RunRecord]) -> list[SeedSummary]:
    """One summary per (robot, split, method, fraction) of the study's runs."""
    runs = [
        r
        for r in records
        if "datasize" in r.studies.split()
        and r.split in settings.splits
        and r.seed in settings.seeds
    ]
    return summarise(runs, DATASIZE_KEYS)


def write_datasize(path: Path, rows: Sequence[SeedSummary]) -> Path:
    """``datasize.csv`` (`DATASIZE_COLUMNS`)."""
    return write_summaries(path, rows, DATASIZE_KEYS)


def datasize_figure(rows: Sequence[SeedSummary], robot: str, path: Path) -> Path:
    """MSE and R^2 (mean ± sd over seeds) against the training share, one line per method."""
    fracs = sorted({r.fraction for r in rows}, reverse=True)
    by = {(r.split, r.method, r.fraction): r for r in rows}
    series = list(dict.fromkeys((r.split, r.method) for r in rows))
    curves = {
        label: {
            f"{m} ({s})": [mean_and_sd(by.get((s, m, f)), key) for f in fracs] for s, m in series
        }
        for label, key in FIGURE_METRICS
    }
    return plot_metric_curves(
        [100 * f for f in fracs],
        curves,
        path,
        title=f"training-set size on {robot} (mean ± sd over seeds)",
    )


def datasize_claim(
    robot: str, split: str, rows: Sequence[SeedSummary], records: Sequence[RunRecord]
) -> Claim | None:
    """The fused model on the smallest share beats ResNet50 on all of robot 1's training data.

    None unless both runs are in the study on this split. Seed by seed: the
    fused run's MSE is below the plain run's.
    """
    d = {(r.method, r.fraction): r for r in rows if r.split == split}
    fmin = min((f for _, f in d), default=None)
    if fmin is None or ("physics-resnet50", fmin) not in d or ("resnet50", 1.0) not in d:
        return None
    a, b = d[("physics-resnet50", fmin)], d[("resnet50", 1.0)]
    a_s = per_seed(records, robot=robot, split=split, method="physics-resnet50",
                   grid="adaptive", fraction=fmin)  # fmt: skip
    b_s = per_seed(records, robot=robot, split=split, method="resnet50", fraction=1.0)
    wins = [a_s[k] < b_s[k] for k in sorted(set(a_s) & set(b_s))]
    holds = bool(a.mse_mean < b.mse_mean)
    return Claim(
        claim=f"fused model on {100 * fmin:.0f} % of the training data beats ResNet50 on 100 %",
        paper="holds (MSE rises by 0.038 vs 0.099 um^2 from 100 to 20 %)",
        split=split,
        observed=f"{a.mse_mean:.3g} vs {b.mse_mean:.3g} um^2",
        holds=holds,
        direction=holds,
        seeds=count(wins),
        seeds_lower=count(wins),
    )
