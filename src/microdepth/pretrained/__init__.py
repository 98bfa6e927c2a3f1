"""The shipped simulator-pretrained start: one generalist depth network.

``generalist.safetensors`` is a microdepth checkpoint (`microdepth._checkpoint`:
safetensors tensors plus the typed `CheckpointMeta`, no optimizer) of the
CPU default model, trained on the project's own simulator across procedural
and named robots, poses, objectives, condensers, LED spectra, aberrations,
cameras and JPEG (`microdepth simulate --robot random --ranges wide`). Its
training data, budget and accuracy with no fine-tuning are written in
``docs/pretrained.md``; ``make pretrained`` rebuilds it.

``microdepth train --weights pretrained`` and ``microdepth calibrate`` start
from it. Loading reads this file only, never the network.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from microdepth._errors import ConfigError

__all__ = ["GENERALIST_FILE", "PRETRAINED", "package_folder", "pretrained_path"]

#: The ``--weights`` value that names the shipped start.
PRETRAINED = "pretrained"
#: File name of the generalist inside this package.
GENERALIST_FILE = "generalist.safetensors"


def package_folder() -> Path:
    """The folder the generalist is installed in (``make pretrained`` writes it there)."""
    return Path(str(resources.files(__name__)))


def pretrained_path() -> Path:
    """Path of the shipped generalist checkpoint.

    Raises
    ------
    ConfigError
        When the file is not installed (a source tree where ``make
        pretrained`` has not been run), naming the path and the fix.
    """
    path = package_folder() / GENERALIST_FILE
    if not path.is_file():
        raise ConfigError(
            f"{path}: the pretrained start is not installed; build it with `make pretrained`"
        )
    return path
