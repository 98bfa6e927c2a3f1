"""`train`: a config resolved and checked, the process placed, then its `TrainingRun`."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time

import torch
import torch.distributed

from microdepth._threads import set_threads
from microdepth.train._config import TrainConfig
from microdepth.train._record import locked_run_folder
from microdepth.train._regime import Clock
from microdepth.train._run import RunResult, TrainingRun
from microdepth.train._setup import init_distributed


def train(config: TrainConfig, *, clock: Clock = time.perf_counter) -> RunResult:
    """Train a model as ``config`` says; resume the run in ``config.out`` if there is one.

    The recipe's values fill the fields left at None (`TrainConfig.resolved`);
    a CPU run given neither epochs nor a time limit trains for the recipe's
    CPU budget and says so in one line. ``clock`` (seconds) measures a time
    budget (a test passes its own).

    With ``config.ensemble = K > 1``, K members are trained one after the
    other into ``<out>/member<k>`` (each resumable on its own) and written
    as one ensemble checkpoint ``<out>/model.safetensors``.

    The run draws its random numbers from a fork of torch's global RNG
    (`torch.random.fork_rng`) seeded with the run's seeds: the caller's RNG
    state is the same after the call, and the same seed gives the same run.
    ``config.data`` is recorded as an absolute path.

    Returns
    -------
    RunResult
        Paths, best epoch and validation MSE, history and test metrics
        (with sigma calibration and sign errors; see
        `microdepth.metrics.uncertainty_metrics`).

    Raises
    ------
    ConfigError
        Options out of range, or an existing run started with other settings
        (nothing in the run folder is changed then).
    InputError
        A dataset with fewer training frames than one batch, an unreadable
        one, or unreadable weights (no run folder is made for a run that
        cannot start).
    """
    if config.uses_default_budget():
        print(
            f"training for at most {config.resolved().time_limit_min:g} min (CPU default; "
            "--epochs or --time-limit to change)",
            file=sys.stderr,
        )
    cfg = config.resolved()
    cfg.validate()
    for line in config.ignored_options():
        print(line, file=sys.stderr)
    if cfg.threads is not None:
        set_threads(cfg.threads)
    if cfg.data is not None:
        cfg = dataclasses.replace(cfg, data=os.path.abspath(cfg.data))
    want_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    dist = init_distributed("cuda" if want_cuda else "cpu")
    devices = [dist.local_rank] if want_cuda else []
    lock = locked_run_folder(cfg.out) if dist.main else contextlib.nullcontext()
    try:
        with lock, torch.random.fork_rng(devices=devices):
            return TrainingRun.open(cfg, dist, clock).train()
    finally:
        if dist.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
