"""Preprocessing of raw frames (paper, section III-B), each step callable alone.

grayscale -> pixel-wise adaptive Wiener filter -> automatic threshold on the
deviation from the background -> Canny edges -> robot centroid -> square ROI
centred on the robot (padded with the background level, never wrapped) ->
resize to the network's input size. A frame much larger than the ROI (a
full camera frame) is first cut to a window a little larger than the ROI
around the robot, found on a shrunk copy (`robot_window`), and the chain
runs on the window.

The threshold on the deviation from the background, its background plane and
noise level, and the rough look at a shrunk copy live in
`microdepth.physics.threshold`; their names are also this module's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.signal

from microdepth._errors import FrameError
from microdepth.io import to_gray
from microdepth.physics.threshold import (
    LOCALISATION,
    Threshold,
    background_level,
    background_plane,
    deviation_front_end,
    deviation_threshold,
    gaussian_blur_u8,
    noise_level,
    plane_through,
    scale_box,
    shrink,
    to_uint8,
    working_threshold,
)

__all__ = [
    "PreprocessResult",
    "Threshold",
    "background_level",
    "background_plane",
    "canny_edges",
    "centroid",
    "crop_roi",
    "deviation_front_end",
    "deviation_threshold",
    "gaussian_blur_u8",
    "grayscale",
    "noise_level",
    "plane_through",
    "preprocess_frame",
    "resize",
    "robot_centroid",
    "robot_window",
    "scale_box",
    "shrink",
    "to_uint8",
    "wiener",
    "working_threshold",
]

#: ROI side of the OTMR protocol and the network's input side.
ROI_SIZE = 256
OUT_SIZE = 224
#: Background kept around the ROI, on each side, in the window a large frame is cut to first.
WINDOW_MARGIN = 16


def grayscale(image: np.ndarray, *, source: object = "array") -> np.ndarray:
    """Any image array (gray, RGB, RGBA; 8/16-bit or float) to float32 (H, W) in [0, 1]."""
    return to_gray(image, source=source)


def wiener(frame: np.ndarray, size: int = 5) -> np.ndarray:
    """Pixel-wise adaptive Wiener filter (Lim 1990; MATLAB's ``wiener2``, scipy's ``wiener``).

    Parameters
    ----------
    frame : (H, W) float array
    size : int
        Side of the square window of local mean and variance.

    Notes
    -----
    Borders are reflected (scipy itself zero-pads). The noise power is the
    mean of the local variances. A frame with no
    local variance anywhere (constant) is returned unchanged instead of
    dividing zero by zero. An odd window takes its local moments from OpenCV
    box filters (`_wiener_same`), the same numbers as ``scipy.signal.wiener``
    on the reflected frame; an even window goes through scipy.
    """
    f = np.asarray(frame)
    if not np.issubdtype(f.dtype, np.floating):
        f = f.astype(np.float64)
    if f.ndim != 2:
        raise ValueError(f"frame: expected a 2-D (H, W) array, got shape {f.shape}")
    if float(f.max() - f.min()) == 0.0:
        _check_window(size)
        return f.astype(np.float32)
    return _wiener(f, size)


def _check_window(size: int) -> None:
    if size < 1:
        raise ValueError(f"size: expected a window side >= 1, got {size}")


def _wiener(f: np.ndarray, size: int, *, clip: bool = False) -> np.ndarray:
    """`wiener` of a 2-D float frame that is not constant (the callers check),
    float32, clipped to [0, 1] with ``clip``."""
    _check_window(size)
    k = min(size, f.shape[0], f.shape[1])
    r = k // 2
    if k % 2:
        clean = _wiener_same(f if f.dtype in (np.float32, np.float64) else f.astype(np.float64), k)
    else:
        # scipy (like MATLAB's wiener2) zero-pads, which darkens a frame's
        # border; reflect instead. Where the local variance is zero scipy divides
        # by it, then replaces the result by the local mean: the warning is noise.
        f = f.astype(np.float64, copy=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            padded = np.pad(f, r, mode="reflect") if r else f
            out = scipy.signal.wiener(padded, (k, k))
        clean = np.array(out[r:-r, r:-r] if r else out, np.float32)
    if clip:
        np.clip(clean, 0.0, 1.0, out=clean)
    return clean


def _wiener_same(f: np.ndarray, k: int) -> np.ndarray:
    """``scipy.signal.wiener`` of the (H, W) float frame ``f`` reflected by
    ``k // 2`` (odd ``k``), cropped back to (H, W), float32; local sums by
    OpenCV box filters.

    The same windows (zero outside the reflected frame, centred), the same
    noise estimate (the mean local variance over the whole reflected frame),
    the same replacement by the local mean where the local variance is
    below the noise; the moments in float64.
    """
    h, w = f.shape
    r = k // 2
    padded = cv2.copyMakeBorder(f, r, r, r, r, cv2.BORDER_REFLECT_101) if r else f
    zero = cv2.BORDER_CONSTANT
    mean = np.asarray(cv2.boxFilter(padded, cv2.CV_64F, (k, k), borderType=zero), np.float64)
    var = np.asarray(cv2.sqrBoxFilter(padded, cv2.CV_64F, (k, k), borderType=zero), np.float64)
    var -= mean * mean
    noise = float(var.mean())
    mean, var = mean[r : r + h, r : r + w], var[r : r + h, r : r + w]
    gain = np.asarray(cv2.divide(noise, var), np.float64)  # no warning where var is 0
    np.subtract(1.0, gain, out=gain)
    np.copyto(gain, 0.0, where=var < noise)  # the local mean there
    diff = np.subtract(f, mean)
    diff *= gain
    out = np.empty((h, w), np.float32)
    np.add(diff, mean, out=out, casting="same_kind")  # rounded once to float32
    return out


def canny_edges(mask: np.ndarray, low: float = 50.0, high: float = 150.0) -> np.ndarray:
    """Canny edges (OpenCV) of a binary uint8 mask: (H, W) uint8, 255 on edges."""
    return cv2.Canny(np.ascontiguousarray(mask, np.uint8), low, high)


def robot_centroid(mask: np.ndarray) -> tuple[float, float] | None:
    """``centroid(canny_edges(mask))``, computed on the mask's bounding box only.

    The box, widened by 3 pixels and clipped to the frame, holds every edge:
    outside the mask the gradient is zero. On a camera frame the robot covers
    a few percent of the pixels.
    """
    m = np.ascontiguousarray(mask, np.uint8)
    x, y, bw, bh = cv2.boundingRect(m)
    if bw == 0 or bh == 0:
        return None
    r0, c0 = max(y - 3, 0), max(x - 3, 0)
    found = centroid(canny_edges(m[r0 : y + bh + 3, c0 : x + bw + 3]))
    return None if found is None else (found[0] + r0, found[1] + c0)


def centroid(edges: np.ndarray) -> tuple[float, float] | None:
    """(row, col) centroid of the nonzero pixels of an edge map, or None if empty."""
    m = cv2.moments(np.ascontiguousarray(edges, np.uint8), binaryImage=True)
    if m["m00"] == 0:
        return None
    return (m["m01"] / m["m00"], m["m10"] / m["m00"])


def crop_roi(
    frame: np.ndarray,
    centre: tuple[float, float],
    size: int = ROI_SIZE,
    *,
    fill: float | None = None,
) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Square ``size`` x ``size`` crop centred on ``centre`` (row, col).

    Parts of the ROI outside the frame are filled with ``fill`` (default: the
    frame's median), never wrapped or mirrored, so no second copy of the robot
    can appear.

    Returns
    -------
    roi : (size, size) array of the frame's dtype
    box : (row0, col0, row1, col1), half-open, in frame coordinates (may
        extend beyond the frame)
    """
    if size < 1:
        raise ValueError(f"size: expected a positive ROI side, got {size}")
    h, w = frame.shape
    row0 = round(centre[0] - size / 2.0)
    col0 = round(centre[1] - size / 2.0)
    row1, col1 = row0 + size, col0 + size
    value = float(np.median(frame)) if fill is None else fill
    roi = np.full((size, size), value, dtype=frame.dtype)
    r0, r1 = max(row0, 0), min(row1, h)
    c0, c1 = max(col0, 0), min(col1, w)
    if r1 > r0 and c1 > c0:
        roi[r0 - row0 : r1 - row0, c0 - col0 : c1 - col0] = frame[r0:r1, c0:c1]
    return roi, (row0, col0, row1, col1)


