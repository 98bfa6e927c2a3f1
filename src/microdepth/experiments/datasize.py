"""Training-data size (the paper's Fig. 6): methods on nested shares of robot 1's training split.

`datasize_rows` summarises its runs per (robot, split, method, fraction)
(``datasize.csv``, `DATASIZE_COLUMNS`); `datasize_figure` draws MSE and R^2
against the share; `datasize_claim` checks that the fused model on the
smallest share beats ResNet50 on all of it. `STUDY` is the study.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

from microdepth.experiments.config import DataSizeSettings, ReproduceConfig
from microdepth.experiments.plan import RunSpec
from microdepth.experiments.runner import RunRecord
from microdepth.experiments.study import Study, StudyContext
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
from microdepth.report import text as md
from microdepth.report.records import Claim, SeedSummary

__all__ = [
    "DATASIZE_COLUMNS",
    "STUDY",
    "datasize_claim",
    "datasize_figure",
    "datasize_rows",
    "datasize_runs",
    "write_datasize",
]

DATASIZE_KEYS = ("robot", "split", "method", "fraction")
DATASIZE_COLUMNS = summary_columns(DATASIZE_KEYS)


def datasize_runs(cfg: ReproduceConfig, robots: Sequence[str]) -> Iterator[RunSpec]:
    """Each method of the study on robot 1 with each share of the data, split and seed."""
    ds = cfg.datasize
    for method in ds.methods:
        for fraction in ds.fractions:
            for split in ds.splits:
                for seed in ds.seeds:
                    yield RunSpec(robots[0], method, "adaptive", split, float(fraction), int(seed))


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


def _figure(ctx: StudyContext, rows: list[SeedSummary]) -> dict[str, Path]:
    if not rows:
        return {}
    path = ctx.fig_dir / "datasize.png"
    return {"datasize_figure": datasize_figure(rows, ctx.robots[0], path)}


#: The training-data-size study: its runs tag ``"datasize"``.
STUDY = Study(
    "datasize",
    runs=datasize_runs,
    rows=lambda ctx: datasize_rows(ctx.cfg.datasize, ctx.runs),
    table=lambda ctx, rows: {"datasize": write_datasize(ctx.out / "datasize.csv", rows)},
    figure=_figure,
    claim=lambda ctx, rows, split: datasize_claim(ctx.robots[0], split, rows, ctx.runs),
    section=lambda ctx, rows: md.datasize_section(ctx.robots[0], rows),
)
