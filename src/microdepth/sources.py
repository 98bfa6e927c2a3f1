"""Frame sources: recorded or live frames, one at a time, with their timestamps.

A source is an iterable of `Frame` items (index, time in seconds, the image
as stored, a name) and a context manager that releases what it holds:

``VideoSource``
    a video file through OpenCV (``.avi``, ``.mp4``, ...); times from the
    container, or the frame rate.
``TiffStackSource``
    the pages of a multi-page TIFF (tifffile), read one at a time; times
    from ImageJ or OME metadata, or a fixed interval.
``FolderSource``
    a folder a camera writes frames into: polls for new files, takes a file
    once its size has stopped changing and it decodes completely, and stops
    after an idle timeout, on `stop`, or on Ctrl-C.
``MicroManagerSource``
    a running Micro-Manager through pycromanager (optional: installed
    separately), continuous sequence acquisition.

`open_source` picks one from a spec string: ``mm:`` (or ``mm:PORT``) for
Micro-Manager, a folder, a TIFF stack, a video file or a single image.

Examples
--------
>>> with open_source("recording.tif") as source:  # doctest: +SKIP
...     for frame in source:
...         print(frame.index, frame.time_s, frame.image.shape)
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from microdepth._errors import ConfigError, FrameError, InputError

__all__ = [
    "VIDEO_SUFFIXES",
    "FolderSource",
    "Frame",
    "FrameSource",
    "MicroManagerSource",
    "SingleImageSource",
    "TiffStackSource",
    "VideoSource",
    "open_source",
]

#: File suffixes opened as video (through OpenCV's FFmpeg backend).
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")
_TIFF_SUFFIXES = (".tif", ".tiff")
#: Seconds per unit of the time units TIFF metadata uses.
_TIME_UNITS = {"ms": 1e-3, "msec": 1e-3, "us": 1e-6, "µs": 1e-6, "min": 60.0, "h": 3600.0}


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
    """

    index: int
    time_s: float
    image: np.ndarray
    name: str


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
        import cv2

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
        import cv2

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
        import tifffile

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
        from microdepth.io import read_image

        yield Frame(0, 0.0, read_image(self.path), self.path.name)


# --------------------------------------------------------------------------- folder


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


