"""Frames on their way to the model: raw arrays checked, files read page by page,
and the prepared record that waits for its batch.

`frame_array` turns what a caller hands `microdepth.predict.DepthEstimator`
into one raw frame; `frames_of_file` reads a file's frames (a TIFF stack
page by page, with `microdepth.io.tiff_page_count` and
`microdepth.io.read_tiff_page`); `Prepared` is a frame made ready for the
network, with the raw-frame check that may still run on `check_pool`'s
thread.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from microdepth._errors import FrameError, MicrodepthError
from microdepth.io import TIFF_SUFFIXES, read_frame, read_tiff_page, tiff_page_count
from microdepth.physics._kernels import thread_pool

__all__ = ["Prepared", "check_pool", "filled_frame", "frame_array", "frames_of_file", "problem_of"]


def problem_of(exc: MicrodepthError) -> str:
    """The reason of an error without the name of the file it came from."""
    return getattr(exc, "problem", None) or str(exc)


@dataclass
class Prepared:
    """A frame made ready for the model, with the verdict on the raw frame
    (the frame check, still running on `check_pool`'s thread while ``check`` is set).

    ``image`` is the (S, S) float32 network image, ``roi`` its (row0, col0,
    row1, col1) in frame pixels, ``shape`` the raw frame's (H, W); ``frame``
    the raw frame itself when a z-stack reference needs it.
    """

    image: np.ndarray
    roi: tuple[int, int, int, int]
    shape: tuple[int, int]
    status: str = "ok"
    detail: str = ""
    check: Future[tuple[str, str]] | None = None
    frame: np.ndarray | None = None

    def verdict(self) -> tuple[str, str]:
        """Status and reason, once the check is done; a check that failed on a
        frame the preparation could use gives ``error``."""
        if self.check is not None:
            try:
                self.status, self.detail = self.check.result()
            except MicrodepthError as exc:
                self.status, self.detail = "error", problem_of(exc)
            self.check = None
        return self.status, self.detail


def check_pool() -> ThreadPoolExecutor | None:
    """The one worker thread for the frame check beside a frame's preparation
    (`microdepth.physics._kernels.thread_pool` ``"check"``).

    None while torch runs on one thread: a caller that asked for one core
    gets the check in line, after the preparation. A forked child (a data
    loading worker) gets its own: the parent's thread does not exist there.
    """
    if torch.get_num_threads() < 2:
        return None
    return thread_pool("check", 1)


def frame_array(frame: object, source: object) -> np.ndarray:
    """One raw frame as an array the estimator reads, or `FrameError` naming what arrived.

    A str or path is read with `microdepth.io.read_frame`. An array (or a
    nested list) must be one (H, W) or (H, W, C) frame, not empty; uint8,
    uint16 and float pass as they are. Other integer types (a list gives
    int64) hold 8- or 16-bit levels when their values lie in 0..255 or
    0..65535 and are read as such; other values are refused, never scaled by
    the dtype's maximum into a black frame.
    """
    if isinstance(frame, str | os.PathLike):
        return read_frame(frame)
    if frame is None:
        raise FrameError(source, "got None; expected an (H, W) or (H, W, C) frame or a file path")
    try:
        arr = np.asarray(frame)
    except ValueError:  # ragged nested lists
        raise FrameError(
            source, f"a {type(frame).__name__} that is not one rectangular array"
        ) from None
    if arr.ndim not in (2, 3) or arr.size == 0:
        kind = "an empty" if arr.size == 0 else f"a {arr.ndim}-D"
        raise FrameError(
            source,
            f"got {kind} {type(frame).__name__} of shape {arr.shape}; expected one (H, W) or "
            "(H, W, C) frame",
        )
    if arr.dtype in (np.uint8, np.uint16) or not np.issubdtype(arr.dtype, np.integer):
        return arr
    lo, hi = int(arr.min()), int(arr.max())
    for levels in (np.uint8, np.uint16):
        if lo >= 0 and hi <= np.iinfo(levels).max:
            return arr.astype(levels)
    raise FrameError(
        source,
        f"{arr.dtype} pixels span {lo}..{hi}, outside 16-bit levels (0..65535); convert the "
        "frame to uint8, uint16 or float",
    )


def filled_frame(
    box: tuple[int, int, int, int], shape: tuple[int, int], detail: str
) -> tuple[str, str, bool]:
    """Status, reason and found flag of a frame whose raw check saw no robot while the
    localisation on the network image found one at ``box`` (frame pixels).

    The raw check measures against the frame's border; a robot that fills the
    frame is its own border, and the network image (the ROI, padded past the
    frame) shows it reaching the frame's edge: ``cut_by_edge``, found. A box
    clear of every border is not that case: ``no_robot``, not found, as the
    raw check said.
    """
    r0, c0, r1, c1 = box
    h, w = shape
    if min(r0, c0) <= 0 or r1 >= h or c1 >= w:
        why = (
            f"the robot {box} reaches the frame's border and fills it: no background around "
            f"it on the raw frame ({detail})"
        )
        return "cut_by_edge", why, True
    return "no_robot", detail, False


def frames_of_file(path: Path) -> Iterator[tuple[int | None, np.ndarray | str]]:
    """(frame index, frame) of a file: one for an image, one per page for a TIFF stack.

    A frame that cannot be read comes as its problem (a str) in its place
    (index None when the file as a whole cannot be read), so the other pages
    go on.
    """
    try:
        if path.suffix.lower() not in TIFF_SUFFIXES:
            yield 0, read_frame(path)
            return
        n_pages = tiff_page_count(path)
    except MicrodepthError as exc:
        yield None, problem_of(exc)
        return
    for page in range(n_pages):
        try:
            frame = read_tiff_page(path, page)
        except MicrodepthError as exc:
            yield page, problem_of(exc)
            continue
        yield page, frame
