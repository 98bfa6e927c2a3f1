"""The results the reproduction report shows, one frozen dataclass per kind of row.

`microdepth.experiments` computes these records and writes them to its CSV
files; `microdepth.report.text` writes the report's sections from them. A
record whose CSV has exactly its columns says so (`record_columns`); the
summaries over seeds are written with the grouping columns of their study
first (see the study modules of `microdepth.experiments`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from microdepth.evaluate import BAND_BOUND_COLUMNS, BandBound
from microdepth.simulate import DepthBound

__all__ = [
    "BOUND_COLUMNS",
    "STAT_COLUMNS",
    "BoundRow",
    "Claim",
    "FocusCorrelation",
    "Invocation",
    "KnockoutSummary",
    "ModelCost",
    "ProbeScore",
    "RobotBound",
    "SeedSummary",
    "record_columns",
]


def record_columns(cls: type[Any]) -> tuple[str, ...]:
    """The field names of a record dataclass, in order: its CSV header."""
    return tuple(f.name for f in dataclasses.fields(cls))


#: Columns of a `SeedSummary` that every summary CSV holds after its grouping columns.
STAT_COLUMNS = (
    "n_seeds",
    "seeds",
    "mse_mean",
    "mse_std",
    "r2_mean",
    "r2_std",
    "n_train",
    "n_test",
)


@dataclass(frozen=True)
class SeedSummary:
    """Test MSE (um^2) and R^2 of one group of runs (one cell of a table), over its seeds.

    The grouping fields (``robot``, ``split``, ``method``, ``grid``,
    ``fraction``) are those of the group's runs; a study keeps the ones it
    groups by (Table I: robot, split, method). ``*_std`` is the sample
    standard deviation (0 for one seed); ``seeds`` lists them, space-separated.
    ``n_train`` and ``n_test`` are the frame counts of the group's first run.
    """

    robot: str
    split: str
    method: str
    grid: str
    fraction: float
    n_seeds: int
    seeds: str
    mse_mean: float
    mse_std: float
    r2_mean: float
    r2_std: float
    n_train: int
    n_test: int


@dataclass(frozen=True)
class Claim:
    """One of the paper's headline claims, checked on robot 1 for one split.

    ``holds`` compares the means over the seeds; ``seeds`` counts the seeds
    for which the claim holds run against run (``"k of n"``, ``"-"`` when no
    seed has both runs); ``seeds_lower`` counts those where it holds in
    direction at all (for the first claim: the fused model's MSE is lower).
    """

    claim: str
    paper: str
    split: str
    observed: str
    holds: bool
    direction: bool
    seeds: str
    seeds_lower: str


@dataclass(frozen=True)
class ModelCost:
    """Size and speed of one method: the Table I cost columns (``cost.csv``).

    ``params`` and ``gflops`` (thop multiply-accumulates / 1e9, the paper's
    convention) at the runs' input side ``image_size`` and at 224 px;
    throughput (frames/s) at ``batch_size`` and one-frame latency (ms), FP32;
    the device, its name, the torch threads and the 1-min load average while
    timing (NaN where the system does not report it).
    """

    method: str
    params: int
    gflops: float
    params_224: int
    gflops_224: float
    throughput_fps: float
    latency_ms: float
    batch_size: int
    image_size: int
    device: str
    device_name: str
    threads: int
    load_average: float


@dataclass(frozen=True)
class FocusCorrelation:
    """Spearman correlation of one focus measure with z and with |z| on one robot.

    ``region``: ``"robot box"`` (the measure pooled on the robot's box) or
    ``"whole frame"``; ``found_fraction``: share of the frames where the
    robot was found.
    """

    robot: str
    region: str
    measure: str
    spearman_z: float
    spearman_abs_z: float
    found_fraction: float


@dataclass(frozen=True)
class ProbeScore:
    """Test score of the ridge probe from the physics features to ``target`` (z or |z|)."""

    robot: str
    image_size: int
    split: str
    target: str
    mse: float
    r2: float
    penalty: float
    n_train: int
    n_test: int


@dataclass(frozen=True)
class KnockoutSummary:
    """A fused method's test MSE as trained and with its physics features at 0.

    Means over ``n_seeds`` Table I runs of ``mse``, ``mse_physics_off`` (um^2)
    and the spread over the test frames (sd, um) of the deep and the physics
    parts of the prediction.
    """

    robot: str
    split: str
    method: str
    n_seeds: int
    mse: float
    mse_physics_off: float
    sd_deep_um: float
    sd_physics_um: float


@dataclass(frozen=True)
class Invocation:
    """One invocation of a reproduction (a line of ``invocations.jsonl``).

    ``finished``: local time stamp; ``seconds``: wall time; ``cpu_seconds``:
    CPU time of the process and its finished workers; runs ``trained`` and
    ``skipped`` (found done); the 15-min load average at the end.
    """

    finished: str
    seconds: float
    cpu_seconds: float
    trained: int
    skipped: int
    load_average_15min: float
    command: str


@dataclass(frozen=True)
class RobotBound:
    """The Cramer-Rao bound of one robot's simulated setup, as the runs' input sees it.

    ``label`` says what it was computed for (`microdepth.simulate.SimulatedSetup`);
    ``edges_um`` are the depth bands (B + 1,) of equal width over the robot's
    depths, on which the bound was computed densely.
    """

    robot: str
    label: str
    bound: DepthBound
    edges_um: np.ndarray


#: Columns of ``bound.csv``: the Table I cell, then its `BandBound` fields.
BOUND_COLUMNS = ("robot", "split", "method", "n_seeds", *BAND_BOUND_COLUMNS)


@dataclass(frozen=True)
class BoundRow:
    """A Table I cell's test RMSE in one depth band beside its robot's bound (``bound.csv``).

    The cell's test predictions are pooled over its ``n_seeds`` seeds.
    """

    robot: str
    split: str
    method: str
    n_seeds: int
    band: BandBound

    def values(self) -> list[object]:
        """The row of ``bound.csv``, in the order of `BOUND_COLUMNS`."""
        return [self.robot, self.split, self.method, self.n_seeds, *dataclasses.astuple(self.band)]
