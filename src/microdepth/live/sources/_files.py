"""Recorded sources: a video, a (growing) TIFF stack, one image."""

from __future__ import annotations

import contextlib
import math
import os
import re
import threading
import time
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
        if index == 0 and self._capture is not None:
            raise FrameError(
                self.path, "OpenCV opens this video but decodes no frame from it (empty or damaged)"
            )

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
    """Pages of a (multi-page) TIFF, read one at a time; optionally followed as it grows.

    With ``idle_timeout_s`` 0 the pages there at the start are read. Otherwise
    the file is followed as a camera appends pages to it: the page count is
    polled every ``poll_s`` and the new pages are read, a page once a later
    one exists or the file has been unchanged (size, mtime) for ``settle_s``.
    Following ends once the file has been unchanged for ``idle_timeout_s``
    (by its mtime, or by what the polls saw, whichever is longer), so a
    finished recording ends after its last page; None follows until `stop`.
    A page that cannot be read is yielded as a bad frame (``problem`` set).

    Parameters
    ----------
    path : path-like
    interval_s : float, optional
        Time between pages; default from ImageJ/OME metadata, else 1 s.
    idle_timeout_s : float or None
        0: no following; seconds unchanged before a growing file is done.
    poll_s, settle_s : float
        Time between polls of the file; how long it must stay unchanged
        before its last page is read while it is followed.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        interval_s: float | None = None,
        idle_timeout_s: float | None = 0.0,
        poll_s: float = 0.05,
        settle_s: float = 0.2,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such TIFF file")
        given = _positive("interval_s", interval_s, allow_none=True)
        self.follow = idle_timeout_s != 0.0
        self.idle_timeout_s = (
            _positive("idle_timeout_s", idle_timeout_s, allow_none=True) if self.follow else 0.0
        )
        self.poll_s = float(_positive("poll_s", poll_s) or 0.0)
        self.settle_s = float(settle_s)
        self._stop = threading.Event()
        self._tif: Any = None
        self._state = self._file_state()
        self._open()
        self.interval_s = given or _tiff_interval(self._tif) or 1.0

    def _file_state(self) -> tuple[int, int]:
        st = self.path.stat()
        return st.st_size, st.st_mtime_ns

    def _open(self) -> None:
        """(Re)open the file and count its pages (``n_pages``); the file held before
        is kept when this fails (a page half written)."""
        try:
            tif = tifffile.TiffFile(self.path)
        except Exception as exc:  # tifffile raises many types for damaged files
            raise FrameError(self.path, f"unreadable TIFF ({exc})") from None
        try:
            n_pages = len(tif.pages)
        except Exception as exc:
            tif.close()
            raise FrameError(self.path, f"unreadable TIFF ({exc})") from None
        if n_pages == 0:
            tif.close()
            raise FrameError(self.path, "TIFF file holds no image")
        self.close()
        self._tif, self.n_pages = tif, n_pages

    def __len__(self) -> int:
        return self.n_pages

    def stop(self) -> None:
        """Make the iteration end at its next poll (callable from another thread)."""
        self._stop.set()

    def _page(self, index: int) -> Frame:
        name = f"{self.path.name}[{index}]"
        try:
            image = np.asarray(self._tif.pages[index].asarray())
        except Exception as exc:  # a damaged page: a bad frame, the others go on
            empty = np.zeros((0, 0), np.uint8)
            return Frame(index, index * self.interval_s, empty, name, f"unreadable page ({exc})")
        return Frame(index, index * self.interval_s, image, name)

    def _quiet_s(self, since: float) -> float:
        """Seconds the file has been unchanged: by its mtime or by the polls, the longer."""
        return max(time.time() - self._state[1] / 1e9, time.monotonic() - since)

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        since = time.monotonic()  # when the polls last saw the file change
        opened = self._state  # the file's state when it was last opened
        while self._tif is not None and not self._stop.is_set():
            quiet = self._quiet_s(since)
            idle = self.idle_timeout_s or math.inf
            settled = not self.follow or quiet >= min(self.settle_s, idle)
            while index < (self.n_pages if settled else self.n_pages - 1):
                yield self._page(index)
                index += 1
                if self._tif is None or self._stop.is_set():
                    return
            if not self.follow:
                return
            if index >= self.n_pages and quiet >= idle:
                if opened == self._state:
                    return
                self._open()  # changed but unreadable since: the error, not a silent end
                opened = self._state
                continue
            self._stop.wait(self.poll_s)
            state = self._file_state()
            if state != self._state:
                self._state, since = state, time.monotonic()
                with contextlib.suppress(FrameError):  # half written: again at the next poll
                    self._open()
                    opened = state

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
