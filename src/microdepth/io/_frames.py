"""Reading frames from disk (single files, pages of TIFF stacks) as float gray."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
import tifffile

from microdepth._errors import FrameError

#: File suffixes read as frames (lower case, with the dot): the one list of
#: image files that `predict`, `watch`'s folders, datasets and the napari
#: reader take; TIFF through tifffile, the others through OpenCV.
FRAME_SUFFIXES = (
    ".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff",
    ".pgm", ".ppm", ".pbm", ".pnm", ".webp", ".gif",
)  # fmt: skip
#: Suffixes of files read with tifffile.
TIFF_SUFFIXES = (".tif", ".tiff")


def to_gray(image: np.ndarray, *, source: object = "array") -> np.ndarray:
    """Convert an image array of any common type to a float32 gray frame in [0, 1].

    Parameters
    ----------
    image : (H, W), (H, W, 3), (H, W, 4), (3, H, W) or (4, H, W) ndarray
        Channels-first colour (a planar RGB TIFF page) is taken as colour
        when H and W are both above 4 and the last axis is not 3 or 4.
        uint8 is divided by 255, uint16 by 65535, other integers by their dtype
        maximum; float data must be finite and is taken as is when it lies in
        [0, 1], otherwise it is rescaled from its own min..max to 0..1. Colour
        channels are in RGB(A) order and combined with ITU-R 601 weights.
    source : str, optional
        Name used in error messages (a file path, usually).

    Returns
    -------
    (H, W) float32 ndarray in [0, 1].

    Examples
    --------
    >>> to_gray(np.full((4, 4), 255, np.uint8)).max()
    np.float32(1.0)
    """
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] not in (3, 4) and arr.shape[0] in (3, 4):
        if min(arr.shape[1:]) > 4:  # planar colour: (C, H, W) -> (H, W, C)
            arr = np.moveaxis(arr, 0, -1)
    if arr.dtype == bool or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise FrameError(source, f"unsupported pixel type {arr.dtype}; expected integer or float")
    if arr.ndim == 2 and arr.dtype in (np.uint8, np.uint16) and min(arr.shape) >= 2:
        # One float32 division: the same numbers as dividing in float64 and
        # rounding (checked for every 8- and 16-bit value), without the
        # float64 copies.
        return np.divide(arr, np.float32(np.iinfo(arr.dtype).max), dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        rgb = arr[..., :3].astype(np.float64)
        arr_gray = rgb @ np.array([0.299, 0.587, 0.114])
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr_gray = arr[..., 0].astype(np.float64)
    elif arr.ndim == 2:
        arr_gray = arr.astype(np.float64)
    else:
        raise FrameError(
            source,
            f"array of shape {arr.shape} ({arr.ndim}-D) is not one frame; expected (H, W) gray "
            "or (H, W, 3|4) / (3|4, H, W) colour",
        )
    if arr_gray.size == 0 or min(arr_gray.shape) < 2:
        raise FrameError(source, f"image of shape {arr_gray.shape} is too small; need at least 2x2")
    if np.issubdtype(arr.dtype, np.integer):
        return (arr_gray / float(np.iinfo(arr.dtype).max)).astype(np.float32)
    if not np.all(np.isfinite(arr_gray)):
        n_bad = int(np.count_nonzero(~np.isfinite(arr_gray)))
        raise FrameError(source, f"float image holds {n_bad} NaN or Inf pixel(s)")
    lo, hi = float(arr_gray.min()), float(arr_gray.max())
    if lo >= 0.0 and hi <= 1.0:
        return arr_gray.astype(np.float32)
    if hi == lo:
        return np.zeros(arr_gray.shape, np.float32)
    return ((arr_gray - lo) / (hi - lo)).astype(np.float32)


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image file as stored: (H, W) or (H, W, C) in RGB(A) order, native dtype.

    TIFF files go through tifffile (first page only; see `read_frame` for
    stacks), everything else through OpenCV.
    """
    p = Path(path)
    if not p.is_file():
        raise FrameError(p, "no such file" if not p.exists() else "not a regular file")
    if p.stat().st_size == 0:
        raise FrameError(p, "file is empty (0 bytes)")
    if p.suffix.lower() in TIFF_SUFFIXES:
        try:
            with tifffile.TiffFile(p) as tif:
                if not tif.pages:
                    raise FrameError(p, "TIFF file holds no image")
                arr = tif.asarray(key=0)
        except FrameError:
            raise
        except Exception as exc:  # tifffile raises many types for damaged files
            raise FrameError(p, f"unreadable TIFF ({exc})") from None
        return np.asarray(arr)
    data = np.fromfile(p, dtype=np.uint8)
    with quiet_opencv():
        decoded = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if decoded is None:
        head = bytes(data[:8])
        kind = "JPEG" if head[:2] == b"\xff\xd8" else "PNG" if head[:4] == b"\x89PNG" else ""
        if kind:
            raise FrameError(p, f"{kind} data is truncated or damaged; the image cannot be decoded")
        raise FrameError(p, "not a readable image (unknown format or damaged file)")
    image: np.ndarray = decoded
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    if _looks_truncated(p, data):
        raise FrameError(p, "file is truncated (image data ends early)")
    return image


