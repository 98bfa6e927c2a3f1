"""Training the planned runs, one after another or in a pool of processes, and their records.

`train_one` trains (or resumes) one run with `microdepth.train.train`,
scores its best model on its test frames with `microdepth.evaluate.evaluate`
and writes the predictions beside it (``predictions.csv``, `PREDICTION_COLUMNS`).
`train_all` does that for every run not done yet, in ``cfg.jobs`` worker
processes when there are several. `run_record` reads a finished run back as
a `RunRecord`; `write_runs` and `write_predictions` write the rows of all
runs (``runs.csv``, ``predictions.csv`` of the reproduction).
"""

from __future__ import annotations

import csv
import dataclasses
import multiprocessing
import os
import shutil
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from microdepth.data import Split
from microdepth.evaluate import evaluate
from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.plan import (
    RUN_PREDICTIONS,
    RunSpec,
    run_dir,
    run_state,
    train_config,
)
from microdepth.io import read_dataset, write_csv
from microdepth.metrics import regression_metrics
from microdepth.train import TrainRecord, TrainRecordError, train

__all__ = [
    "PREDICTION_COLUMNS",
    "RUN_COLUMNS",
    "Predictions",
    "RunRecord",
    "pending_runs",
    "read_predictions",
    "run_record",
    "threads_per_run",
    "train_all",
    "train_one",
    "write_predictions",
    "write_runs",
]

#: Columns of a run's ``predictions.csv``: one row per test frame.
PREDICTION_COLUMNS = ("index", "file", "scan", "true_um", "predicted_um")


@dataclass(frozen=True)
class Predictions:
    """A run's test predictions: (N,) arrays, one entry per test frame."""

    index: np.ndarray  #: frame indices in the dataset, int64
    file: np.ndarray  #: frame names, str
    scan: np.ndarray  #: z-scan ids, int64
    true_um: np.ndarray  #: true depths (um), float64
    predicted_um: np.ndarray  #: predicted depths (um), float64


@dataclass(frozen=True)
class RunRecord:
    """One finished run: what it is, its test scores (um^2, um) and its predictions.

    ``grid`` is empty for methods without a physics branch; ``studies``
    lists the studies that use the run, space-separated; ``train_seconds``
    adds up the epochs' clocks; ``weights`` are the initial weights used.
    """

    robot: str
    method: str
    grid: str
    split: str
    fraction: float
    seed: int
    n_train: int
    n_val: int
    n_test: int
    mse: float
    r2: float
    rmse: float
    mae: float
    bias: float
    best_epoch: int
    train_seconds: float
    weights: str
    studies: str
    run: str
    predictions: Predictions


#: Columns of ``runs.csv``: the fields of `RunRecord` but its predictions.
RUN_COLUMNS = tuple(f.name for f in dataclasses.fields(RunRecord) if f.name != "predictions")
#: Columns of the reproduction's ``predictions.csv``: the run, then its prediction.
ALL_PREDICTION_COLUMNS = ("robot", "run", "method", "grid", "split", "fraction", "seed",
                          *PREDICTION_COLUMNS)  # fmt: skip


def read_predictions(path: Path) -> Predictions:
    """Read a run's ``predictions.csv`` (`PREDICTION_COLUMNS`)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return Predictions(
        index=np.array([int(r["index"]) for r in rows], np.int64),
        file=np.array([r["file"] for r in rows]),
        scan=np.array([int(r["scan"]) for r in rows], np.int64),
        true_um=np.array([float(r["true_um"]) for r in rows]),
        predicted_um=np.array([float(r["predicted_um"]) for r in rows]),
    )


def train_one(spec: RunSpec, cfg: ReproduceConfig, data: Path, folder: Path) -> None:
    """Train (or resume) one run and write its test predictions (nothing when it is done).

    A folder holding a run made with other settings (`run_state` ``"stale"``)
    is emptied first, so a result is never reused for a config it was not
    made with. Without ``cfg.keep_checkpoints`` the resume state
    (``last.safetensors``) is deleted once the run has finished.
    """
    tcfg = train_config(spec, cfg, data, folder)
    state = run_state(folder, tcfg)
    if state == "done":
        return
    if state == "stale":
        shutil.rmtree(folder)
    train(tcfg)
    # the bound is computed once per robot for the report (`experiments.bound`), not per run
    result = evaluate(folder, out_dir=folder / "eval", device=tcfg.device, bound=False)
    _, data_path, split = _finished_record(folder)
    index = read_dataset(data_path)
    test = np.asarray(split.test, np.int64)
    rows = (
        [int(i), index.frame_name(int(i)), int(index.scan[i]), float(t), float(p)]
        for i, t, p in zip(test, result.true, result.predicted, strict=True)
    )
    write_csv(folder / RUN_PREDICTIONS, PREDICTION_COLUMNS, rows)
    if not cfg.keep_checkpoints:
        (folder / "last.safetensors").unlink(missing_ok=True)


def pending_runs(
    cfg: ReproduceConfig, specs: Sequence[RunSpec], datasets: Mapping[str, Path], out: Path
) -> list[RunSpec]:
    """The runs of ``specs`` that are not done (`run_state`), in their order."""
    todo = []
    for spec in specs:
        folder = run_dir(out, spec)
        if run_state(folder, train_config(spec, cfg, datasets[spec.robot], folder)) != "done":
            todo.append(spec)
    return todo


def threads_per_run(cfg: ReproduceConfig) -> int:
    """Torch threads for one training run: ``cfg.threads``, else the cores divided by the jobs.

    0 (only with one job and ``threads`` 0): torch's default is left alone.
    """
    if cfg.threads:
        return cfg.threads
    if cfg.jobs == 1:
        return 0
    return max(1, (os.cpu_count() or 1) // cfg.jobs)


def _worker_init(threads: int) -> None:
    """Set a worker process's torch threads (intra-op ``threads``, inter-op 1)."""
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)


