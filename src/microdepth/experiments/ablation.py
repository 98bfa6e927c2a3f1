"""Grid ablation (the paper's Fig. 5): the ablation model on robot 1 with each grid.

`ablation_rows` summarises its runs per (robot, split, grid) (``ablation.csv``,
`ABLATION_COLUMNS`); `ablation_figure` draws MSE and R^2 per grid;
`grid_claim` checks that the adaptive grid beats every uniform one. `STUDY`
is the study.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

from microdepth.experiments.config import AblationSettings, ReproduceConfig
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
from microdepth.report import plot_metric_bars
from microdepth.report import text as md
from microdepth.report.records import Claim, SeedSummary

__all__ = [
    "ABLATION_COLUMNS",
    "STUDY",
    "ablation_figure",
    "ablation_rows",
    "ablation_runs",
    "grid_claim",
    "write_ablation",
]

ABLATION_KEYS = ("robot", "split", "grid")
ABLATION_COLUMNS = summary_columns(ABLATION_KEYS)


def ablation_runs(cfg: ReproduceConfig, robots: Sequence[str]) -> Iterator[RunSpec]:
    """The ablation model on robot 1 with each grid, split and seed (all data)."""
    abl = cfg.ablation
    for grid in abl.grids:
        for split in abl.splits:
            for seed in abl.seeds:
                yield RunSpec(robots[0], abl.model, grid, split, 1.0, int(seed))


def ablation_rows(settings: AblationSettings, records: Sequence[RunRecord]) -> list[SeedSummary]:
    """One summary per (robot, split, grid) of the ablation's runs."""
    runs = [
        r
        for r in records
        if "ablation" in r.studies.split()
        and r.method == settings.model
        and r.split in settings.splits
        and r.seed in settings.seeds
    ]
    return summarise(runs, ABLATION_KEYS)


def write_ablation(path: Path, rows: Sequence[SeedSummary]) -> Path:
    """``ablation.csv`` (`ABLATION_COLUMNS`)."""
    return write_summaries(path, rows, ABLATION_KEYS)


def ablation_figure(rows: Sequence[SeedSummary], model: str, robot: str, path: Path) -> Path:
    """Bars of MSE and R^2 (mean ± sd over seeds) per grid, one colour per split."""
    grids = list(dict.fromkeys(r.grid for r in rows))
    splits = list(dict.fromkeys(r.split for r in rows))
    by = {(r.split, r.grid): r for r in rows}
    values = {
        label: {s: [mean_and_sd(by.get((s, g)), key) for g in grids] for s in splits}
        for label, key in FIGURE_METRICS
    }
    return plot_metric_bars(
        [g.replace("uniform:", "uniform ") for g in grids],
        values,
        path,
        title=f"{model} on {robot}: grids (mean ± sd over seeds)",
    )


def grid_claim(
    robot: str,
    split: str,
    model: str,
    rows: Sequence[SeedSummary],
    records: Sequence[RunRecord],
) -> Claim | None:
    """The adaptive grid beats every uniform grid (``model`` on ``robot``, one split).

    None without both an adaptive and a uniform grid on this split. Seed by
    seed: the adaptive run's MSE is below that of every other grid's run.
    """
    abl = [r for r in rows if r.split == split]
    adaptive = [r for r in abl if r.grid == "adaptive"]
    uniform = [r for r in abl if r.grid.startswith("uniform")]
    if not (adaptive and uniform):
        return None
    ad, best = adaptive[0], min(uniform, key=lambda r: r.mse_mean)
    by_grid = {
        g: per_seed(records, robot=robot, split=split, method=model, grid=g, fraction=1.0)
        for g in {r.grid for r in abl}
    }
    seeds = sorted(set.intersection(*(set(v) for v in by_grid.values())))
    wins = [
        all(by_grid["adaptive"][k] < v[k] for g, v in by_grid.items() if g != "adaptive")
        for k in seeds
    ]
    holds = bool(ad.mse_mean < best.mse_mean)
    return Claim(
        claim="adaptive grid beats every uniform grid",
        paper="0.027 vs best uniform 0.034 um^2 (4x4)",
        split=split,
        observed=f"{ad.mse_mean:.3g} vs best uniform {best.mse_mean:.3g} um^2 ({best.grid})",
        holds=holds,
        direction=holds,
        seeds=count(wins),
        seeds_lower=count(wins),
    )


def _figure(ctx: StudyContext, rows: list[SeedSummary]) -> dict[str, Path]:
    if not rows:
        return {}
    model, path = ctx.cfg.ablation.model, ctx.fig_dir / "ablation_grids.png"
    return {"ablation_figure": ablation_figure(rows, model, ctx.robots[0], path)}


def _claim(ctx: StudyContext, rows: list[SeedSummary], split: str) -> Claim | None:
    return grid_claim(ctx.robots[0], split, ctx.cfg.ablation.model, rows, ctx.runs)


#: The grid ablation: its runs tag ``"ablation"``.
STUDY = Study(
    "ablation",
    runs=ablation_runs,
    rows=lambda ctx: ablation_rows(ctx.cfg.ablation, ctx.runs),
    table=lambda ctx, rows: {"ablation": write_ablation(ctx.out / "ablation.csv", rows)},
    figure=_figure,
    claim=_claim,
    section=lambda ctx, rows: md.ablation_section(ctx.cfg.ablation.model, ctx.robots[0], rows),
)