def resize(frame: np.ndarray, size: int = OUT_SIZE) -> np.ndarray:
    """Resize to ``size`` x ``size`` (area averaging when shrinking, bilinear when growing)."""
    if frame.shape == (size, size):
        return frame
    shrinking = min(frame.shape) >= size
    interp = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return cv2.resize(frame, (size, size), interpolation=interp)


@dataclass(frozen=True)
class PreprocessResult:
    """Output of `preprocess_frame`.

    image : (out_size, out_size) float32 in [0, 1], the network's input
    centroid : (row, col) of the robot in the input frame (frame centre if not found)
    roi : (row0, col0, row1, col1) of the ROI in input-frame coordinates
    found : whether a robot stood out of the background
    window : (row0, col0, row1, col1) of the window a large frame was cut to
        before denoising (see `robot_window`), None when the whole frame went
        through the chain
    """

    image: np.ndarray
    centroid: tuple[float, float]
    roi: tuple[int, int, int, int]
    found: bool
    window: tuple[int, int, int, int] | None = None


def preprocess_frame(
    frame: np.ndarray,
    *,
    roi_size: int | None = ROI_SIZE,
    out_size: int = OUT_SIZE,
    wiener_size: int = 5,
    denoise: bool = True,
    window_margin: int | None = WINDOW_MARGIN,
    source: object = "frame",
) -> PreprocessResult:
    """Run the whole preprocessing chain on one frame.

    Parameters
    ----------
    frame : (H, W) or (H, W, C) array
        Any dtype `grayscale` accepts.
    roi_size : int or None
        Side of the robot-centred crop (256 in the OTMR protocol); None keeps
        the whole frame.
    out_size : int
        Side of the output image.
    wiener_size : int
        Window of the Wiener filter.
    denoise : bool
        Apply the Wiener filter (the output image is the denoised frame).
    window_margin : int or None
        A frame of at least twice the pixels of a ``roi_size + 2 *
        window_margin`` square (a 488x678 camera frame, not a 256x256 ROI)
        is first cut to such a window around the robot, found on a shrunk
        copy (`robot_window`), and the chain runs on the window: the Wiener
        filter then estimates its noise power over about the ROI, as it does
        on a stored ROI, and the full-resolution work covers a quarter of a
        camera frame. A ROI that would reach past the window where the frame
        goes on moves the window once onto the robot found; with no robot
        found in the window the whole frame is used. None: always the whole
        frame.
    source : str
        Name used in error messages.

    Returns
    -------
    PreprocessResult

    Raises
    ------
    FrameError
        For a frame that cannot be used (see `grayscale`) or is constant.
    """
    raw = np.asarray(frame)
    # 8-bit gray frames are scaled to [0, 1] (`grayscale`) only where the chain runs
    eight_bit = raw.ndim == 2 and raw.dtype == np.uint8 and min(raw.shape) >= 2
    gray = raw if eight_bit else grayscale(frame, source=source)
    if gray.max() == gray.min():
        value = gray.flat[0] / np.float32(255.0) if eight_bit else gray.flat[0]
        raise FrameError(source, f"image is constant (every pixel = {value:.4g}); nothing to see")
    if window_margin is not None and window_margin < 0:
        raise ValueError(f"window_margin: expected >= 0 pixels or None, got {window_margin}")
    if roi_size is not None and window_margin is not None:
        side = roi_size + 2 * window_margin
        window = robot_window(gray, side)
        for _ in range(2):  # the window found, then once more on the robot's centroid
            if window is None:
                break
            r0, c0, r1, c1 = window
            cut = gray[r0:r1, c0:c1]
            part = _chain(
                grayscale(cut) if eight_bit else cut, roi_size, out_size, wiener_size, denoise
            )
            if not part.found:
                break
            centre = (part.centroid[0] + r0, part.centroid[1] + c0)
            roi = (part.roi[0] + r0, part.roi[1] + c0, part.roi[2] + r0, part.roi[3] + c0)
            if _within(roi, window, gray.shape):
                return PreprocessResult(part.image, centre, roi, True, window)
            window = _window_at(centre, side, gray.shape)
    return _chain(grayscale(gray) if eight_bit else gray, roi_size, out_size, wiener_size, denoise)