def _worker_train(spec: RunSpec, cfg: ReproduceConfig, data: str, folder: str) -> str:
    """Train one run in a worker process (no progress bars there); return its name."""
    train_one(spec, dataclasses.replace(cfg, progress=False), Path(data), Path(folder))
    return spec.name


#: One run to train: its spec, its dataset and its folder.
_Job = tuple[RunSpec, Path, Path]


def train_all(
    cfg: ReproduceConfig, todo: Sequence[RunSpec], datasets: Mapping[str, Path], out: Path
) -> None:
    """Train the runs of ``todo`` (`train_one`), one after another or in ``cfg.jobs`` processes.

    Worker processes are spawned (a forked child inherits torch's thread
    pools half set up), each with `threads_per_run` torch threads; the
    serial path sets them in this process for its runs and restores them.
    """
    threads = threads_per_run(cfg)
    jobs = [(spec, datasets[spec.robot], run_dir(out, spec)) for spec in todo]
    bar = tqdm(total=len(todo), desc="reproduce", unit="run", disable=not cfg.progress)
    try:
        if cfg.jobs == 1 or len(jobs) <= 1:
            _train_serial(cfg, jobs, threads, bar)
        else:
            _train_pool(cfg, jobs, max(1, threads), bar)
    finally:
        bar.close()


def _train_serial(cfg: ReproduceConfig, jobs: Sequence[_Job], threads: int, bar: tqdm) -> None:
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        for spec, data, folder in jobs:
            bar.set_postfix_str(f"{spec.robot}/{spec.name}")
            train_one(spec, cfg, data, folder)
            bar.update()
    finally:
        torch.set_num_threads(before)


def _train_pool(cfg: ReproduceConfig, jobs: Sequence[_Job], threads: int, bar: tqdm) -> None:
    pool = ProcessPoolExecutor(
        max_workers=min(cfg.jobs, len(jobs)),
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_worker_init,
        initargs=(threads,),
    )
    pending: set[Future[str]] = set()
    try:
        for spec, data, folder in jobs:
            pending.add(pool.submit(_worker_train, spec, cfg, str(data), str(folder)))
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                bar.set_postfix_str(fut.result())
                bar.update()
    except BaseException:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def run_record(spec: RunSpec, folder: Path, studies: frozenset[str]) -> RunRecord:
    """Read a finished run back: its ``run.json``, its predictions and their scores."""
    record, _, _ = _finished_record(folder)
    pred = read_predictions(folder / RUN_PREDICTIONS)
    metrics = regression_metrics(pred.predicted_um, pred.true_um)
    return RunRecord(
        robot=spec.robot,
        method=spec.method,
        grid=spec.grid if spec.uses_grid else "",
        split=spec.split,
        fraction=spec.fraction,
        seed=spec.seed,
        n_train=record.n_train,
        n_val=record.n_val,
        n_test=record.n_test,
        mse=metrics["mse"],
        r2=metrics["r2"],
        rmse=metrics["rmse"],
        mae=metrics["mae"],
        bias=metrics["bias"],
        best_epoch=record.metrics.best_epoch,
        train_seconds=record.train_seconds,
        weights=str(record.config.get("weights", "none")),
        studies=" ".join(sorted(studies)),
        run=spec.name,
        predictions=pred,
    )


def _finished_record(folder: Path) -> tuple[TrainRecord, str, Split]:
    """The `microdepth.train.TrainRecord` of a finished run in ``folder``, its data and split.

    Raises
    ------
    TrainRecordError
        No ``run.json`` there, an unreadable one, or one without the dataset or its split.
    """
    record = TrainRecord.read(folder)
    if record is None or record.data is None or record.split is None:
        raise TrainRecordError(f"{folder}: no finished run record (run.json with data and split)")
    return record, record.data, record.split


def write_runs(path: Path, records: Sequence[RunRecord]) -> Path:
    """``runs.csv``: one row per run (`RUN_COLUMNS`)."""
    return write_csv(path, RUN_COLUMNS, ([getattr(r, c) for c in RUN_COLUMNS] for r in records))


def write_predictions(path: Path, records: Sequence[RunRecord]) -> Path:
    """``predictions.csv``: every test prediction of every run (`ALL_PREDICTION_COLUMNS`)."""
    rows = (
        [r.robot, r.run, r.method, r.grid, r.split, r.fraction, r.seed,
         int(i), str(f), int(s), float(t), float(p)]
        for r in records
        for i, f, s, t, p in zip(
            r.predictions.index,
            r.predictions.file,
            r.predictions.scan,
            r.predictions.true_um,
            r.predictions.predicted_um,
            strict=True,
        )
    )  # fmt: skip
    return write_csv(path, ALL_PREDICTION_COLUMNS, rows)
