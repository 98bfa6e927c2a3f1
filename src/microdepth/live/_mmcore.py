"""Micro-Manager's cores: the optional packages, a new core, pycromanager's ``Core``
under ``CMMCorePlus``'s names.

`microdepth.live.sources` reads frames from either core through one loop
(`microdepth.live.sources.MMCoreSource`); `microdepth.live.microscope` loads its
simulated devices into a `new_core`.
"""

from __future__ import annotations

import importlib
import logging
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from microdepth._errors import ConfigError, InputError

__all__ = [
    "PycromanagerCore",
    "metadata_number",
    "new_core",
    "optional_import",
    "pycromanager_core",
]


def optional_import(module: str, purpose: str, install: str) -> Any:
    """Import an optional package, or raise a one-line `ConfigError`: what needs it
    (``purpose``) and how to install it (``install``)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConfigError(
            f"{purpose} needs the optional package {module}, which is not installed: {install}"
        ) from None


def new_core(*, python_devices: bool = False) -> Any:
    """A new ``CMMCorePlus`` (``UniMMCore`` with ``python_devices``, which also loads
    devices written in Python), without pymmcore-plus's error line that no
    Micro-Manager installation was found: Python devices need none."""
    module = "pymmcore_plus.experimental.unicore" if python_devices else "pymmcore_plus"
    mm = optional_import(
        module, "Micro-Manager's core (mmcore:)", "pip install 'microdepth[mmcore]'"
    )
    log = logging.getLogger("pymmcore-plus")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        return mm.UniMMCore() if python_devices else mm.CMMCorePlus()
    finally:
        log.setLevel(level)


def metadata_number(tags: Mapping[str, Any], key: str | None) -> float | None:
    """The number an image metadata tag holds; None when missing or not a finite number."""
    if not key or key not in tags:
        return None
    try:
        value = float(tags[key])
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def pycromanager_core(port: int | None) -> Any:
    """pycromanager's ``Core`` on ``port`` (its default when None)."""
    pycromanager = optional_import(
        "pycromanager",
        "Micro-Manager input (mm:)",
        "pip install pycromanager; then start Micro-Manager with its server enabled "
        "(Tools > Options > Run server on port 4827)",
    )
    try:
        return pycromanager.Core() if port is None else pycromanager.Core(port=port)
    except Exception as exc:  # the bridge raises its own types on a refused connection
        where = f"port {port}" if port is not None else "the default port"
        raise InputError(
            f"mm: cannot reach Micro-Manager on {where} ({exc}); is it running with the "
            "server enabled?"
        ) from None


class PycromanagerCore:
    """pycromanager's ``Core`` under the ``CMMCorePlus`` names `MMCoreSource` calls."""

    def __init__(self, core: Any) -> None:
        self._core = core

    def __getattr__(self, name: str) -> Any:  # isSequenceRunning -> is_sequence_running
        return getattr(self._core, re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower())

    def popNextImageAndMD(self) -> tuple[np.ndarray, dict[str, Any]]:
        tagged = self._core.pop_next_tagged_image()
        tags = dict(tagged.tags)
        shape = (int(tags["Height"]), int(tags["Width"]))
        return np.reshape(np.asarray(tagged.pix), shape), tags
