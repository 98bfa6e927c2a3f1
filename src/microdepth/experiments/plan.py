"""The runs a reproduction needs, their folders and training configs, and which may be reused.

Every training run is a `RunSpec` (robot, method, grid, split, data
fraction, seed); each study lists its own
(`microdepth.experiments.study.Study.runs`) and
`microdepth.experiments.studies.plan_runs` keeps each run once: a run two
studies share (the fused model with the adaptive grid on 100 % of robot 1
is in all three) is trained once. `train_config` turns a spec into the
`microdepth.train.TrainConfig` of its run: the recipe with the run's own
fields. `run_state` is the reuse rule: a finished run is reused when it is
the same run (`microdepth.train.reusable`, the rule training resumes by)
with the same number of epochs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from microdepth._errors import ConfigError
from microdepth.experiments.config import ReproduceConfig
from microdepth.models import imagenet_weights_path
from microdepth.train import TrainConfig, TrainRecordError, reusable

__all__ = [
    "RunSpec",
    "RunState",
    "resolve_weights",
    "run_dir",
    "run_state",
    "train_config",
]

#: Predictions of a run on its test frames, written after training.
RUN_PREDICTIONS = "predictions.csv"

RunState = Literal["done", "stale", "todo"]


@dataclass(frozen=True)
class RunSpec:
    """One training run: a method on a robot with a grid, split, data fraction and seed."""

    robot: str
    method: str
    grid: str
    split: str
    fraction: float
    seed: int

    @property
    def uses_grid(self) -> bool:
        """Whether the method has a physics branch (so the grid matters)."""
        return self.method.startswith("physics")

    @property
    def name(self) -> str:
        """Folder name, unique per run: ``<method>[_<grid>]_<split>_f<pct>_s<seed>``."""
        grid = f"_{self.grid.replace(':', '')}" if self.uses_grid else ""
        return f"{self.method}{grid}_{self.split}_f{round(self.fraction * 100):03d}_s{self.seed}"


def run_dir(out: Path, spec: RunSpec) -> Path:
    """The run's folder: ``<out>/runs/<robot>/<spec.name>``."""
    return out / "runs" / spec.robot / spec.name


def resolve_weights(weights: str, method: str) -> str:
    """The initial weights of ``method``'s run when the recipe asks for ``weights``.

    ``"imagenet-if-available"`` becomes ``"imagenet"`` when the backbone's
    ImageNet weights are in the local torch cache, else ``"none"`` (also
    for the small CNN and the physics branch alone, which have none); any
    other value is returned as it is.
    """
    if weights != "imagenet-if-available":
        return weights
    backbone = method[len("physics-") :] if method.startswith("physics-") else method
    if backbone in ("cnn", "only"):
        return "none"
    try:
        return "imagenet" if imagenet_weights_path(backbone).is_file() else "none"
    except ConfigError:
        return "none"


def train_config(spec: RunSpec, cfg: ReproduceConfig, data: Path, folder: Path) -> TrainConfig:
    """The `TrainConfig` of one run: ``cfg.recipe`` with the run's own fields."""
    return dataclasses.replace(
        cfg.recipe,
        out=str(folder),
        data=str(data),
        model=spec.method,
        grid=spec.grid,
        weights=resolve_weights(cfg.recipe.weights, spec.method),
        split=spec.split,
        fraction=spec.fraction,
        seed=spec.seed,
        resume=True,
        progress=cfg.progress,
    )


def run_state(folder: Path, wanted: TrainConfig) -> RunState:
    """Whether the run in ``folder`` can be reused for ``wanted``.

    Returns
    -------
    ``"done"``
        Finished with the same `TrainConfig.identity` and the same epochs,
        and its test predictions written: reuse it.
    ``"stale"``
        Started or finished with another identity or number of epochs: its
        folder must be emptied before training.
    ``"todo"``
        Nothing there yet (or an unreadable ``run.json``), or interrupted with the
        same settings: train it (`microdepth.train.train` resumes it).
    """
    try:
        record = reusable(folder, wanted)
    except TrainRecordError:
        return "todo"
    except ConfigError:
        return "stale"
    if record is None:
        return "todo"
    if record.config.get("epochs") != wanted.epochs:
        return "stale"
    if record.finished and (folder / RUN_PREDICTIONS).is_file():
        return "done"
    return "todo"
