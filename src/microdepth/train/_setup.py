"""The set-up of a training run: processes and devices, the run to resume, the data.

`init_distributed` and `run_device` place the process; `saved_run` reads the
last finished epoch of the run in the folder (refusing one of other settings)
and `replace_earlier_run` clears a run that is not resumed; `setup_data`
reads the dataset, splits it and checks there is something to train on
(`RunData`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.data import (
    MIN_BLOCK_FRAMES,
    BlockedSplitError,
    FrameDataset,
    Preprocessing,
    Split,
    dataset_fingerprint,
    frame_dataset,
    split_indices,
    training_subset,
)
from microdepth.io import DatasetIndex, read_dataset, to_gray
from microdepth.physics.quality import assess_frame
from microdepth.train._config import TrainConfig
from microdepth.train._record import RUN_FILE, changed_settings, other_settings_error, reusable

#: A run's last finished epoch: its tensors and metadata (`saved_run`).
Saved = tuple[dict[str, torch.Tensor], ckpt.CheckpointMeta]


# ----------------------------------------------------------------------------
# processes and devices
# ----------------------------------------------------------------------------
@dataclass
class Dist:
    """This process's place in a distributed run (one process: rank 0 of 1)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def init_distributed(device_kind: str) -> Dist:
    """Join the process group torchrun describes (``WORLD_SIZE``), if any."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    owns = False
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
        owns = True
    return Dist(
        rank=torch.distributed.get_rank(),
        world=torch.distributed.get_world_size(),
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        owns_group=owns,
    )


def run_device(kind: str, dist: Dist) -> torch.device:
    """The device this process trains on (``kind``: ``"auto"``, ``"cpu"`` or ``"cuda"``)."""
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        torch.cuda.set_device(dist.local_rank)
        return torch.device("cuda", dist.local_rank)
    return torch.device("cpu")


# ----------------------------------------------------------------------------
# resume
# ----------------------------------------------------------------------------
def saved_run(cfg: TrainConfig) -> Saved | None:
    """The last finished epoch of the run in ``cfg.out`` to resume, or None to start anew.

    Read before anything is written, so a refused resume changes nothing.

    Raises
    ------
    ConfigError
        The run there was started with settings of another identity
        (`TrainConfig.identity`).
    """
    last = Path(cfg.out) / ckpt.LAST_FILE
    if not cfg.resume or not last.is_file():
        return None
    tensors, saved = ckpt.read_checkpoint(last)
    if saved.resume is None or saved.epoch is None:
        raise ckpt.CheckpointError(last, "holds no training state to resume from")
    # run.json says which run this is; a folder without one, the checkpoint's own config
    if reusable(cfg.out, cfg) is None:
        changes = changed_settings(saved.config or {}, cfg)
        if changes:
            raise other_settings_error(last, cfg.out, changes)
    return tensors, saved


def replace_earlier_run(run_dir: Path, dist: Dist, *, resume: bool) -> None:
    """Remove an earlier run's files from ``run_dir`` when ``resume`` is off, and say so."""
    files = [run_dir / name for name in (ckpt.LAST_FILE, ckpt.MODEL_FILE, RUN_FILE)]
    found = [p for p in files if p.is_file()]
    if resume or not found:
        return
    if dist.main:
        print(
            f"starting a new run in {run_dir} (resume off): the earlier run's "
            f"{', '.join(p.name for p in found)} are replaced",
            file=sys.stderr,
        )
        for p in found:
            p.unlink()
    dist.barrier()


# ----------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------
def _indices(values: Any) -> list[int]:
    return [int(i) for i in np.asarray(values).ravel()]


