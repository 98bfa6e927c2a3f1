"""From the frames of a z-stack to a reference: checks, registration, smoothing along z."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter

from microdepth._errors import ConfigError
from microdepth.io import read_dataset, to_gray
from microdepth.physics.grids import localise
from microdepth.reference._checks import StackError, check_depths, check_drift, check_focus
from microdepth.reference._meta import ReferenceMeta
from microdepth.reference._register import correlation_shift

__all__ = ["StackModel", "build_stack", "read_stack_frames"]

#: Default largest drift of the robot within a stack, frame px.
MAX_DRIFT_PX = 2.0
#: Default span of the smoothing along z, um.
SMOOTH_UM = 0.5
#: Width of the frame border whose median is the background level, px.
BORDER_PX = 4
#: Lags (px) over which the noise correlation is summed.
NOISE_LAGS = 3
#: Largest shift (px) of the robot from one stack frame to the next that drift tracking finds.
STEP_SHIFT_PX = 5
#: Default largest side of the working patch, px: larger patches are binned down to it.
WORK_PX = 96


@dataclass(frozen=True)
class StackModel:
    """A built reference: entries (K, P, P) and their z-slopes (K, P, P) float32, gray per um."""

    entries: np.ndarray
    slopes: np.ndarray
    meta: ReferenceMeta


def border_level(frame: np.ndarray) -> float:
    """Median of a (H, W) frame's outer `BORDER_PX` ring: its background level."""
    b = BORDER_PX
    ring = np.concatenate(
        [frame[:b].ravel(), frame[-b:].ravel(), frame[:, :b].ravel(), frame[:, -b:].ravel()]
    )
    return float(np.median(ring))


def robot_centroid(frame: np.ndarray, background: float) -> tuple[float, float]:
    """(row, col) centroid, frame px, of a frame's squared, blurred departure from the
    background (NaN when nothing stands out of the noise).

    Computed on the frame shrunk by area averaging to at most 64 px a side:
    the patch needs no finer centre, the registration finds the shift.
    """
    h, w = frame.shape
    f = max(1, math.ceil(max(h, w) / 64))
    small = cv2.resize(frame, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else frame
    dev = cv2.GaussianBlur(np.abs(small - np.float32(background)), (0, 0), 1.0)
    flat = dev.ravel()
    med = float(np.median(flat))
    floor = med + 3.0 * float(np.std(flat[flat <= med]))
    wgt = np.clip(dev - floor, 0, None)
    wgt = wgt * wgt
    total = float(wgt.sum())
    if total <= 0:
        return math.nan, math.nan
    rows = np.arange(wgt.shape[0], dtype=np.float64)
    cols = np.arange(wgt.shape[1], dtype=np.float64)
    r, c = float(wgt.sum(1) @ rows / total), float(wgt.sum(0) @ cols / total)
    return (r + 0.5) * f - 0.5, (c + 0.5) * f - 0.5


def track(frames: np.ndarray, background: float) -> np.ndarray:
    """(K, 2) (row, col) px of the robot in each frame relative to frame 0: the shifts
    between neighbouring frames (which differ only a little in focus), each within
    `STEP_SHIFT_PX`, summed up."""
    h, w = frames.shape[1:]
    window = cv2.createHanningWindow((w, h), cv2.CV_32F)
    steps = [
        correlation_shift(frames[k] - background, frames[k + 1] - background, window, STEP_SHIFT_PX)
        for k in range(len(frames) - 1)
    ]
    return np.vstack([np.zeros((1, 2)), np.cumsum(np.asarray(steps), axis=0)])


def crop(frame: np.ndarray, centre: tuple[int, int], size: int, fill: float) -> np.ndarray:
    """The (size, size) patch of ``frame`` centred on integer ``centre``, padded with ``fill``."""
    h, w = frame.shape
    r0, c0 = centre[0] - size // 2, centre[1] - size // 2
    out = np.full((size, size), fill, np.float32)
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + size, h), min(c0 + size, w)
    if re > rs and ce > cs:
        out[rs - r0 : re - r0, cs - c0 : ce - c0] = frame[rs:re, cs:ce]
    return out


