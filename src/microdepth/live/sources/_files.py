"""Recorded sources: a video, a (growing) TIFF stack, one image."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tifffile

from microdepth._errors import FrameError, InputError
from microdepth.io import read_image
from microdepth.live.sources._base import Frame, FrameSource, _positive

#: File suffixes opened as video (through OpenCV's FFmpeg backend).
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")
#: Seconds per unit of the time units TIFF metadata uses.
_TIME_UNITS = {"ms": 1e-3, "msec": 1e-3, "us": 1e-6, "µs": 1e-6, "min": 60.0, "h": 3600.0}


# --------------------------------------------------------------------------- video


class VideoSource(FrameSource):
    """Frames of a video file, converted to (H, W) uint8 gray.

    Parameters
    ----------
    path : path-like
    fps : float, optional
        Frame rate for the timestamps when the container's own times are
        missing (default: the container's frame rate, else 1 frame/s).
    """

    def __init__(self, path: str | os.PathLike[str], *, fps: float | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such video file")
        self._fps = _positive("fps", fps, allow_none=True)
        self._capture: Any = cv2.VideoCapture(str(self.path))
        if not self._capture.isOpened():
            self._capture.release()
            raise InputError(
                f"{self.path}: OpenCV cannot open this video (unknown codec or damaged file)"
            )
        container_fps = float(self._capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = self._fps or (container_fps if container_fps > 0 else 1.0)

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        last_t = -math.inf
        while self._capture is not None and self._capture.isOpened():
            ok, image = self._capture.read()
            if not ok or image is None:
                break
            pos_ms = float(self._capture.get(cv2.CAP_PROP_POS_MSEC) or 0.0)
            # The container's time of the frame just read; a backend without
            # one reports 0, and then the frame rate gives the time.
            if self._fps is not None or (pos_ms <= 0.0 and index > 0):
                t = index / self.fps
            else:
                t = pos_ms / 1e3
            t = max(t, last_t)
            last_t = t
            if image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            yield Frame(index, t, image, f"{self.path.name}#{index}")
            index += 1

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


# --------------------------------------------------------------------------- TIFF stack


def _tiff_interval(tif: Any) -> float | None:
    """Frame interval in seconds from ImageJ (``finterval``) or OME (``TimeIncrement``)."""
    meta = getattr(tif, "imagej_metadata", None) or {}
    if meta.get("finterval"):
        value = float(meta["finterval"])
        unit = str(meta.get("tunit", "s")).lower()
        return value * _TIME_UNITS.get(unit, 1.0) if value > 0 else None
    ome = getattr(tif, "ome_metadata", None)
    if ome:
        step = re.search(r'TimeIncrement="([0-9.eE+-]+)"', ome)
        unit_match = re.search(r'TimeIncrementUnit="([^"]+)"', ome)
        unit = unit_match.group(1).lower() if unit_match else "s"
        if step and float(step.group(1)) > 0:
            return float(step.group(1)) * _TIME_UNITS.get(unit, 1.0)
    return None


class TiffStackSource(FrameSource):
    """Pages of a (multi-page) TIFF, read one at a time.

    Parameters
    ----------
    path : path-like
    interval_s : float, optional
        Time between pages; default from ImageJ/OME metadata, else 1 s.
    """

    def __init__(self, path: str | os.PathLike[str], *, interval_s: float | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such TIFF file")
        try:
            self._tif: Any = tifffile.TiffFile(self.path)
            n_pages = len(self._tif.pages)
        except Exception as exc:  # tifffile raises many types for damaged files
            raise FrameError(self.path, f"unreadable TIFF ({exc})") from None
        if n_pages == 0:
            self.close()
            raise FrameError(self.path, "TIFF file holds no image")
        self.n_pages = n_pages
        given = _positive("interval_s", interval_s, allow_none=True)
        self.interval_s = given or _tiff_interval(self._tif) or 1.0

    def __len__(self) -> int:
        return self.n_pages

    def __iter__(self) -> Iterator[Frame]:
        for index in range(self.n_pages):
            if self._tif is None:
                return
            try:
                image = np.asarray(self._tif.pages[index].asarray())
            except Exception as exc:
                raise FrameError(f"{self.path}[{index}]", f"unreadable page ({exc})") from None
            yield Frame(index, index * self.interval_s, image, f"{self.path.name}[{index}]")

    def close(self) -> None:
        if getattr(self, "_tif", None) is not None:
            self._tif.close()
            self._tif = None


# --------------------------------------------------------------------------- one image


class SingleImageSource(FrameSource):
    """One image file as a one-frame source (time 0)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such file")

    def __iter__(self) -> Iterator[Frame]:
        yield Frame(0, 0.0, read_image(self.path), self.path.name)