@dataclass
class RunData:
    """The data set-up stage: the dataset, its split and how its frames are prepared."""

    path: Path
    index: DatasetIndex
    split: Split
    train_idx: list[int]
    val_idx: list[int]
    test_idx: list[int]
    preprocessing: Preprocessing
    #: `microdepth.data.dataset_fingerprint` of ``index``.
    fingerprint: str = ""
    _datasets: dict[tuple[int, ...], FrameDataset] = field(default_factory=dict, repr=False)

    @property
    def train_depths(self) -> np.ndarray:
        """(N_train,) float64 depths of the training frames, um."""
        return np.asarray(self.index.depth_um, np.float64)[self.train_idx]

    def dataset(self, indices: Sequence[int]) -> FrameDataset:
        """The dataset of ``indices``, prepared as the checkpoint will say; one per set of
        frames, so each frame is prepared once (the datasets cache)."""
        key = tuple(indices)
        if key not in self._datasets:
            self._datasets[key] = frame_dataset(self.index, indices, self.preprocessing)
        return self._datasets[key]

    def held_out(self) -> tuple[list[int], str]:
        """The frames the sigma is calibrated on: the validation split, else the training one."""
        return (self.val_idx, "val") if self.val_idx else (self.train_idx, "train")


def setup_data(
    path: Path,
    preprocessing: Preprocessing,
    *,
    z_step_um: float | None,
    split: str,
    fractions: tuple[float, float, float],
    fraction: float,
    seed: int,
    batch_size: int,
) -> RunData:
    """Read the dataset at ``path``, split it and check there is a batch of labels that vary.

    ``split`` (``"random"`` or ``"blocked"``), ``fractions`` (train, val,
    test), ``fraction`` (share of the training split used) and ``seed`` as
    in `microdepth.train.TrainConfig`; ``batch_size`` is the global batch.

    Raises
    ------
    InputError
        Fewer training frames than one batch, or training labels that are
        all the same depth (a model would learn one constant).
    ConfigError
        A blocked split that this dataset cannot make (too few blocks).
    """
    index = read_dataset(path, z_step_um=z_step_um)
    try:
        parts = split_indices(index, method=split, fractions=fractions, seed=seed)
    except BlockedSplitError as exc:
        raise ConfigError(
            f"{path}: {exc.problem} (whole z-scans, or depth bands of at least "
            f"{MIN_BLOCK_FRAMES} frames in one scan); use --split random, or a dataset with "
            "more z-scans or frames"
        ) from None
    train_idx = _indices(training_subset(parts, fraction, seed=seed))
    if len(train_idx) < batch_size:
        raise InputError(
            f"{path}: {len(train_idx)} training frame(s) after the split "
            f"(of {len(index.depth_um)} in all), fewer than one batch of {batch_size}; "
            "add frames or lower --batch-size"
        )
    depths = np.asarray(index.depth_um, np.float64)[train_idx]
    spread = float(depths.max() - depths.min())
    if not spread > 1e-9 * max(1.0, float(np.abs(depths).max())):
        raise InputError(
            f"{labels_file(index)}: the {len(train_idx)} training labels have no spread "
            f"(all {depths[0]:g} um, range {spread:g} um); a depth model needs frames at "
            "several depths"
        )
    return RunData(
        path, index, parts, train_idx, _indices(parts.val), _indices(parts.test), preprocessing,
        dataset_fingerprint(index),
    )  # fmt: skip


def labels_file(index: DatasetIndex) -> Path:
    """The file the labels of ``index`` were read from (the folder's ``.txt`` when one)."""
    if index.source.is_dir():
        texts = sorted(index.source.glob("*.txt"))
        if len(texts) == 1:
            return texts[0]
    return index.source


def robot_span_px(index: Any, indices: Sequence[int], *, max_frames: int = 200) -> float | None:
    """The most room one robot takes in a dataset's raw frames, frame pixels.

    The 99th percentile of `microdepth.physics.quality.FrameQuality.span_px` over up
    to ``max_frames`` frames spread evenly over ``indices``, plus 10 %. The
    checkpoint keeps it so that a robot seen as separate spots at some depth
    is not refused as ``multiple`` (`microdepth.physics.quality.assess_frame`).
    None when no frame shows a robot.
    """
    idx = np.asarray(indices, np.int64)
    if idx.size > max_frames:
        idx = idx[np.linspace(0, idx.size - 1, max_frames).round().astype(np.int64)]
    spans = []
    for i in idx:
        span = assess_frame(to_gray(index.load(int(i)))).span_px
        if span is not None:
            spans.append(span)
    if not spans:
        return None
    return float(1.1 * np.percentile(spans, 99))