def _chain(
    gray: np.ndarray, roi_size: int | None, out_size: int, wiener_size: int, denoise: bool
) -> PreprocessResult:
    """Wiener, threshold, Canny, centroid, ROI and resize of one gray frame."""
    clean = _wiener(gray, wiener_size, clip=True) if denoise else np.clip(gray, 0.0, 1.0)
    h, w = clean.shape
    thr = deviation_threshold(clean)
    centre = robot_centroid(thr.mask) if thr.significant else None
    found = centre is not None
    if centre is None:
        centre = ((h - 1) / 2.0, (w - 1) / 2.0)
    if roi_size is None:
        roi, box = clean, (0, 0, h, w)
    else:
        roi, box = crop_roi(clean, centre, roi_size, fill=thr.background / 255.0)
    image = np.ascontiguousarray(resize(roi, out_size), np.float32)
    return PreprocessResult(image, (float(centre[0]), float(centre[1])), box, found)


def robot_window(
    gray: np.ndarray, side: int, *, working_size: int = LOCALISATION.working_size
) -> tuple[int, int, int, int] | None:
    """A ``side`` x ``side`` window of a large (H, W) frame, float in [0, 1] or
    uint8, around the robot: (row0, col0, row1, col1).

    The robot is the centroid of the pixels above the Otsu level of
    `working_threshold` (the rough look `microdepth.physics.grids.localise` also
    takes: the window only has to hold the ROI, which the chain then finds
    on the window itself); the window is centred on it and moved inside the
    frame (clipped where the frame is narrower). None when the frame holds
    less than twice the window's pixels (the whole frame costs little more)
    or nothing stands out.
    """
    h, w = gray.shape[:2]
    if h * w < 2 * side * side:
        return None
    thr, f = working_threshold(gray, working_size)
    found = centroid(thr.mask) if thr.significant else None
    if found is None:
        return None
    # pixel (i, j) of the shrunk frame covers frame rows i f .. (i + 1) f - 1
    row, col = found
    return _window_at(((row + 0.5) * f - 0.5, (col + 0.5) * f - 0.5), side, (h, w))


def _window_at(
    centre: tuple[float, float], side: int, shape: tuple[int, ...]
) -> tuple[int, int, int, int]:
    h, w = shape[:2]
    r0 = min(max(round(centre[0] - side / 2.0), 0), max(h - side, 0))
    c0 = min(max(round(centre[1] - side / 2.0), 0), max(w - side, 0))
    return r0, c0, min(r0 + side, h), min(c0 + side, w)


def _within(
    roi: tuple[int, int, int, int], window: tuple[int, int, int, int], shape: tuple[int, ...]
) -> bool:
    """Whether the ROI leaves the window only where the window meets the frame's border."""
    h, w = shape[:2]
    return (
        (roi[0] >= window[0] or window[0] == 0)
        and (roi[1] >= window[1] or window[1] == 0)
        and (roi[2] <= window[2] or window[2] == h)
        and (roi[3] <= window[3] or window[3] == w)
    )