class FolderSource(FrameSource):
    """Frames written into a folder, taken as they are completed.

    Each poll lists the frame files (by suffix; hidden files and temporary
    names such as ``x.png.tmp`` never match) not yet taken, in natural name
    order (``img2`` before ``img10``). A file is taken once its size and
    modification time are unchanged for ``settle_s`` and it decodes
    completely (a truncated PNG or JPEG is waited for); one that still does
    not decode ``give_up_s`` after it stopped changing is skipped and listed
    in ``skipped``. The idle timeout counts from the last change seen in
    the folder and waits for files still pending. A writer that writes to
    a temporary name and renames is seen only once complete.

    Parameters
    ----------
    path : path-like
        The folder (must exist).
    existing : bool
        Also take the files already there at the start (in name order);
        False takes only files that appear later.
    poll_s : float
        Time between polls of the folder.
    settle_s : float
        How long a file must stay unchanged before it is read.
    idle_timeout_s : float or None
        Stop when no new frame has arrived for this long; None waits until
        `stop` or Ctrl-C.
    give_up_s : float
        Skip a file that stays undecodable for this long after it stopped
        changing.
    clock : {"mtime", "arrival"}
        Frame time from the file's modification time, or from when this
        source took it; seconds from the first frame.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        existing: bool = True,
        poll_s: float = 0.05,
        settle_s: float = 0.05,
        idle_timeout_s: float | None = 10.0,
        give_up_s: float = 2.0,
        clock: str = "mtime",
    ) -> None:
        from microdepth.io import FRAME_SUFFIXES

        self.path = Path(path)
        if not self.path.is_dir():
            raise InputError(f"{self.path}: no such folder to watch")
        self.poll_s = float(_positive("poll_s", poll_s) or 0.0)
        self.settle_s = float(settle_s)
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ConfigError(f"settle_s must be 0 or more seconds, got {settle_s!r}")
        self.idle_timeout_s = _positive("idle_timeout_s", idle_timeout_s, allow_none=True)
        self.give_up_s = float(_positive("give_up_s", give_up_s) or 0.0)
        if clock not in ("mtime", "arrival"):
            raise ConfigError(f"clock must be 'mtime' or 'arrival', got {clock!r}")
        self.clock = clock
        self._suffixes = {s.lower() for s in FRAME_SUFFIXES}
        self._taken: set[str] = set()
        if not existing:
            self._taken.update(p.name for p in self._candidates())
        #: Files skipped as undecodable, with the problem.
        self.skipped: list[tuple[str, str]] = []
        self._stop = threading.Event()

    def stop(self) -> None:
        """Make the iteration end at its next poll (callable from another thread)."""
        self._stop.set()

    close = stop

    def _candidates(self) -> list[Path]:
        try:
            entries = list(os.scandir(self.path))
        except OSError as exc:
            raise InputError(f"{self.path}: cannot list the folder ({exc})") from None
        out = []
        for entry in entries:
            name = entry.name
            if name.startswith(".") or name in self._taken:
                continue
            if os.path.splitext(name)[1].lower() in self._suffixes and entry.is_file():
                out.append(Path(entry.path))
        return sorted(out, key=lambda p: _natural_key(p.name))

    def __iter__(self) -> Iterator[Frame]:
        from microdepth.io import read_image

        # name -> (size, mtime_ns, monotonic time the pair was first seen)
        seen: dict[str, tuple[int, int, float]] = {}
        index = 0
        t0: float | None = None
        last_arrival = time.monotonic()
        while not self._stop.is_set():
            progressed = False
            candidates = self._candidates()
            listed = {p.name for p in candidates}
            for gone in [name for name in seen if name not in listed]:
                del seen[gone]  # deleted or renamed before it was complete
            for path in candidates:
                name = path.name
                try:
                    st = path.stat()
                except FileNotFoundError:  # renamed or deleted meanwhile
                    seen.pop(name, None)
                    continue
                now = time.monotonic()
                state = (st.st_size, st.st_mtime_ns)
                before = seen.get(name)
                if before is None or before[:2] != state:
                    seen[name] = (*state, now)
                    last_arrival = now  # a file being written counts as activity
                    continue
                if st.st_size == 0 or now - before[2] < self.settle_s:
                    continue
                try:
                    image = read_image(path)
                except FrameError as exc:
                    if now - before[2] >= self.give_up_s:
                        self.skipped.append((name, exc.problem))
                        self._taken.add(name)
                        seen.pop(name, None)
                    continue
                self._taken.add(name)
                seen.pop(name, None)
                stamp = st.st_mtime_ns / 1e9 if self.clock == "mtime" else time.time()
                if t0 is None:
                    t0 = stamp
                yield Frame(index, stamp - t0, image, name)
                index += 1
                progressed = True
                last_arrival = time.monotonic()
                if self._stop.is_set():
                    return
            if progressed:
                continue
            # A file still being written or not yet decodable keeps the watch alive.
            if (
                self.idle_timeout_s is not None
                and not seen
                and time.monotonic() - last_arrival >= self.idle_timeout_s
            ):
                return
            self._stop.wait(self.poll_s)


# --------------------------------------------------------------------------- Micro-Manager


def _import_pycromanager() -> Any:
    try:
        import pycromanager
    except ImportError:
        raise ConfigError(
            "Micro-Manager input (mm:) needs the optional package pycromanager, which is not "
            "installed: pip install pycromanager; then start Micro-Manager with its server "
            "enabled (Tools > Options > Run server on port 4827)"
        ) from None
    return pycromanager


class MicroManagerSource(FrameSource):
    """Live frames from Micro-Manager's camera through pycromanager.

    Starts a continuous sequence acquisition on the current camera and
    yields every image it delivers; `close` stops the acquisition. Frame
    times come from the image's ``ElapsedTime-ms`` tag when present, else
    from the arrival time.

    Parameters
    ----------
    port : int, optional
        The Micro-Manager server port (pycromanager's default when None).
    idle_timeout_s : float or None
        Stop when no image has arrived for this long.
    max_frames : int, optional
        Stop after this many frames.
    poll_s : float
        Wait between checks of the camera buffer.
    """

    def __init__(
        self,
        *,
        port: int | None = None,
        idle_timeout_s: float | None = 10.0,
        max_frames: int | None = None,
        poll_s: float = 0.002,
    ) -> None:
        pycromanager = _import_pycromanager()
        self.idle_timeout_s = _positive("idle_timeout_s", idle_timeout_s, allow_none=True)
        self.poll_s = float(_positive("poll_s", poll_s) or 0.0)
        self.max_frames = None if max_frames is None else int(max_frames)
        try:
            self._core: Any = pycromanager.Core() if port is None else pycromanager.Core(port=port)
        except Exception as exc:  # the bridge raises its own types on a refused connection
            where = f"port {port}" if port is not None else "the default port"
            raise InputError(
                f"mm: cannot reach Micro-Manager on {where} ({exc}); is it running with the "
                "server enabled?"
            ) from None
        self._running = False
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def __iter__(self) -> Iterator[Frame]:
        core = self._core
        core.start_continuous_sequence_acquisition(0)
        self._running = True
        index = 0
        t0: float | None = None
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.max_frames is not None and index >= self.max_frames:
                    return
                if core.get_remaining_image_count() == 0:
                    if (
                        self.idle_timeout_s is not None
                        and time.monotonic() - last >= self.idle_timeout_s
                    ):
                        return
                    self._stop.wait(self.poll_s)
                    continue
                tagged = core.pop_next_tagged_image()
                tags = dict(tagged.tags)
                height, width = int(tags["Height"]), int(tags["Width"])
                image = np.reshape(np.asarray(tagged.pix), (height, width))
                elapsed = tags.get("ElapsedTime-ms")
                stamp = float(elapsed) / 1e3 if elapsed is not None else time.monotonic()
                if t0 is None:
                    t0 = stamp
                yield Frame(index, stamp - t0, image, f"mm#{index}")
                index += 1
                last = time.monotonic()
        finally:
            self.close()

    def close(self) -> None:
        if self._running:
            self._running = False
            self._core.stop_sequence_acquisition()


# --------------------------------------------------------------------------- choose


def open_source(spec: str | os.PathLike[str], **options: Any) -> FrameSource:
    """Open a frame source from a spec.

    Parameters
    ----------
    spec : str or path-like
        ``mm:`` or ``mm:PORT`` (Micro-Manager), a folder (watched for new
        frames), a ``.tif``/``.tiff`` stack, a video file (`VIDEO_SUFFIXES`),
        or one image file.
    **options
        Passed to the source's constructor (e.g. ``idle_timeout_s`` for a
        folder, ``fps`` for a video, ``interval_s`` for a TIFF stack).

    Raises
    ------
    InputError
        For a path that does not exist or has an unknown suffix.
    ConfigError
        For ``mm:`` without pycromanager, or options the source does not take.
    """
    from microdepth.io import FRAME_SUFFIXES

    text = os.fspath(spec)
    if text.lower() == "mm" or text.lower().startswith("mm:"):
        port_text = text[3:].strip()
        if port_text and not port_text.isdigit():
            raise ConfigError(f"mm:PORT needs a port number, got {text!r}")
        return _build(
            MicroManagerSource, text, port=int(port_text) if port_text else None, **options
        )
    path = Path(text)
    if path.is_dir():
        return _build(FolderSource, text, path, **options)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    suffix = path.suffix.lower()
    if suffix in _TIFF_SUFFIXES:
        return _build(TiffStackSource, text, path, **options)
    if suffix in VIDEO_SUFFIXES:
        return _build(VideoSource, text, path, **options)
    if suffix in {s.lower() for s in FRAME_SUFFIXES}:
        return _build(SingleImageSource, text, path, **options)
    raise InputError(
        f"{path}: unknown source type {suffix or '(no suffix)'!r}; expected a folder, a TIFF "
        f"stack, a video ({', '.join(VIDEO_SUFFIXES)}), an image, or mm:[PORT]"
    )


def _build(cls: type[FrameSource], spec: str, *args: Any, **options: Any) -> FrameSource:
    import inspect

    try:
        inspect.signature(cls).bind(*args, **options)
    except TypeError as exc:
        raise ConfigError(f"{spec}: {cls.__name__} does not take these options ({exc})") from None
    return cls(*args, **options)
