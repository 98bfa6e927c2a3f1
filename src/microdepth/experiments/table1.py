"""Table I: every method on every robot, for each split, over the seeds.

`table_rows` summarises the Table I runs per (robot, split, method);
`write_table1` writes them with the methods' cost (``table1.csv``,
`TABLE1_COLUMNS`; the cost is `microdepth.experiments.cost_table`'s);
`prediction_figures` draws the test predictions of the lowest seed of each
cell; `fusion_claim` checks the paper's first claim. `STUDY` is the study.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.cost_table import model_costs, write_costs
from microdepth.experiments.plan import RunSpec
from microdepth.experiments.runner import RunRecord
from microdepth.experiments.study import Study, StudyContext
from microdepth.experiments.summary import count, per_seed, summarise, summary_columns
from microdepth.io import write_csv
from microdepth.report import plot_prediction_panels
from microdepth.report import text as md
from microdepth.report.records import Claim, ModelCost, SeedSummary

__all__ = [
    "STUDY",
    "TABLE1_COLUMNS",
    "TABLE1_KEYS",
    "Table1",
    "fusion_claim",
    "prediction_figures",
    "table_records",
    "table_rows",
    "table_runs",
    "write_table1",
]

TABLE1_KEYS = ("robot", "split", "method")
#: The cost columns of ``table1.csv`` (parameters in millions, thop GFLOPs, frames/s).
COST_COLUMNS = ("params_m", "gflops", "params_m_224", "gflops_224", "throughput_fps")
TABLE1_COLUMNS = (*summary_columns(TABLE1_KEYS), *COST_COLUMNS)


def table_runs(cfg: ReproduceConfig, robots: Sequence[str]) -> Iterator[RunSpec]:
    """Every method of ``cfg.methods`` on its robots, splits and seeds (adaptive grid, all data).

    ``cfg.method_seeds`` and ``cfg.method_robots`` reduce a method's seeds
    and robots (the first robots).
    """
    for method in cfg.methods:
        seeds = cfg.method_seeds.get(method, cfg.seeds)
        n_robots = cfg.method_robots.get(method, len(robots))
        for robot in robots[:n_robots]:
            for split in cfg.splits:
                for seed in seeds:
                    yield RunSpec(robot, method, "adaptive", split, 1.0, int(seed))


def table_records(records: Sequence[RunRecord]) -> list[RunRecord]:
    """The runs of Table I."""
    return [r for r in records if "table" in r.studies.split()]


def table_rows(records: Sequence[RunRecord]) -> list[SeedSummary]:
    """One summary per (robot, split, method) of the Table I runs."""
    return summarise(table_records(records), TABLE1_KEYS)


def write_table1(path: Path, rows: Sequence[SeedSummary], costs: Mapping[str, ModelCost]) -> Path:
    """``table1.csv``: the summaries and their method's cost (NaN or 0 where not measured)."""

    def cost_values(method: str) -> list[float]:
        c = costs.get(method)
        if c is None:
            return [0.0, float("nan"), 0.0, float("nan"), float("nan")]
        return [c.params / 1e6, c.gflops, c.params_224 / 1e6, c.gflops_224, c.throughput_fps]

    keyed = summary_columns(TABLE1_KEYS)
    return write_csv(
        path,
        TABLE1_COLUMNS,
        ([*(getattr(r, c) for c in keyed), *cost_values(r.method)] for r in rows),
    )


def prediction_figures(
    records: Sequence[RunRecord],
    robots: Sequence[str],
    methods: Sequence[str],
    splits: Sequence[str],
    fig_dir: Path,
) -> dict[str, Path]:
    """Predicted vs true and residual vs depth, one panel per (robot, method), per split.

    Each panel shows the test predictions of the cell's lowest seed. Returns
    ``pred_vs_true_<split>`` and ``residual_vs_depth_<split>`` -> PNG path for
    the splits that have Table I runs.
    """
    runs = table_records(records)
    files: dict[str, Path] = {}
    for split in splits:
        panels: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        for robot in robots:
            for method in methods:
                rs = [r for r in runs if (r.robot, r.method, r.split) == (robot, method, split)]
                if rs:
                    p = min(rs, key=lambda x: x.seed).predictions
                    panels[(robot, method)] = (p.true_um, p.predicted_um)
        if not panels:
            continue
        for kind, stem in (("pred_vs_true", "pred_vs_true"), ("residual", "residual_vs_depth")):
            files[f"{stem}_{split}"] = plot_prediction_panels(
                panels,
                fig_dir / f"{stem}_{split}.png",
                kind=kind,
                title=f"test split, {split} split, lowest seed per cell",
            )
    return files


