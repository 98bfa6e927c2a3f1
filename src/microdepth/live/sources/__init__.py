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
import os
from pathlib import Path
from typing import Any

from microdepth._errors import ConfigError, InputError
from microdepth.io import FRAME_SUFFIXES, TIFF_SUFFIXES
from microdepth.live.sources._base import Frame, FrameSource
from microdepth.live.sources._files import (
    VIDEO_SUFFIXES,
    SingleImageSource,
    TiffStackSource,
    VideoSource,
)
from microdepth.live.sources._folder import FolderSource
from microdepth.live.sources._mm import MicroManagerSource, MMCoreSource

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
    if suffix in TIFF_SUFFIXES:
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
