"""Preprocessing of raw frames (paper, section III-B), each step callable alone.

grayscale -> pixel-wise adaptive Wiener filter -> automatic threshold on the
deviation from the background -> Canny edges -> robot centroid -> square ROI
centred on the robot (padded with the background level, never wrapped) ->
resize to the network's input size. A frame much larger than the ROI (a
full camera frame) is first cut to a window a little larger than the ROI
around the robot, found on a shrunk copy (`robot_window`), and the chain
runs on the window.

A transparent robot is both brighter and darker than the background (bright
focal spots, dark halos), so every threshold here is taken on the absolute
deviation from the background level rather than on raw intensity.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.signal

from microdepth._errors import FrameError
from microdepth.io import to_gray

__all__ = [
    "PreprocessResult",
    "background_level",
    "background_plane",
    "canny_edges",
    "centroid",
    "crop_roi",
    "deviation_threshold",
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


def to_uint8(frame: np.ndarray) -> np.ndarray:
    """A float frame in [0, 1] to uint8 (rounded half to even, clipped); uint8 passes through.

    The product with 255 is taken in float32. A 2-D frame goes through one
    OpenCV call (the same numbers as the NumPy steps, which serve other
    shapes).
    """
    if frame.dtype == np.uint8:
        return frame
    f = np.asarray(frame, np.float32)
    if f.ndim == 2 and f.size:
        return cv2.multiply(f, 255.0, dtype=cv2.CV_8U)
    return np.clip(np.rint(f * 255.0), 0, 255).astype(np.uint8)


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


def background_level(frame_u8: np.ndarray) -> int:
    """Median intensity of a uint8 frame, through its histogram."""
    hist = cv2.calcHist([np.ascontiguousarray(frame_u8)], [0], None, [256], [0, 256]).ravel()
    return int(np.searchsorted(np.cumsum(hist), 0.5 * frame_u8.size))


def background_plane(frame: np.ndarray, ring: int = 8) -> np.ndarray:
    """Background as a tilted plane fitted to the frame's border ring, (H, W) float32.

    Illumination in brightfield frames is shaded (several DN across a frame),
    so a single background level would show the shading as deviation. The
    robot sits inside the ROI, so the border ring is background; the plane
    goes through the medians of the four border strips.
    """
    f = np.asarray(frame)
    k = _ring(f.shape, ring)
    return plane_through((int(f.shape[0]), int(f.shape[1])), k, _strip_medians(f, k))


def _strip_medians(f: np.ndarray, k: int) -> tuple[float, float, float, float]:
    """Medians (as ``np.median``) of the top, bottom, left and right border
    strips ``k`` pixels wide: the mean of each strip's two middle values."""
    h, w = f.shape
    if h == w:  # the four strips in one array
        groups = [np.stack((f[:k], f[-k:], f[:, :k].T, f[:, -k:].T)).reshape(4, -1)]
    else:
        groups = [s.reshape(1, -1) for s in (f[:k], f[-k:], np.ascontiguousarray(f[:, :k]))]
        groups.append(np.ascontiguousarray(f[:, -k:]).reshape(1, -1))
    medians: list[float] = []
    for strips in groups:
        n = strips.shape[1]
        lo, hi = (n - 1) // 2, n // 2
        part = np.partition(strips, (lo, hi), axis=1)
        low = part[:, lo].astype(f.dtype if f.dtype.kind == "f" else np.float64)
        medians += ((low + part[:, hi]) / 2).tolist()  # np.mean of the two, in its dtype
    top, bottom, left, right = medians
    return top, bottom, left, right


@functools.lru_cache(maxsize=16)
def _centred(n: int) -> np.ndarray:
    """Pixel indices 0..n-1 minus their mean (n - 1) / 2, float32, shared between calls."""
    out = np.arange(n, dtype=np.float32) - (n - 1) / 2.0
    out.flags.writeable = False
    return out


def plane_through(
    shape: tuple[int, int], ring: int, medians: tuple[float, float, float, float]
) -> np.ndarray:
    """The (H, W) float32 plane of `background_plane` from its strips' medians
    (top, bottom, left, right) and the strips' width ``ring``.

    Pixel (i, j) holds ``level + (i - (H - 1) / 2) * row_slope``, rounded once
    to float32 (as a fused multiply-add does), plus the float32
    ``(j - (W - 1) / 2) * col_slope``; the level and the slopes are float32.
    """
    h, w = shape
    top, bottom, left, right = medians
    row_slope = np.float32((bottom - top) / max(h - ring, 1))
    col_slope = np.float32((right - left) / max(w - ring, 1))
    level = np.float32(0.25 * (top + bottom + left + right))
    # float32 products are exact in float64: one rounding, to float32
    rows = (np.float64(level) + _centred(h).astype(np.float64) * np.float64(row_slope)).astype(
        np.float32
    )
    return rows[:, None] + _centred(w) * col_slope