class _OpenCvLog:
    """OpenCV's log level, silenced while at least one `quiet_opencv` block runs."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.depth = 0
        self.saved = 0


_OPENCV_LOG = _OpenCvLog()


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's log lines inside the block; restore the level found before it.

    OpenCV logs warnings of its own for damaged files (``IHDR chunk shall be
    first``), which would only repeat on stderr the `FrameError` that names
    the file. The log level is process-wide, so nested or concurrent blocks
    share one silent period: the first to enter saves the level, the last to
    leave restores it, and nothing outside a block is changed.
    """
    log = _OPENCV_LOG
    with log.lock:
        if log.depth == 0:
            log.saved = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        log.depth += 1
    try:
        yield
    finally:
        with log.lock:
            log.depth -= 1
            if log.depth == 0:
                cv2.utils.logging.setLogLevel(log.saved)


def _looks_truncated(path: Path, data: np.ndarray) -> bool:
    """OpenCV silently pads truncated JPEG/PNG files; check their end markers."""
    suffix = path.suffix.lower()
    if suffix in (".jpg", ".jpeg"):
        tail = bytes(data[-64:]) if data.size else b""
        return b"\xff\xd9" not in tail
    if suffix == ".png":
        return bytes(data[-12:])[4:8] != b"IEND"
    return False


def read_frame(path: str | os.PathLike[str]) -> np.ndarray:
    """Read one frame file as a float32 (H, W) gray image in [0, 1].

    A multi-page TIFF is not one frame: read it with ``read_stack`` instead.

    Raises
    ------
    FrameError
        Naming the file and the problem: missing, empty, damaged, truncated,
        non-image, too small, NaN/Inf, or not a single 2-D frame.
    """
    p = Path(path)
    if p.suffix.lower() in TIFF_SUFFIXES:
        arr = _read_tiff_single(p)
    else:
        arr = read_image(p)
    return to_gray(arr, source=p)


def _read_tiff_single(p: Path) -> np.ndarray:
    arr = read_image(p)  # validates existence and readability
    try:
        with tifffile.TiffFile(p) as tif:
            n_pages = len(tif.pages)
            if n_pages > 1 or (len(tif.series) and tif.series[0].ndim > 3):
                full_shape = tif.series[0].shape
                raise FrameError(
                    p,
                    f"holds {n_pages} pages of shape {full_shape}; one frame expected "
                    "(read z-stacks with microdepth.io.read_stack)",
                )
    except FrameError:
        raise
    except Exception as exc:
        raise FrameError(p, f"unreadable TIFF ({exc})") from None
    return arr


def read_tiff_page(path: str | os.PathLike[str], page: int) -> np.ndarray:
    """Read one page of a (multi-page) TIFF as a float32 (H, W) gray image in [0, 1]."""
    p = Path(path)
    name = f"{p} [page {page}]"
    if not p.is_file():
        raise FrameError(p, "no such file" if not p.exists() else "not a regular file")
    try:
        with tifffile.TiffFile(p) as tif:
            n_pages = len(tif.pages)
            if not 0 <= page < n_pages:
                raise FrameError(name, f"page out of range; the file holds {n_pages} page(s)")
            arr = np.asarray(tif.pages[page].asarray())
    except FrameError:
        raise
    except Exception as exc:  # tifffile raises many types for damaged files
        raise FrameError(name, f"unreadable TIFF ({exc})") from None
    return to_gray(arr, source=name)


def tiff_page_count(path: str | os.PathLike[str]) -> int:
    """Number of pages of a TIFF file (at least 1).

    Raises
    ------
    FrameError
        For a missing or damaged file, or one that holds no image.
    """
    p = Path(path)
    try:
        with tifffile.TiffFile(p) as tif:
            n_pages = len(tif.pages)
    except Exception as exc:  # tifffile raises many types for damaged files
        if not p.is_file():
            problem = "no such file" if not p.exists() else "not a regular file"
            raise FrameError(p, problem) from None
        raise FrameError(p, f"unreadable TIFF ({exc})") from None
    if n_pages == 0:
        raise FrameError(p, "TIFF file holds no image")
    return n_pages


def read_stack(path: str | os.PathLike[str]) -> np.ndarray:
    """Read every page of a TIFF z-stack as a float32 (N, H, W) array in [0, 1].

    Each page is converted on its own with `to_gray`; pages must share one size.
    """
    p = Path(path)
    n_pages = tiff_page_count(p)
    frames = [read_tiff_page(p, i) for i in range(n_pages)]
    shapes = sorted({f.shape for f in frames})
    if len(shapes) != 1:
        raise FrameError(p, f"pages differ in size: {shapes}; a z-stack needs one size")
    return np.stack(frames)


def list_frames(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Expand files and folders into a sorted list of frame files.

    A folder contributes its frame files (by suffix, not recursive) in sorted
    order; a file is kept as given, whatever its suffix, so that a bad file
    named on the command line is reported rather than skipped.
    """
    out: list[Path] = []
    for item in paths:
        p = Path(item)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.suffix.lower() in FRAME_SUFFIXES))
        else:
            out.append(p)
    return out


def stack_frames(frames: Sequence[np.ndarray], *, source: object = "frames") -> np.ndarray:
    """Stack equally sized 2-D frames into (B, H, W), with a clear error otherwise."""
    if len(frames) == 0:
        raise FrameError(source, "no frames given")
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise FrameError(source, f"frames differ in size: {sorted(shapes)}")
    return np.stack(frames)