def _patch_size(frames: np.ndarray, patch_px: int | None, work_px: int) -> tuple[int, int]:
    """Native patch side and bin factor: the median robot box over the stack grown by a
    quarter, binned by the smallest integer that brings it to ``work_px`` or less."""
    h, w = frames.shape[1:]
    if patch_px is None:
        extents = [
            max(b[2] - b[0], b[3] - b[1])
            for b in (localise(f).contour_box for f in frames)
            if b is not None
        ]
        patch_px = math.ceil(1.25 * float(np.median(extents or [min(h, w)])))
    side = int(min(max(patch_px, 32), min(h, w)))
    factor = max(1, math.ceil(side / work_px))
    n = side // factor // 2 * 2
    if n < 32:
        raise ConfigError(
            f"a {side} px patch binned by {factor} is {n} px; the reference needs at least 32 px "
            "(raise work_px or patch_px)"
        )
    return n * factor, factor


def bin_patch(patch: np.ndarray, factor: int) -> np.ndarray:
    """(n * f, n * f) patch -> (n, n) by area averaging over f x f blocks (float32)."""
    if factor == 1:
        return patch.astype(np.float32, copy=False)
    n = patch.shape[0] // factor
    return patch.reshape(n, factor, n, factor).mean(axis=(1, 3), dtype=np.float32)


def _noise(raw: np.ndarray, smooth: np.ndarray, h0: float) -> tuple[float, np.ndarray]:
    """Per-pixel noise std of a stack frame and its spatial autocorrelation (`ReferenceMeta`).

    Measured on the pixels whose smoothed value changes least along z (the
    least-varying 40 %), where what the smoothing leaves is noise, not the
    robot: the masked autocorrelation over lags of up to `NOISE_LAGS` px,
    (2 L + 1, 2 L + 1) with 1 at the centre.
    """
    var_z = smooth.std(axis=0)
    mask = (var_z <= np.quantile(var_z, 0.4)).astype(np.float64)
    r = (raw - smooth).astype(np.float64)[1:-1] * mask
    sigma = math.sqrt(float((r * r).sum()) / (mask.sum() * r.shape[0]) / max(1.0 - h0, 1e-6))
    shape = r.shape[1:]
    pad = (shape[0] + NOISE_LAGS, shape[1] + NOISE_LAGS)
    spec = (np.abs(np.fft.rfft2(r, s=pad)) ** 2).sum(0)
    acf = np.fft.irfft2(spec, s=pad)
    pairs = np.fft.irfft2(np.abs(np.fft.rfft2(mask, s=pad)) ** 2, s=pad)
    acf = acf / np.maximum(pairs, 1.0)
    acf = np.roll(acf / acf[0, 0], (NOISE_LAGS, NOISE_LAGS), axis=(0, 1))
    return sigma, acf[: 2 * NOISE_LAGS + 1, : 2 * NOISE_LAGS + 1]


