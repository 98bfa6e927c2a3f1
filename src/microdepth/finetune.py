"""Fitting a depth model to a lab's own z-stacks: what ``microdepth calibrate`` runs.

A lab with a new robot or microscope steps the stage through focus and
records one or a few z-stacks. `calibrate` checks each stack
(`check_stack`: enough frames, z monotonic, more than one depth, a robot in
view), lists their frames in one CSV manifest (``<out>/stacks.csv``, one
scan id per stack), fine-tunes a start on them (by default the shipped
simulator-pretrained generalist, `microdepth.pretrained`) within a short
budget, and evaluates the result on frames it did not train on: whole
stacks when there are several, else a fifth of the one stack's frames (the
same pose, so an optimistic figure). The evaluation gives the RMSE per
depth band beside the Cramer-Rao bound of the nearest simulated set-up
(`microdepth.evaluate.evaluate`). The run folder is an ordinary training
run, so ``predict``, ``watch``, ``lock`` and napari take it.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth.evaluate import EvalResult, evaluate
from microdepth.io import DatasetIndex, read_dataset
from microdepth.physics.quality import assess_frame
from microdepth.pretrained import PRETRAINED
from microdepth.reference import StackError
from microdepth.train import TrainConfig, train

__all__ = [
    "DEFAULT_MINUTES",
    "MANIFEST",
    "MIN_ROBOT_SHARE",
    "MIN_STACK_FRAMES",
    "CalibrateConfig",
    "Calibration",
    "Stack",
    "StackRefused",
    "calibrate",
    "check_stack",
    "held_out_split",
    "read_stacks",
]

#: Fewest frames a stack may hold.
MIN_STACK_FRAMES = 11
#: Least share of a stack's checked frames that must show a robot.
MIN_ROBOT_SHARE = 0.5
#: Frames of a stack checked for a robot, spread evenly over it.
ROBOT_CHECKS = 9
#: Default budget of the fine-tune, minutes.
DEFAULT_MINUTES = 3.0
#: The manifest of the stacks' frames in the run folder.
MANIFEST = "stacks.csv"


#: A z-stack that calibration cannot use, with the stack named and the reason (the
#: error of a z-stack refused as a reference, `microdepth.reference.StackError`).
StackRefused = StackError


@dataclass(frozen=True)
class Stack:
    """One z-stack: a pose of the robot recorded at several depths.

    Attributes
    ----------
    source : str
        The file or folder (and scan) it came from, for messages.
    index : DatasetIndex
        The dataset it was read from.
    rows : (K,) int ndarray
        Its frames in ``index``, in recording order.
    """

    source: str
    index: DatasetIndex
    rows: np.ndarray

    @property
    def depth_um(self) -> np.ndarray:
        """(K,) float64 depths, um, in recording order."""
        return np.asarray(self.index.depth_um, np.float64)[self.rows]


def read_stacks(
    paths: list[str | os.PathLike[str]], *, z_step_um: float | None = None
) -> list[Stack]:
    """Read z-stacks: TIFF stacks (z from metadata or ``z_step_um``) or OTMR folders.

    A folder or manifest holding several scans gives one stack per scan.
    Every stack is checked (`check_stack`) before any training.

    Raises
    ------
    StackRefused
        The first stack that cannot be used, with the reason.
    """
    if not paths:
        raise ConfigError("calibrate needs at least one z-stack")
    stacks = []
    for path in paths:
        index = read_dataset(path, z_step_um=z_step_um)
        scans = np.asarray(index.scan, np.int64)
        ids = np.unique(scans)
        for s in ids:
            name = str(path) if ids.size == 1 else f"{path} (scan {int(s)})"
            stacks.append(check_stack(Stack(name, index, np.flatnonzero(scans == s))))
    return stacks


def check_stack(stack: Stack) -> Stack:
    """``stack`` when calibration can use it; else `StackRefused` with the reason.

    Refused: fewer than `MIN_STACK_FRAMES` frames, a depth that is not a
    finite number, one depth only, z that turns back (not monotonic; equal
    neighbours are allowed), and fewer than `MIN_ROBOT_SHARE` of
    `ROBOT_CHECKS` frames spread over the stack showing a robot
    (`microdepth.physics.quality.assess_frame`).
    """
    z = stack.depth_um
    if z.size < MIN_STACK_FRAMES:
        raise StackRefused(
            stack.source, f"too few frames: {z.size}; a stack needs at least {MIN_STACK_FRAMES}"
        )
    if not np.all(np.isfinite(z)):
        raise StackRefused(
            stack.source, f"frame {int(np.flatnonzero(~np.isfinite(z))[0])} has no depth"
        )
    if float(z.max() - z.min()) <= 0.0:
        raise StackRefused(
            stack.source, f"one depth only ({z[0]:g} um); step the stage through focus"
        )
    d = np.diff(z)
    if np.any(d > 0) and np.any(d < 0):
        first = np.sign(d[np.flatnonzero(d)[0]])
        k = int(np.flatnonzero(np.sign(d) == -first)[0])
        raise StackRefused(
            stack.source,
            f"z is not monotonic: it turns back at frame {k + 1} ({z[k]:g} -> {z[k + 1]:g} um)",
        )
    picks = np.unique(np.linspace(0, z.size - 1, ROBOT_CHECKS).round().astype(int))
    seen = sum(
        assess_frame(stack.index.load(int(stack.rows[k]))).status != "no_robot" for k in picks
    )
    if seen < MIN_ROBOT_SHARE * picks.size:
        raise StackRefused(
            stack.source,
            f"no robot in view: {picks.size - seen} of {picks.size} frames checked show none",
        )
    return stack


def write_manifest(stacks: list[Stack], path: Path) -> Path:
    """The stacks' frames as one CSV manifest (``path, depth_um, scan, page``), stack k scan k."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["path", "depth_um", "scan", "page"])
        for k, stack in enumerate(stacks):
            for row in stack.rows:
                page = int(stack.index.page[row])
                file = Path(stack.index.paths[row]).resolve()
                cell = str(page) if page >= 0 else ""  # -1: a single-image file
                out.writerow([str(file), repr(float(stack.index.depth_um[row])), k, cell])
    os.replace(tmp, path)
    return path