def fusion_claim(
    robot: str, split: str, table: Sequence[SeedSummary], records: Sequence[RunRecord]
) -> Claim | None:
    """The fused model lowers the MSE by more than 60 % against ResNet50 on ``robot``.

    None when Table I lacks one of the two methods on this split. Seed by
    seed (``seeds``): the fused run's MSE is below 0.4 times the plain run's;
    ``seeds_lower``: it is lower at all.
    """
    cells = {(r.robot, r.split, r.method): r for r in table}
    fused, base = (
        cells.get((robot, split, "physics-resnet50")),
        cells.get((robot, split, "resnet50")),
    )
    if not (fused and base):
        return None
    red = 1 - fused.mse_mean / base.mse_mean
    f_s = per_seed(records, robot=robot, split=split, method="physics-resnet50",
                   grid="adaptive", fraction=1.0)  # fmt: skip
    b_s = per_seed(records, robot=robot, split=split, method="resnet50", fraction=1.0)
    both = sorted(set(f_s) & set(b_s))
    return Claim(
        claim="fused model lowers MSE by more than 60 % vs ResNet50 on robot 1",
        paper="0.027 vs 0.075 um^2 (-64 %)",
        split=split,
        observed=f"{fused.mse_mean:.3g} vs {base.mse_mean:.3g} um^2 ({-100 * red:+.0f} %)",
        holds=bool(red > 0.6),
        direction=bool(red > 0),
        seeds=count([f_s[k] < 0.4 * b_s[k] for k in both]),
        seeds_lower=count([f_s[k] < b_s[k] for k in both]),
    )


@dataclass(frozen=True)
class Table1:
    """The rows of Table I: one summary per cell, and each method's cost by method."""

    summaries: list[SeedSummary]
    costs: dict[str, ModelCost]


def _rows(ctx: StudyContext) -> Table1:
    """Summaries of the Table I runs and each method's cost, timed on robot 1's frames."""
    methods = list(dict.fromkeys(ctx.cfg.methods))
    data = ctx.datasets[ctx.robots[0]]
    costs = model_costs(ctx.cfg, methods, ctx.out, data) if methods else {}
    return Table1(table_rows(ctx.runs), costs)


def _tables(ctx: StudyContext, rows: Table1) -> dict[str, Path]:
    return {
        "table1": write_table1(ctx.out / "table1.csv", rows.summaries, rows.costs),
        "cost": write_costs(ctx.out / "cost.csv", list(rows.costs.values())),
    }


def _figures(ctx: StudyContext, rows: Table1) -> dict[str, Path]:
    cfg = ctx.cfg
    return prediction_figures(ctx.runs, ctx.robots, cfg.methods, cfg.splits, ctx.fig_dir)


def _claim(ctx: StudyContext, rows: Table1, split: str) -> Claim | None:
    return fusion_claim(ctx.robots[0], split, rows.summaries, ctx.runs)


def _section(ctx: StudyContext, rows: Table1) -> md.Lines:
    """Table I, the methods' cost, then the prediction figures of the splits that have runs."""
    cfg, robots = ctx.cfg, ctx.robots
    drawn = {r.split for r in table_records(ctx.runs)}
    return [
        *md.table1_section(robots, cfg.splits, cfg.methods, rows.summaries),
        *md.cost_section(
            list(rows.costs.values()),
            image_size=cfg.recipe.input_size,
            batch_size=cfg.cost.batch_size,
            robot=robots[0],
        ),
        *md.prediction_figures_section([s for s in cfg.splits if s in drawn]),
    ]


#: Table I: its runs tag ``"table"``.
STUDY = Study(
    "table",
    runs=table_runs,
    rows=_rows,
    table=_tables,
    figure=_figures,
    claim=_claim,
    section=_section,
)