#: 9 x the centre minus the 3x3 sum: nine times the residual after a 3x3 box mean.
_RESIDUAL_9 = np.full((3, 3), -1.0, np.float32)
_RESIDUAL_9[1, 1] = 8.0
_RESIDUAL_9.flags.writeable = False


def noise_level(frame_u8: np.ndarray) -> float:
    """Robust standard deviation of the pixel noise of a uint8 frame, in DN.

    1.4826 times the median absolute residual after a 3x3 box mean
    (reflect-101 borders), corrected for the residual's own variance (factor
    sqrt(9/8)); robot edges cover too few pixels to move the median. The
    residual is taken in quarter DN, rounded and saturated to uint8: from
    the integer 9 x residual (one OpenCV filter), times 4/9, which never
    falls within 1/18 of a tie.
    """
    nine = cv2.filter2D(
        np.ascontiguousarray(frame_u8, np.uint8),
        cv2.CV_16S,
        _RESIDUAL_9,
        borderType=cv2.BORDER_REFLECT_101,
    )
    quarter = cv2.convertScaleAbs(nine, alpha=4.0 / 9.0)
    return 1.4826 * np.sqrt(9.0 / 8.0) * background_level(quarter) / 4.0


@dataclass(frozen=True)
class Threshold:
    """Result of `deviation_threshold`: the mask and how it was found."""

    mask: np.ndarray  # (H, W) uint8, 255 on the robot
    deviation: np.ndarray  # (H, W) uint8, |blurred frame - background plane| in DN
    level: float  # threshold on |I - background| in DN
    background: float  # mean background level in DN
    noise: float  # robust pixel-noise level in DN
    significant: bool  # the threshold stands clear of the noise
    blurred: np.ndarray  # (H, W) uint8, the frame after the Gaussian blur
    strip_medians: tuple[float, float, float, float]  # of the plane's border strips

    @property
    def plane(self) -> np.ndarray:
        """The (H, W) float32 background plane the deviation is taken from."""
        shape = (int(self.blurred.shape[0]), int(self.blurred.shape[1]))
        return plane_through(shape, _ring(shape), self.strip_medians)


def deviation_threshold(
    frame: np.ndarray, *, blur_sigma: float = 1.5, min_contrast: float = 3.0, min_level: float = 3.0
) -> Threshold:
    """Otsu threshold of the absolute deviation from the background.

    Parameters
    ----------
    frame : (H, W) float in [0, 1] or uint8
    blur_sigma : float
        Gaussian blur (pixels) applied first, against noise.
    min_contrast : float
        The threshold counts as significant only above this many times the
        pixel noise level...
    min_level : float
        ... and above this many DN.

    Returns
    -------
    Threshold
    """
    u8 = to_uint8(np.asarray(frame))
    dev, blurred, medians, background, noise = deviation_front_end(u8, blur_sigma)
    level, mask = cv2.threshold(dev, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    significant = bool(level >= max(min_level, min_contrast * noise))
    return Threshold(mask, dev, float(level), background, noise, significant, blurred, medians)


def deviation_front_end(
    u8: np.ndarray, blur_sigma: float
) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float], float, float]:
    """The per-pixel part of `deviation_threshold` of a (H, W) uint8 frame.

    Returns (deviation uint8, blurred uint8, the plane's strip medians, mean
    background level, noise level in DN): OpenCV's 8-bit Gaussian blur
    (reflect-101 borders), the background plane through the medians of its
    border strips (`plane_through`), the absolute deviation from it rounded
    and saturated to uint8, and `noise_level` of the frame.
    """
    blurred = gaussian_blur_u8(u8, blur_sigma)
    k = _ring(blurred.shape)
    medians = _strip_medians(blurred, k)
    plane = plane_through((int(u8.shape[0]), int(u8.shape[1])), k, medians)
    # |blurred - plane|, rounded half to even and saturated to uint8
    dev = cv2.convertScaleAbs(cv2.subtract(blurred, plane, dtype=cv2.CV_32F))
    return dev, blurred, medians, float(cv2.mean(plane)[0]), float(noise_level(u8))


