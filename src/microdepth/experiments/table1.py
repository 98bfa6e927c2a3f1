"""Table I: every method on every robot, for each split, over the seeds.

`table_rows` summarises the Table I runs per (robot, split, method);
`write_table1` writes them with the methods' cost (``table1.csv``,
`TABLE1_COLUMNS`); `prediction_figures` draws the test predictions of the
lowest seed of each cell; `fusion_claim` checks the paper's first claim.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from microdepth.experiments.runner import RunRecord
from microdepth.experiments.summary import count, per_seed, summarise, summary_columns
from microdepth.io import write_csv
from microdepth.report import plot_prediction_panels
from microdepth.report.records import Claim, ModelCost, SeedSummary

__all__ = [
    "TABLE1_COLUMNS",
    "TABLE1_KEYS",
    "fusion_claim",
    "prediction_figures",
    "table_records",
    "table_rows",
    "write_table1",
]

TABLE1_KEYS = ("robot", "split", "method")
#: The cost columns of ``table1.csv`` (parameters in millions, thop GFLOPs, frames/s).
COST_COLUMNS = ("params_m", "gflops", "params_m_224", "gflops_224", "throughput_fps")
TABLE1_COLUMNS = (*summary_columns(TABLE1_KEYS), *COST_COLUMNS)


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
