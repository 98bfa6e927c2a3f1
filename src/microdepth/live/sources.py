"""Frame sources: recorded or live frames, one at a time, with their timestamps.

A source is an iterable of `Frame` items and a context manager that releases
what it holds: `VideoSource` (OpenCV; times from the container or the frame
rate), `TiffStackSource` (tifffile, page by page; times from ImageJ or OME
metadata), `SingleImageSource`, `FolderSource` (a folder a camera writes
into, polled until an idle timeout, `stop` or Ctrl-C), `MMCoreSource` (the
current camera of Micro-Manager's core through pymmcore-plus, optional) and
`MicroManagerSource` (the Micro-Manager application through pycromanager,
optional); both Micro-Manager sources run a continuous sequence acquisition
and take the frame times from the image metadata.

`open_source` picks one from a spec: ``mmcore:[CONFIG]``, ``mm:[PORT]``, a
folder, a TIFF stack, a video file or an image. A frame a source could not
read (a file that never decodes or stays empty) is still yielded, with an
empty image and its ``problem``, so that it is reported instead of lost.

Examples
--------
>>> with open_source("recording.tif") as source:  # doctest: +SKIP
...     for frame in source:
...         print(frame.index, frame.time_s, frame.image.shape)
"""

from __future__ import annotations

import inspect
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

import cv2
import numpy as np
import tifffile

from microdepth._errors import ConfigError, FrameError, InputError
from microdepth.io import FRAME_SUFFIXES, read_image
from microdepth.live._mmcore import PycromanagerCore, metadata_number, new_core, pycromanager_core