def gaussian_blur_u8(u8: np.ndarray, sigma: float) -> np.ndarray:
    """``cv2.GaussianBlur(u8, (0, 0), sigma)`` of a (H, W) uint8 frame, reflect-101
    borders, the same levels through one ``cv2.sepFilter2D`` call.

    OpenCV's 8-bit blur takes its taps in 1/256 (`_gaussian_taps`), sums
    along rows, then columns, and rounds once, half up. In float32 every
    partial sum of those products is exact (below 256 with 16 bits after
    the point: 24 significant bits), so the float filter plus one half,
    truncated, gives the same levels; it spares the fixed-point taps
    ``GaussianBlur`` builds on every call, which cost more than the blur of
    a small frame.
    """
    taps = _gaussian_taps(float(sigma))
    out = cv2.sepFilter2D(u8, cv2.CV_32F, taps, taps, delta=0.5, borderType=cv2.BORDER_REFLECT_101)
    return out.astype(np.uint8)  # truncation: rounds the sum half up


@functools.lru_cache(maxsize=16)
def _gaussian_taps(sigma: float) -> np.ndarray:
    """OpenCV's 8-bit Gaussian taps for ``sigma`` (1-D, in units of 1/256, as float32).

    Read back from ``cv2.GaussianBlur`` itself, which rounds the sampled
    Gaussian to 1/256 by its own rule: on one row holding a single 255, the
    output beside the centre is round(255 t / 256) = t for each tap t
    (all but the centre one are below 128), and the taps sum to 256. Taps
    of zero at the ends are dropped.
    """
    r = int(3.0 * sigma) + 2  # beyond the kernel's radius, round(6 sigma + 1) // 2
    probe = np.zeros((1, 2 * r + 1), np.uint8)
    probe[0, r] = 255
    taps = cv2.GaussianBlur(probe, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)[0]
    taps = taps.astype(np.int64)
    taps[r] = 0
    taps[r] = 256 - int(taps.sum())
    nonzero = np.flatnonzero(taps)
    side = min(int(nonzero[0]), 2 * r - int(nonzero[-1]))
    out = (taps[side : 2 * r + 1 - side] / 256.0).astype(np.float32)
    out.flags.writeable = False  # shared between calls
    return out


def _ring(shape: tuple[int, ...], ring: int = 8) -> int:
    """Width of the border strips `background_plane` fits the background to."""
    return max(1, min(ring, shape[0] // 4, shape[1] // 4))


def working_threshold(
    frame: np.ndarray, working_size: int = 128, *, blur_sigma: float = 1.5
) -> tuple[Threshold, int]:
    """`deviation_threshold` of a frame shrunk to about ``working_size`` along its longer side.

    The rough look at where the robot is that `microdepth.physics.grids.localise`,
    `microdepth.physics.quality.assess_frame` and `robot_window` take: `shrink` by the
    integer factor f nearest ``max(H, W) / working_size`` (which also averages
    the noise down), then the threshold with the blur ``blur_sigma`` (frame
    pixels) scaled by 1 / f. Returns the threshold (at the shrunk size) and f.
    """
    u8 = to_uint8(np.asarray(frame))
    h, w = u8.shape[:2]
    f = max(1, round(max(h, w) / working_size))
    if f > 1:
        u8, blur_sigma = shrink(u8, f), blur_sigma / f
    return deviation_threshold(u8, blur_sigma=blur_sigma), f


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


def shrink(frame: np.ndarray, factor: int) -> np.ndarray:
    """Shrink by an integer ``factor``: the mean of each ``factor`` x ``factor`` block.

    The last ``H % factor`` rows and ``W % factor`` columns, which fill no
    block, are left out: OpenCV's area averaging is exact when the factor
    divides the size.
    """
    h, w = frame.shape[:2]
    factor = min(factor, h, w)
    if factor <= 1:
        return frame
    block = frame[: h - h % factor, : w - w % factor]
    return np.asarray(
        cv2.resize(block, (w // factor, h // factor), interpolation=cv2.INTER_AREA), frame.dtype
    )


def scale_box(
    box: tuple[int, int, int, int],
    factor: int,
    small: tuple[int, ...],
    shape: tuple[int, int],
) -> tuple[int, int, int, int]:
    """A (row0, col0, row1, col1) box on a frame `shrink` made back to the frame.

    ``small`` is the shrunk frame's shape, ``shape`` the frame's. A box
    reaching the shrunk frame's last row (column) reaches the frame's: the
    rows and columns `shrink` left out lie beyond it.
    """
    r0, c0, r1, c1 = box
    h, w = shape
    row1 = h if r1 >= small[0] else min(h, r1 * factor)
    col1 = w if c1 >= small[1] else min(w, c1 * factor)
    return r0 * factor, c0 * factor, row1, col1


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
    gray: np.ndarray, side: int, *, working_size: int = 128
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
