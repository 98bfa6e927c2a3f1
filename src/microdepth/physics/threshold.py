"""The rough look at where the robot is: the deviation from the background and its threshold.

A transparent robot is both brighter and darker than the background (bright
focal spots, dark halos), so the threshold is taken on the absolute
deviation from a background plane fitted to the frame's border, after a
Gaussian blur, by Otsu's method. `working_threshold` takes it on a copy
shrunk to about `LocalisationSettings.working_size` pixels: the look that
`microdepth.physics.grids.localise`, `microdepth.physics.quality.assess_frame`
and `microdepth.physics.preprocess.robot_window` share, with the settings of
one `LocalisationSettings` record (`LOCALISATION` holds the defaults).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from microdepth._errors import ConfigError

__all__ = [
    "LOCALISATION",
    "LocalisationSettings",
    "Threshold",
    "background_level",
    "background_plane",
    "deviation_front_end",
    "deviation_threshold",
    "gaussian_blur_u8",
    "noise_level",
    "plane_through",
    "rough_look",
    "scale_box",
    "shrink",
    "to_uint8",
    "working_threshold",
]


@dataclass(frozen=True)
class LocalisationSettings:
    """The settings of the rough look at the robot, one record for every user of it.

    `microdepth.physics.grids.localise`, `microdepth.physics.quality.assess_frame`
    and `microdepth.physics.preprocess.robot_window` take their defaults from
    `LOCALISATION`; a frame of ``f`` times ``working_size`` pixels is looked
    at shrunk by ``f``, with the blur and the closing scaled by ``1 / f``
    (`factor`, `blur_at`, `closing_at`).

    Attributes
    ----------
    blur_sigma : float
        Gaussian blur before the threshold, frame pixels (> 0).
    close_px : int
        Side of the morphological closing that joins a robot's parts, frame
        pixels (0 or 1: none).
    min_area_fraction : float
        The least area a robot covers, as a fraction of the frame, in [0, 1).
    working_size : int
        The longer side (pixels) a frame is shrunk to about, by an integer
        factor, before the threshold (>= 1).
    """

    blur_sigma: float = 1.5
    close_px: int = 7
    min_area_fraction: float = 0.002
    working_size: int = 128

    def __post_init__(self) -> None:
        if not self.blur_sigma > 0:
            raise ConfigError(f"blur_sigma: expected a blur > 0 pixels, got {self.blur_sigma}")
        if self.close_px < 0:
            raise ConfigError(f"close_px: expected a closing side >= 0 pixels, got {self.close_px}")
        if not 0.0 <= self.min_area_fraction < 1.0:
            raise ConfigError(
                f"min_area_fraction: expected a fraction in [0, 1), got {self.min_area_fraction}"
            )
        if self.working_size < 1:
            raise ConfigError(f"working_size: expected >= 1 pixels, got {self.working_size}")

    def factor(self, shape: tuple[int, ...]) -> int:
        """The integer shrink factor for a frame of ``shape`` (H, W, ...): the one
        nearest ``max(H, W) / working_size``, at least 1."""
        return max(1, round(max(shape[0], shape[1]) / self.working_size))

    def blur_at(self, factor: int) -> float:
        """The blur, in pixels of a frame shrunk by ``factor``."""
        return self.blur_sigma / factor if factor > 1 else self.blur_sigma

    def closing_at(self, factor: int) -> int:
        """The closing side, in pixels of a frame shrunk by ``factor``: odd, at least 1
        (unchanged at factor 1)."""
        return max(1, round(self.close_px / factor) | 1) if factor > 1 else self.close_px


#: The default localisation settings.
LOCALISATION = LocalisationSettings()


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
    frame: np.ndarray,
    *,
    blur_sigma: float = LOCALISATION.blur_sigma,
    min_contrast: float = 3.0,
    min_level: float = 3.0,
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

    OpenCV's 8-bit blur takes its taps in 1/256 (`_opencv_u8_taps`), sums
    along rows, then columns, and rounds once, half up. In float32 every
    partial sum of those products is exact (below 256 with 16 bits after
    the point: 24 significant bits), so the float filter plus one half,
    truncated, gives the same levels; it spares the fixed-point taps
    ``GaussianBlur`` builds on every call, which cost more than the blur of
    a small frame.
    """
    taps = _opencv_u8_taps(float(sigma))
    out = cv2.sepFilter2D(u8, cv2.CV_32F, taps, taps, delta=0.5, borderType=cv2.BORDER_REFLECT_101)
    return out.astype(np.uint8)  # truncation: rounds the sum half up


@functools.lru_cache(maxsize=16)
def _opencv_u8_taps(sigma: float) -> np.ndarray:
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
    frame: np.ndarray,
    working_size: int = LOCALISATION.working_size,
    *,
    blur_sigma: float = LOCALISATION.blur_sigma,
) -> tuple[Threshold, int]:
    """`deviation_threshold` of a frame shrunk to about ``working_size`` along its longer side.

    The rough look at where the robot is that `microdepth.physics.grids.localise`,
    `microdepth.physics.quality.assess_frame` and
    `microdepth.physics.preprocess.robot_window` take: `shrink` by the integer
    factor f nearest ``max(H, W) / working_size`` (which also averages the
    noise down), then the threshold with the blur ``blur_sigma`` (frame
    pixels) scaled by 1 / f (`LocalisationSettings.factor` and ``blur_at``).
    Returns the threshold (at the shrunk size) and f.
    """
    return rough_look(frame, LocalisationSettings(blur_sigma=blur_sigma, working_size=working_size))


def rough_look(
    frame: np.ndarray, settings: LocalisationSettings = LOCALISATION
) -> tuple[Threshold, int]:
    """`working_threshold` of a (H, W) frame (float in [0, 1] or uint8) with the
    blur and working size of ``settings``: the threshold at the shrunk size
    and the shrink factor f."""
    u8 = to_uint8(np.asarray(frame))
    f = settings.factor(u8.shape)
    if f > 1:
        u8 = shrink(u8, f)
    return deviation_threshold(u8, blur_sigma=settings.blur_at(f)), f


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
