"""The robots' datasets: the user's recordings, or simulated robots made once and kept."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from microdepth._errors import InputError
from microdepth.data import FrameDataset
from microdepth.experiments.config import ReproduceConfig
from microdepth.io import DatasetIndex, atomic_write_text
from microdepth.simulate import simulate_dataset

__all__ = ["prepared_frames", "robot_datasets"]

#: Written beside a simulated dataset: the settings it was made with.
STAMP = "reproduce-dataset.json"


def robot_datasets(cfg: ReproduceConfig, out: Path) -> dict[str, Path]:
    """Robot label -> dataset path, in table order (robot 1 first).

    With ``cfg.data``, the user's datasets, labelled by their folder or file
    name (``-2``, ``-3`` ... for repeated names). Otherwise each robot of
    ``cfg.robots`` is simulated into ``<out>/data/<robot>`` unless a dataset
    made there with the same settings exists; replacing a dataset deletes
    the runs trained on it (``<out>/runs/<robot>``), which are no longer valid.

    Raises
    ------
    InputError
        A dataset path that does not exist.
    """
    if cfg.data:
        return _recordings(cfg.data)
    sim = cfg.simulation
    paths = {}
    for i, robot in enumerate(cfg.robots):
        target = out / "data" / robot
        wanted = {
            "n": sim.frames_per_robot,
            "frames_per_scan": sim.frames_per_scan,
            "size": sim.size,
            "z_range": list(sim.z_range),
            "seed": sim.seed + i,
        }
        stamp = target / STAMP
        made = (target / "simulation.json").is_file() and stamp.is_file()
        if not (made and json.loads(stamp.read_text()) == wanted):
            stale = out / "runs" / robot
            if stale.is_dir():
                shutil.rmtree(stale)
            simulate_dataset(
                target,
                robot=robot,
                n=sim.frames_per_robot,
                frames_per_scan=sim.frames_per_scan,
                size=sim.size,
                z_range=sim.z_range,
                seed=sim.seed + i,
                overwrite=True,
                progress=cfg.progress,
            )
            atomic_write_text(stamp, json.dumps(wanted) + "\n")
        paths[robot] = target
    return paths


def _recordings(data: tuple[str, ...]) -> dict[str, Path]:
    found: dict[str, Path] = {}
    for p in data:
        path = Path(p)
        if not path.exists():
            raise InputError(f"{path}: no such dataset (a folder, CSV manifest or TIFF stack)")
        label = path.stem if path.is_file() else path.name
        base, k = label, 2
        while label in found:
            label, k = f"{base}-{k}", k + 1
        found[label] = path
    return found


def prepared_frames(
    index: DatasetIndex, image_size: int, picks: np.ndarray | None = None
) -> torch.Tensor:
    """Frames of a dataset as the models see them: (N, 1, S, S) float32 in [0, 1].

    ``picks``: frame indices (default all, in order); each goes through the
    preprocessing chain (`microdepth.data.FrameDataset`) to ``image_size``.
    """
    ds = FrameDataset(index, picks, image_size=image_size)
    return torch.from_numpy(np.stack([ds.frame(k) for k in range(len(ds))]))[:, None]