__all__ = [
    "VIDEO_SUFFIXES",
    "FolderSource",
    "Frame",
    "FrameSource",
    "MMCoreSource",
    "MicroManagerSource",
    "SingleImageSource",
    "TiffStackSource",
    "VideoSource",
    "open_source",
    "source_kind",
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


# --------------------------------------------------------------------------- folder


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


class FolderSource(FrameSource):
    """Frames written into a folder, taken as they are completed.

    Each poll lists the frame files not yet taken (by suffix; hidden files and
    temporary names such as ``x.png.tmp`` never match) in natural name order
    (``img2`` before ``img10``). A file is taken once its size and mtime are
    unchanged for ``settle_s`` and it decodes completely. Every file that
    appears gives exactly one frame: one still undecodable or empty
    ``give_up_s`` after it stopped changing is yielded as a bad frame
    (``problem`` set) and listed in ``skipped``. The idle timeout counts from
    the last change seen (a new file, a file that grew, a frame taken); a file
    waiting unchanged does not hold it off, and the files still pending when
    it fires get their verdict then. A writer that renames a temporary file
    is seen only once complete.

    Parameters
    ----------
    path : path-like
        The folder (must exist).
    existing : bool
        Also take the files already there at the start; False: only new ones.
    poll_s : float
        Time between polls of the folder.
    settle_s : float
        How long a file must stay unchanged before it is read.
    idle_timeout_s : float or None
        Stop when nothing has changed for this long; None waits for `stop`.
    give_up_s : float
        Report a file as bad once it stays undecodable or empty this long.
    clock : {"mtime", "arrival"}
        Frame time from the file's mtime or from when it was taken; seconds
        from the first frame.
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
        #: Files reported as bad (never decoded, or stayed empty), with the problem.
        self.skipped: list[tuple[str, str]] = []
        self._stop = threading.Event()
        self._index = 0
        self._t0: float | None = None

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

    def _take(self, name: str, mtime_ns: int, image: np.ndarray | None, problem: str = "") -> Frame:
        """The frame of one file, good (``image``) or bad (``problem``)."""
        self._taken.add(name)
        stamp = mtime_ns / 1e9 if self.clock == "mtime" else time.time()
        if self._t0 is None:
            self._t0 = stamp
        if image is None:
            self.skipped.append((name, problem))
            image = np.zeros((0, 0), np.uint8)
        frame = Frame(self._index, stamp - self._t0, image, name, problem)
        self._index += 1
        return frame

    def _verdict(
        self, path: Path, size: int, mtime_ns: int, quiet_s: float, *, final: bool = False
    ) -> Frame | None:
        """The file's frame once it decodes or is given up (``final``: now); else None."""
        give_up = final or quiet_s >= self.give_up_s
        when = "when the watch ended" if final else f"{quiet_s:.1f} s after its last change"
        if size == 0:
            return self._take(path.name, mtime_ns, None, f"empty file {when}") if give_up else None
        try:
            image = read_image(path)
        except FrameError as exc:
            return (
                self._take(path.name, mtime_ns, None, f"{exc.problem} {when}") if give_up else None
            )
        return self._take(path.name, mtime_ns, image)

    def __iter__(self) -> Iterator[Frame]:
        # name -> (size, mtime_ns, monotonic time the pair was first seen)
        seen: dict[str, tuple[int, int, float]] = {}
        last_change = time.monotonic()
        while not self._stop.is_set():
            progressed = False
            candidates = self._candidates()
            listed = {p.name for p in candidates}
            for gone in [name for name in seen if name not in listed]:
                del seen[gone]  # deleted or renamed before it was complete
            for path in candidates:
                try:
                    st = path.stat()
                except FileNotFoundError:  # renamed or deleted meanwhile
                    seen.pop(path.name, None)
                    continue
                now = time.monotonic()
                state = (st.st_size, st.st_mtime_ns)
                before = seen.get(path.name)
                if before is None or before[:2] != state:
                    seen[path.name] = (*state, now)
                    last_change = now  # a file being written counts as activity
                    continue
                if now - before[2] < self.settle_s:
                    continue
                frame = self._verdict(path, *state, now - before[2])
                if frame is None:
                    continue
                seen.pop(path.name, None)
                yield frame
                progressed = True
                last_change = time.monotonic()
                if self._stop.is_set():
                    return
            if progressed:
                continue
            if (
                self.idle_timeout_s is not None
                and time.monotonic() - last_change >= self.idle_timeout_s
            ):
                yield from self._last_verdicts(seen)
                return
            self._stop.wait(self.poll_s)

    def _last_verdicts(self, pending: dict[str, tuple[int, int, float]]) -> Iterator[Frame]:
        """One frame for each file still pending when the watch ends."""
        for name in sorted(pending, key=_natural_key):
            size, mtime_ns, _ = pending[name]
            frame = self._verdict(self.path / name, size, mtime_ns, 0.0, final=True)
            if frame is not None:
                yield frame


# --------------------------------------------------------------------------- Micro-Manager


class MMCoreSource(FrameSource):
    """Live frames of the current camera of Micro-Manager's core (pymmcore-plus).

    Starts a continuous sequence acquisition and yields every image it
    delivers; `close` stops the acquisition. The source ends when the camera
    stops delivering (the sequence is over and the buffer empty), after
    ``idle_timeout_s`` without an image, after ``max_frames`` or on `stop`.

    Parameters
    ----------
    core : CMMCorePlus, optional
        The core with its camera (default: a new ``CMMCorePlus``); any object
        with the ``CMMCorePlus`` methods used here will do.
    config : path, optional
        A Micro-Manager configuration file to load into the core.
    time_tag : str
        Metadata tag with the frame time in ms (the core's ``ElapsedTime-ms``);
        the arrival time when it is missing.
    stage_tag : str, optional
        Metadata tag with the Z stage position in um (default ``ZPositionUm``,
        else ``<focus device>-Position``).
    idle_timeout_s, max_frames, poll_s
        Stop after this long without an image (None: never), or after this
        many frames; the wait between checks of the camera buffer.
    """

    prefix = "mmcore"

    def __init__(
        self,
        core: Any = None,
        *,
        config: str | os.PathLike[str] | None = None,
        time_tag: str = "ElapsedTime-ms",
        stage_tag: str | None = None,
        idle_timeout_s: float | None = 10.0,
        max_frames: int | None = None,
        poll_s: float = 0.002,
    ) -> None:
        self._loop_options(idle_timeout_s, max_frames, poll_s)
        self.core: Any = new_core() if core is None else core
        if config is not None:
            path = Path(config)
            if not path.is_file():
                raise InputError(f"{path}: no such Micro-Manager configuration file")
            try:
                self.core.loadSystemConfiguration(str(path))
            except Exception as exc:  # the core raises its own types for a bad file
                raise InputError(f"{path}: Micro-Manager cannot load it ({exc})") from None
        if not self.core.getCameraDevice():
            raise ConfigError(
                f"mmcore: {config or 'the core'} has no current camera; give a configuration "
                "file with one (mmcore:CONFIG.cfg) or set the core's camera device"
            )
        self.time_tag = time_tag
        focus = self.core.getFocusDevice()
        self._stage_tags = [stage_tag] if stage_tag else ["ZPositionUm", f"{focus}-Position"]

    def _loop_options(
        self, idle_timeout_s: float | None, max_frames: int | None, poll_s: float
    ) -> None:
        self.idle_timeout_s = _positive("idle_timeout_s", idle_timeout_s, allow_none=True)
        self.poll_s = float(_positive("poll_s", poll_s) or 0.0)
        self.max_frames = None if max_frames is None else int(max_frames)
        self._running = False
        self._stop = threading.Event()

    def stop(self) -> None:
        """Make the iteration end at its next check (callable from another thread)."""
        self._stop.set()

    def _frame(self, index: int, t0: float | None) -> tuple[Frame, float]:
        image, tags = self.core.popNextImageAndMD()
        ms = metadata_number(tags, self.time_tag)
        stamp = time.monotonic() if ms is None else ms / 1e3
        t0 = stamp if t0 is None else t0
        stage = next(
            (v for k in self._stage_tags if (v := metadata_number(tags, k)) is not None), math.nan
        )
        name = f"{self.prefix}#{index}"
        return Frame(index, stamp - t0, np.asarray(image), name, stage_um=stage), t0

    def __iter__(self) -> Iterator[Frame]:
        core = self.core
        core.startContinuousSequenceAcquisition(0)
        self._running = True
        index = 0
        t0: float | None = None
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.max_frames is not None and index >= self.max_frames:
                    return
                if core.getRemainingImageCount() == 0:
                    # a camera that stopped delivering ends the source, its frames kept
                    if not core.isSequenceRunning() and core.getRemainingImageCount() == 0:
                        return
                    if (
                        self.idle_timeout_s is not None
                        and time.monotonic() - last >= self.idle_timeout_s
                    ):
                        return
                    self._stop.wait(self.poll_s)
                    continue
                frame, t0 = self._frame(index, t0)
                yield frame
                index += 1
                last = time.monotonic()
        finally:
            self.close()

    def close(self) -> None:
        if self._running:
            self._running = False
            self.core.stopSequenceAcquisition()


class MicroManagerSource(MMCoreSource):
    """Live frames of the Micro-Manager application's camera through pycromanager:
    the loop of `MMCoreSource` on pycromanager's ``Core``.

    Parameters
    ----------
    core : object, optional
        pycromanager's ``Core`` (or an object with its snake_case methods
        ``start_continuous_sequence_acquisition``, ``get_remaining_image_count``,
        ``pop_next_tagged_image``, ``is_sequence_running``,
        ``stop_sequence_acquisition``); default: connect on ``port``.
    port : int, optional
        The Micro-Manager server port (pycromanager's default when None).
    idle_timeout_s, max_frames, poll_s
        As for `MMCoreSource`.
    """

    prefix = "mm"

    def __init__(
        self,
        core: Any = None,
        *,
        port: int | None = None,
        idle_timeout_s: float | None = 10.0,
        max_frames: int | None = None,
        poll_s: float = 0.002,
    ) -> None:
        self._loop_options(idle_timeout_s, max_frames, poll_s)
        self.core = PycromanagerCore(pycromanager_core(port) if core is None else core)
        self.time_tag = "ElapsedTime-ms"
        self._stage_tags = []


# --------------------------------------------------------------------------- choose


def _is_spec(text: str, prefix: str) -> bool:
    low = text.lower()
    return low == prefix or low.startswith(prefix + ":")


def source_kind(spec: str | os.PathLike[str]) -> type[FrameSource]:
    """The source class `open_source` uses for a spec (the path need not exist yet)."""
    text = os.fspath(spec)
    if _is_spec(text, "mmcore"):
        return MMCoreSource
    if _is_spec(text, "mm"):
        return MicroManagerSource
    path = Path(text)
    if path.is_dir():
        return FolderSource
    suffix = path.suffix.lower()
    if suffix in _TIFF_SUFFIXES:
        return TiffStackSource
    if suffix in VIDEO_SUFFIXES:
        return VideoSource
    return SingleImageSource


def open_source(spec: str | os.PathLike[str], **options: Any) -> FrameSource:
    """Open a frame source from a spec.

    Parameters
    ----------
    spec : str or path-like
        ``mmcore:[CONFIG]`` (Micro-Manager's core, with a configuration file),
        ``mm:[PORT]`` (the application), a folder, a ``.tif`` stack, a video
        (`VIDEO_SUFFIXES`) or an image file.
    **options
        Passed to the source's constructor (``idle_timeout_s``, ``fps``,
        ``interval_s``, ``core``, ...).

    Raises
    ------
    InputError
        For a path that does not exist or has an unknown suffix.
    ConfigError
        For ``mm:`` / ``mmcore:`` without their optional package, or options
        the source does not take.
    """
    text = os.fspath(spec)
    kind = source_kind(text)
    if kind is MMCoreSource:
        config = text[len("mmcore") + 1 :].strip()
        return _build(MMCoreSource, text, **({"config": config} if config else {}), **options)
    if kind is MicroManagerSource:
        port_text = text[3:].strip()
        if port_text and not port_text.isdigit():
            raise ConfigError(f"mm:PORT needs a port number, got {text!r}")
        return _build(
            MicroManagerSource, text, port=int(port_text) if port_text else None, **options
        )
    path = Path(text)
    if kind is FolderSource:
        return _build(FolderSource, text, path, **options)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if kind is SingleImageSource and path.suffix.lower() not in {s.lower() for s in FRAME_SUFFIXES}:
        raise InputError(
            f"{path}: unknown source type {path.suffix.lower() or '(no suffix)'!r}; expected a "
            f"folder, a TIFF stack, a video ({', '.join(VIDEO_SUFFIXES)}), an image, "
            "mmcore:[CONFIG] or mm:[PORT]"
        )
    return _build(kind, text, path, **options)


def _build(cls: type[FrameSource], spec: str, *args: Any, **options: Any) -> FrameSource:
    try:
        inspect.signature(cls).bind(*args, **options)
    except TypeError as exc:
        raise ConfigError(f"{spec}: {cls.__name__} does not take these options ({exc})") from None
    return cls(*args, **options)
