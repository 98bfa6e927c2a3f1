"""Building the shipped simulator-pretrained start (`microdepth.pretrained`).

`pretrain` renders a domain-randomised set with the project's simulator
(`microdepth.simulate.simulate_dataset` with ``robot="random"`` and
``ranges="wide"``: a new procedural robot, or a named one, for every scan,
over wide optics, aberrations, LED spectra, cameras and JPEG), trains the
CPU default model on it with the ``accurate`` recipe for a wall-clock budget
on one CPU core (the recipe's schedule fits the steps the budget buys), and
publishes the best weights (`publish`) as the package's
``generalist.safetensors``. ``make pretrained`` runs it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from microdepth import _checkpoint as ckpt
from microdepth.pretrained import GENERALIST_FILE
from microdepth.simulate import SIMULATION_RECORD, simulate_dataset
from microdepth.train._config import TrainConfig
from microdepth.train._trainer import train

__all__ = ["PretrainSettings", "pretrain", "publish"]


@dataclass(frozen=True)
class PretrainSettings:
    """What the shipped generalist is trained on, and how long.

    Attributes
    ----------
    n, z_range_um, data_seed
        Frames of the simulated set, their depth range (um) and its seed.
    minutes, seed
        Training budget, wall-clock minutes (`accurate` recipe, CPU default
        model), and seed.
    """

    n: int = 6000
    z_range_um: tuple[float, float] = (-6.0, 6.0)
    data_seed: int = 2026
    minutes: float = 40.0
    seed: int = 0


def _portable(value: object) -> object:
    """A path-like string as its last component (no machine's folders in a shipped file)."""
    return Path(value).name if isinstance(value, str) and os.sep in value else value


def publish(checkpoint: str | os.PathLike[str], dest: str | os.PathLike[str]) -> Path:
    """Copy a trained model checkpoint to ``dest`` without the paths of the machine it was made on.

    The tensors are the model's only; ``data`` and every path in the
    recorded ``config`` keep only their folder's name.
    """
    tensors, meta = ckpt.read_checkpoint(checkpoint)
    model = {k: v for k, v in tensors.items() if k.startswith("model.")}
    config = {k: _portable(v) for k, v in (meta.config or {}).items()}
    clean = meta.replace(data=_portable(meta.data), config=config, resume=None)
    return ckpt.write_checkpoint(dest, model, clean)


def pretrain(
    data_dir: str | os.PathLike[str],
    run_dir: str | os.PathLike[str],
    dest: str | os.PathLike[str],
    *,
    settings: PretrainSettings = PretrainSettings(),
    threads: int | None = None,
    progress: bool = True,
) -> Path:
    """Render the set (unless ``data_dir`` already holds it), train, publish to ``dest``.

    ``dest`` is a ``.safetensors`` file, or a folder that gets
    ``generalist.safetensors``. Returns the written file.
    """
    data = Path(data_dir)
    if not (data / SIMULATION_RECORD).is_file():
        simulate_dataset(
            data, robot="random", ranges="wide", n=settings.n, z_range=settings.z_range_um,
            seed=settings.data_seed, progress=progress,
        )  # fmt: skip
    cfg = TrainConfig(
        out=str(run_dir), data=str(data), time_limit_min=settings.minutes, seed=settings.seed,
        threads=threads, progress=progress, device="cpu",
    )  # fmt: skip
    result = train(cfg)
    target = Path(dest)
    if target.suffix != ".safetensors":
        target = target / GENERALIST_FILE
    return publish(result.checkpoint, target)
