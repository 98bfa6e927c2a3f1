"""Summaries over seeds and the CSV rows of records, shared by the study modules."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from microdepth.experiments.runner import RunRecord
from microdepth.io import write_csv
from microdepth.report.records import STAT_COLUMNS, SeedSummary, record_columns

__all__ = [
    "FIGURE_METRICS",
    "count",
    "mean_and_sd",
    "mean_spread",
    "per_seed",
    "summarise",
    "summary_columns",
    "write_records",
    "write_summaries",
]


#: The panels of the studies' figures: axis label -> `SeedSummary` metric.
FIGURE_METRICS = (("MSE (um^2)", "mse"), ("R^2", "r2"))


def mean_and_sd(row: SeedSummary | None, metric: str) -> tuple[float, float]:
    """``(<metric>_mean, <metric>_std)`` of a summary; ``(nan, 0)`` for a missing one."""
    if row is None:
        return float("nan"), 0.0
    return getattr(row, f"{metric}_mean"), getattr(row, f"{metric}_std")


def mean_spread(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (0 for one value) and count of the finite values."""
    v = np.asarray([x for x in values if math.isfinite(x)], np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def summarise(records: Sequence[RunRecord], keys: Sequence[str]) -> list[SeedSummary]:
    """One `SeedSummary` per group of runs with equal ``keys`` fields, in order of appearance."""
    groups: dict[tuple[Any, ...], list[RunRecord]] = {}
    for r in records:
        groups.setdefault(tuple(getattr(r, k) for k in keys), []).append(r)
    out = []
    for rs in groups.values():
        mse, mse_sd, n = mean_spread(r.mse for r in rs)
        r2, r2_sd, _ = mean_spread(r.r2 for r in rs)
        first = rs[0]
        out.append(
            SeedSummary(
                robot=first.robot,
                split=first.split,
                method=first.method,
                grid=first.grid,
                fraction=first.fraction,
                n_seeds=n,
                seeds=" ".join(str(r.seed) for r in rs),
                mse_mean=mse,
                mse_std=mse_sd,
                r2_mean=r2,
                r2_std=r2_sd,
                n_train=first.n_train,
                n_test=first.n_test,
            )
        )
    return out


def summary_columns(keys: Sequence[str]) -> tuple[str, ...]:
    """The CSV header of summaries grouped by ``keys``: the keys, then `STAT_COLUMNS`."""
    return (*keys, *STAT_COLUMNS)


def write_summaries(path: Path, rows: Sequence[SeedSummary], keys: Sequence[str]) -> Path:
    """Write summaries grouped by ``keys`` (`summary_columns`)."""
    columns = summary_columns(keys)
    return write_csv(path, columns, ([getattr(r, c) for c in columns] for r in rows))


def write_records(path: Path, rows: Sequence[Any], cls: type[Any]) -> Path:
    """Write records of the dataclass ``cls``, one column per field (`record_columns`)."""
    columns = record_columns(cls)
    return write_csv(path, columns, ([getattr(r, c) for c in columns] for r in rows))


def per_seed(records: Sequence[RunRecord], **match: Any) -> dict[int, float]:
    """Seed -> test MSE of the runs whose fields equal ``match``."""
    return {
        r.seed: float(r.mse) for r in records if all(getattr(r, k) == v for k, v in match.items())
    }


def count(outcomes: Sequence[bool]) -> str:
    """``"k of n"`` for the outcomes that hold; ``"-"`` when there are none."""
    return f"{sum(outcomes)} of {len(outcomes)}" if outcomes else "-"
