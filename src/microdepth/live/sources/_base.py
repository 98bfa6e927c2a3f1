"""The frame type and the base class of every source."""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from microdepth._errors import ConfigError


@dataclass(frozen=True)
class Frame:
    """One frame of a source.

    Attributes
    ----------
    index : int
        Position in the source, from 0.
    time_s : float
        Acquisition time in seconds from the source's first frame (or its
        start); non-decreasing for the file sources.
    image : (H, W) or (H, W, C) ndarray
        The frame as stored (native dtype; video frames are (H, W) uint8 gray).
    name : str
        Where it came from: ``file.png``, ``stack.tif[3]``, ``video.avi#12``.
    problem : str
        Why the frame could not be read (``image`` is then (0, 0)); "" if good.
    stage_um : float
        Z stage position at the exposure, um, where the source knows it (NaN).
    """

    index: int
    time_s: float
    image: np.ndarray
    name: str
    problem: str = ""
    stage_um: float = math.nan


class FrameSource(ABC):
    """Base class: iterate for `Frame` items; use as a context manager to release it."""

    @abstractmethod
    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None:  # noqa: B027 - most sources hold nothing to release
        """Release files or devices (iteration stops). Safe to call twice."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _positive(name: str, value: float | None, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    v = float(value) if value is not None else math.nan
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a positive number of seconds, got {value!r}")
    return v