def held_out_split(
    n_stacks: int, held_out: int | None = None
) -> tuple[str, tuple[float, float, float]]:
    """The split of `calibrate`: ``(method, (train, val, test) fractions)``.

    Several stacks: whole stacks held out as the test split (``held_out``,
    default a quarter, at least one), blocked by scan. One stack: a random
    fifth of its frames. No validation split: the budget is fixed and the
    last epoch's averaged weights are kept.
    """
    if n_stacks == 1:
        if held_out not in (None, 0):
            raise ConfigError("--held-out needs at least two stacks: one stack is split by frames")
        return "random", (0.8, 0.0, 0.2)
    k = max(1, round(n_stacks / 4)) if held_out is None else held_out
    if not 1 <= k < n_stacks:
        raise ConfigError(f"--held-out must be 1 .. {n_stacks - 1} of {n_stacks} stacks, got {k}")
    return "blocked", ((n_stacks - k) / n_stacks, 0.0, k / n_stacks)


@dataclass(frozen=True)
class CalibrateConfig:
    """Settings of `calibrate`.

    Attributes
    ----------
    stacks : tuple of str
        TIFF z-stacks or OTMR folders (`read_stacks`).
    out : str
        Run folder (a training run: ``model.safetensors``, ``run.json``,
        ``stacks.csv``, ``eval/``).
    z_step_um : float or None
        Step of TIFF stacks whose metadata gives none.
    start : str
        ``"pretrained"`` (the shipped generalist), ``"none"`` (random
        weights) or a checkpoint file.
    minutes, epochs
        Budget: wall-clock minutes of training, or a number of epochs.
    held_out : int or None
        Stacks held out for the evaluation (`held_out_split`).
    seed, threads, device, progress, bound
        As in `microdepth.train.TrainConfig`; ``bound``: compare the
        held-out RMSE with the Cramer-Rao bound.
    """

    stacks: tuple[str, ...]
    out: str = "runs/calibrate"
    z_step_um: float | None = None
    start: str = PRETRAINED
    minutes: float | None = DEFAULT_MINUTES
    epochs: int | None = None
    held_out: int | None = None
    seed: int = 0
    threads: int | None = None
    device: str = "auto"
    progress: bool = True
    bound: bool = True


@dataclass(frozen=True)
class Calibration:
    """What `calibrate` made: the run folder, its stacks and the held-out evaluation."""

    run: Path
    stacks: tuple[str, ...]
    held_out: tuple[str, ...]
    same_pose: bool
    evaluation: EvalResult


def _train_config(cfg: CalibrateConfig, manifest: Path, n_stacks: int) -> TrainConfig:
    """The `TrainConfig` of the fine-tune."""
    method, fractions = held_out_split(n_stacks, cfg.held_out)
    budget = {"epochs": cfg.epochs} if cfg.epochs is not None else {"time_limit_min": cfg.minutes}
    if cfg.epochs is None and not (
        cfg.minutes is not None and math.isfinite(cfg.minutes) and cfg.minutes > 0
    ):
        raise ConfigError(f"minutes must be a positive number, got {cfg.minutes!r}")
    return TrainConfig(
        out=cfg.out, data=str(manifest), weights=cfg.start, split=method, fractions=fractions,
        seed=cfg.seed, threads=cfg.threads, device=cfg.device, progress=cfg.progress,
        resume=False, **budget,
    )  # fmt: skip


def calibrate(cfg: CalibrateConfig) -> Calibration:
    """Check the stacks, fine-tune the start on them and evaluate it on held-out frames.

    Returns
    -------
    Calibration
        ``evaluation`` is `microdepth.evaluate.evaluate` of the run on its
        test split (the held-out stacks), bound included unless ``bound``
        is off.

    Raises
    ------
    StackRefused
        A stack it cannot use (before anything is written).
    ConfigError
        A bad setting.
    """
    stacks = read_stacks(list(cfg.stacks), z_step_um=cfg.z_step_um)
    manifest = write_manifest(stacks, Path(cfg.out) / MANIFEST)
    result = train(_train_config(cfg, manifest, len(stacks)))
    ev = evaluate(result.run_dir, bound=cfg.bound, progress=cfg.progress)
    split = ckpt.read_checkpoint(result.checkpoint)[1].split
    test = np.zeros(0, np.int64) if split is None else split.test
    stack_of_row = np.concatenate([np.full(s.rows.size, k) for k, s in enumerate(stacks)])
    return Calibration(
        run=Path(result.run_dir),
        stacks=tuple(s.source for s in stacks),
        held_out=tuple(stacks[k].source for k in np.unique(stack_of_row[test])),
        same_pose=len(stacks) == 1,
        evaluation=ev,
    )