def smooth_along_z(
    raw: np.ndarray, step: float, smooth_um: float
) -> tuple[np.ndarray, np.ndarray, tuple[int, int, float]]:
    """Cubic Savitzky-Golay smoothing of (K, P, P) patches along z over about ``smooth_um``
    (at least 5 entries): values, z-slopes (per um) and (window, order, centre
    coefficient)."""
    window = max(5, 2 * math.ceil((smooth_um / step) / 2) + 1)
    window = min(window, raw.shape[0] - (1 - raw.shape[0] % 2))
    order = min(3, window - 2)
    smooth = savgol_filter(raw, window, order, axis=0, mode="interp").astype(np.float32)
    slopes = savgol_filter(raw, window, order, deriv=1, delta=step, axis=0, mode="interp")
    h0 = float(savgol_coeffs(window, order)[window // 2])
    return smooth, slopes.astype(np.float32), (window, order, h0)


def build_stack(
    frames: np.ndarray,
    z_um: np.ndarray,
    *,
    source: object = "arrays",
    patch_px: int | None = None,
    smooth_um: float = SMOOTH_UM,
    max_drift_px: float = MAX_DRIFT_PX,
    work_px: int = WORK_PX,
) -> StackModel:
    """Check a (K, H, W) z-stack at depths (K,) um, crop it around the robot and smooth it along z.

    The frames are brought to one background level (their border medians),
    cropped to a square patch about the robot's median centroid (side from
    `microdepth.physics.grids.localise` boxes unless ``patch_px`` is given) and
    smoothed along z by a cubic Savitzky-Golay filter spanning about
    ``smooth_um`` (at least 5 entries), which also gives the slope dI/dz of
    every entry. Patches larger than ``work_px`` are binned (area averaging
    by an integer factor) to at most that side, the working resolution of
    `ZStackReference.refine`. Refused (`StackError`, one line) for bad depths, a stack that
    does not pass through focus, or a robot that drifts by more than
    ``max_drift_px``.
    """
    if not (math.isfinite(smooth_um) and smooth_um > 0):
        raise ConfigError(
            f"smooth_um must be a positive number of um, got {smooth_um!r} (the smoothing also "
            "measures the stack's noise)"
        )
    if not (math.isfinite(max_drift_px) and max_drift_px > 0):
        raise ConfigError(f"max_drift_px must be a positive number of px, got {max_drift_px!r}")
    stack = np.asarray(frames)
    if stack.ndim != 3:
        raise StackError(source, f"expected a (K, H, W) stack of frames, got shape {stack.shape}")
    z0, step, backwards = check_depths(np.asarray(z_um, np.float64), source)
    gray = np.stack([to_gray(f, source=source) for f in stack]).astype(np.float32)
    if backwards:
        gray = gray[::-1]
    levels = np.array([border_level(f) for f in gray])
    if not np.all(levels > 0):
        raise StackError(source, "a frame has a black border; no background level to register")
    background = float(np.median(levels))
    gray *= (background / levels)[:, None, None].astype(np.float32)
    cents = np.array([robot_centroid(f, background) for f in gray])
    if np.isnan(cents).any():
        k = int(np.flatnonzero(np.isnan(cents[:, 0]))[0])
        raise StackError(source, f"no robot stands out of the background in frame {k}")
    drift = check_drift(track(gray, background), max_drift_px, source)
    if not (isinstance(work_px, int) and work_px >= 32):
        raise ConfigError(f"work_px must be an integer >= 32, got {work_px!r}")
    size, factor = _patch_size(gray, patch_px, work_px)
    centre = tuple(float(v) for v in np.median(cents, axis=0))
    at = (round(centre[0]), round(centre[1]))
    raw = np.stack([bin_patch(crop(f, at, size, background), factor) for f in gray])
    smooth, slopes, (window, order, h0) = smooth_along_z(raw, step, smooth_um)
    z = z0 + step * np.arange(raw.shape[0])
    contrast = np.sqrt(np.mean((smooth - background) ** 2, axis=(1, 2)))
    focus = check_focus(contrast, z, source)
    noise, acf = _noise(raw, smooth, h0)
    if 2 * math.ceil((smooth_um / step) / 2) + 1 < 5 <= raw.shape[0]:
        # the shortest cubic window spans more than asked (a coarse step): it would bias
        # the table where the image changes fastest, near focus; keep the entries as
        # recorded, slopes from the quartic through 5 (the noise as measured above)
        smooth, window, order, h0 = raw.astype(np.float32), 5, 4, 1.0
        slopes = savgol_filter(raw, 5, 4, deriv=1, delta=step, axis=0, mode="interp")
        slopes = slopes.astype(np.float32)
    meta = ReferenceMeta(
        z0_um=z0,
        z_step_um=step,
        n_entries=int(raw.shape[0]),
        patch_px=size // factor,
        bin_px=factor,
        centre_px=(centre[0], centre[1]),
        frame_shape=(gray.shape[1], gray.shape[2]),
        background=background,
        noise=max(noise, 1e-6),
        noise_acf=tuple(float(v) for v in acf.ravel()),
        smoothing_window=window,
        smoothing_order=order,
        smoothed_gain=min(max(h0, 1e-6), 1.0),
        drift_px=drift,
        focus_um=focus,
        source=str(source),
    )
    return StackModel(smooth, slopes, meta)


def read_stack_frames(
    path: str | os.PathLike[str], *, z_step_um: float | None = None, z0_um: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Frames (K, H, W) float32 and depths (K,) um of a TIFF z-stack or an OTMR folder of one pose.

    The depths of a TIFF come from its metadata or ``z_step_um``
    (`microdepth.io.read_dataset`); a folder's from its labels file, and it
    must hold one scan (one pose of the robot).
    """
    p = Path(path)
    is_tiff = p.suffix.lower() in (".tif", ".tiff")
    index = read_dataset(p, z_step_um=z_step_um, z0_um=z0_um) if is_tiff else read_dataset(p)
    if index.n_scans > 1:
        raise StackError(p, f"holds {index.n_scans} scans; a reference is one pose (one scan)")
    frames = np.stack([index.load(i) for i in range(len(index))])
    return frames, np.asarray(index.depth_um, np.float64)
