"""Depth-preserving augmentation of training batches.

A frame's depth label is set by the defocus of the robot: how far, and on
which side, the focal plane sits from it. Every transform here changes the
frame in a way a real recording of the same robot at the same depth could
also show, and none of them blurs, sharpens or rescales the image, which
would mimic a change of defocus and make the label wrong:

* flips and 90-degree rotations: the objective's pupil and the condenser
  disc are round, so the defocus blur of a rotated or mirrored robot is the
  rotated or mirrored blur; depth is a scalar that does not care about the
  robot's in-plane orientation. Pixels are permuted, never resampled.
* integer shifts: the robot anywhere in the field is at the same depth; the
  rows or columns uncovered are filled by repeating the frame's edge pixels
  (a flat background strip, no wrap-around seam), and no pixel is resampled.
* gain (lamp brightness, exposure): ``I -> g I`` keeps the relative
  contrast ``I / background - 1`` of every pixel, the quantity defocus sets.
* offset (camera black level): ``I -> I + o``, small.
* gamma (the camera's tone curve): ``I -> I ** gamma`` with gamma near 1 is
  monotonic, so bright stays bright and dark stays dark: the sign of the
  contrast, which flips across focus, is kept.
* camera noise: Gaussian noise of a given standard deviation and
  neighbour correlation (white noise smoothed by a Gaussian whose lag-1
  correlation is the one asked for, then rescaled to the asked standard
  deviation). Only the noise is smoothed; the image is not.

All randomness comes from an explicit `torch.Generator`, one draw per frame.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from microdepth._errors import ConfigError, InputError
from microdepth.physics.gaussian import gaussian_taps, separable_filter

__all__ = [
    "DIHEDRAL_VARIANTS",
    "AugmentConfig",
    "augment_batch",
    "correlated_noise",
    "dihedral",
    "estimate_camera_noise",
    "flip_rotate",
    "noise_kernel",
    "shift_batch",
]


@dataclass(frozen=True)
class AugmentConfig:
    """Which depth-preserving transforms to apply, and how strongly.

    Attributes
    ----------
    flips : bool
        Random horizontal and vertical flips.
    rot90 : bool
        Random rotation by 0, 90, 180 or 270 degrees.
    shift_px : int
        Largest integer shift along each axis, pixels of the batch.
    gain : (float, float)
        Range of the multiplicative gain (uniform); (1, 1) for none.
    offset : float
        Largest additive offset, in units of full scale (1.0 = 255 DN).
    gamma : (float, float)
        Range of the tone-curve exponent (log-uniform); (1, 1) for none.
    noise_std : (float, float)
        Range of the added noise's standard deviation, full-scale units
        (1.2 DN of an 8-bit frame is 1.2 / 255); (0, 0) for none.
    noise_corr : float
        Correlation of the added noise between horizontal (and vertical)
        neighbours, in [0, 0.95].
    noise_p : float
        Probability that a frame gets noise at all.
    """

    flips: bool = True
    rot90: bool = True
    shift_px: int = 4
    gain: tuple[float, float] = (0.85, 1.15)
    offset: float = 0.02
    gamma: tuple[float, float] = (0.9, 1.1)
    noise_std: tuple[float, float] = (0.0, 1.5 / 255.0)
    noise_corr: float = 0.65
    noise_p: float = 0.5

    def __post_init__(self) -> None:
        checks = [
            (self.shift_px >= 0, "shift_px", "0 or more", self.shift_px),
            (0 < self.gain[0] <= self.gain[1], "gain", "0 < low <= high", self.gain),
            (self.offset >= 0, "offset", "0 or more", self.offset),
            (0 < self.gamma[0] <= self.gamma[1], "gamma", "0 < low <= high", self.gamma),
            (0 <= self.noise_std[0] <= self.noise_std[1], "noise_std", "0 <= low <= high",
             self.noise_std),
            (0 <= self.noise_corr <= 0.95, "noise_corr", "in [0, 0.95]", self.noise_corr),
            (0 <= self.noise_p <= 1, "noise_p", "in [0, 1]", self.noise_p),
        ]  # fmt: skip
        for ok, name, expected, got in checks:
            if not ok:
                raise ConfigError(f"AugmentConfig.{name} must be {expected}, got {got!r}")


def _check_batch(images: torch.Tensor) -> None:
    if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 1:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise InputError(f"images must be a (B, 1, S, S) tensor, got {shape}")
    if images.shape[2] != images.shape[3]:
        raise InputError(
            f"images must be square for 90-degree rotations, got {tuple(images.shape)}"
        )
    if not images.is_floating_point():
        raise InputError(f"images must be float in [0, 1], got dtype {images.dtype}")


def _uniform(
    n: int, lo: float, hi: float, g: torch.Generator, device: torch.device
) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, device=device)


#: The eight symmetries of the square: variant ``4 f + k`` is ``k`` quarter turns after
#: ``f`` horizontal flips (`dihedral`).
DIHEDRAL_VARIANTS = 8


def dihedral(images: torch.Tensor, variant: int) -> torch.Tensor:
    """Symmetry ``variant`` (0..7) of each frame of ``(B, 1, S, S)``.

    ``variant = 4 f + k``: a horizontal flip when ``f = 1``, then ``k``
    quarter turns (``torch.rot90`` over the last two axes). Variant 0 is the
    frame itself. `augment_batch` reports the variant each frame got in this
    numbering.
    """
    if not 0 <= int(variant) < DIHEDRAL_VARIANTS:
        raise ConfigError(f"variant must be in 0..7, got {variant}")
    f, k = divmod(int(variant), 4)
    out = images.flip(-1) if f else images
    return torch.rot90(out, k, dims=(-2, -1)) if k else out


def _flip_rotate(
    images: torch.Tensor, generator: torch.Generator, flips: bool, rot90: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    b, dev = images.shape[0], images.device
    out = images.clone()
    h = torch.zeros(b, dtype=torch.bool, device=dev)
    v = torch.zeros(b, dtype=torch.bool, device=dev)
    k = torch.zeros(b, dtype=torch.int64, device=dev)
    if flips:
        h = torch.rand(b, generator=generator, device=dev) < 0.5
        v = torch.rand(b, generator=generator, device=dev) < 0.5
        out[h] = out[h].flip(-1)
        out[v] = out[v].flip(-2)
    if rot90:
        k = torch.randint(0, 4, (b,), generator=generator, device=dev)
        for turns in (1, 2, 3):
            sel = k == turns
            if bool(sel.any()):
                out[sel] = torch.rot90(out[sel], turns, dims=(-2, -1))
    # A vertical flip is a horizontal flip and a half turn: rot^k V H^h = rot^(k+2v) H^(h xor v).
    variant = 4 * (h ^ v).long() + (k + 2 * v.long()) % 4
    return out, variant


def flip_rotate(
    images: torch.Tensor, generator: torch.Generator, *, flips: bool = True, rot90: bool = True
) -> torch.Tensor:
    """Random flips and quarter turns of each frame of ``(B, 1, S, S)``; pixels permuted only.

    Each frame independently: a horizontal flip and a vertical flip with
    probability 1/2 each (``flips``), then ``k`` quarter turns, ``k``
    uniform in 0..3 (``rot90``). Together they reach all eight symmetries
    of the square.
    """
    _check_batch(images)
    return _flip_rotate(images, generator, flips, rot90)[0]


def shift_batch(images: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """Shift each frame by whole pixels, filling with repeated edge pixels.

    Parameters
    ----------
    images : (B, 1, S, S) float tensor
    shifts : (B, 2) int tensor
        (rows, cols) to move each frame by; positive moves down / right.

    Returns
    -------
    (B, 1, S, S) tensor: ``out[r, c] = images[clamp(r - dr), clamp(c - dc)]``.
    """
    _check_batch(images)
    b, _, s, _ = images.shape
    if shifts.shape != (b, 2):
        raise InputError(f"shifts must have shape ({b}, 2), got {tuple(shifts.shape)}")
    ar = torch.arange(s, device=images.device)
    rows = (ar[None, :] - shifts[:, :1].to(images.device)).clamp(0, s - 1)  # (B, S)
    cols = (ar[None, :] - shifts[:, 1:].to(images.device)).clamp(0, s - 1)
    gathered = torch.gather(images[:, 0], 1, rows[:, :, None].expand(b, s, s))
    return torch.gather(gathered, 2, cols[:, None, :].expand(b, s, s))[:, None]


def _lag1(taps: np.ndarray) -> float:
    return float((taps[1:] * taps[:-1]).sum() / (taps * taps).sum())


def noise_kernel(corr: float) -> torch.Tensor:
    """1-D Gaussian taps whose separable smoothing of white noise gives lag-1 correlation ``corr``.

    White noise smoothed along rows and columns by taps ``t`` has, between
    horizontal (or vertical) neighbours, the correlation ``sum t_i t_{i+1} /
    sum t_i^2``. For a continuous Gaussian of standard deviation ``s`` px this
    is ``exp(-1 / (4 s^2))``; at the small ``s`` that real frames need (0.76
    px for 0.65) the sampled taps differ, so ``s`` is found by bisection on
    the sampled kernel itself. The taps are scaled to a sum of squares of 1,
    so the smoothed noise keeps unit variance. ``corr = 0`` gives the identity.
    """
    if not 0 <= corr < 1:
        raise ConfigError(f"corr must be in [0, 1), got {corr}")
    if corr == 0:
        return torch.ones(1, dtype=torch.float64)
    return torch.from_numpy(_noise_taps(float(corr)).copy())


@functools.lru_cache(maxsize=128)
def _noise_taps(corr: float) -> np.ndarray:
    """The taps of `noise_kernel` for ``0 < corr < 1``, float64, read-only (shared)."""
    lo, hi = 0.05, 50.0  # lag-1 correlation grows with sigma from ~0 to ~1
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        below = _lag1(gaussian_taps(mid, normalise=False).numpy()) < corr
        lo, hi = (mid, hi) if below else (lo, mid)
    taps = gaussian_taps(0.5 * (lo + hi), normalise=False).numpy()
    out = taps / np.sqrt((taps * taps).sum())
    out.flags.writeable = False
    return out


def correlated_noise(
    shape: tuple[int, int, int, int],
    corr: float,
    generator: torch.Generator,
    *,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Unit-variance Gaussian noise ``(B, 1, H, W)`` with lag-1 neighbour correlation ``corr``.

    White noise through `noise_kernel` along rows and columns; borders
    reflected, so the statistics hold to the edge. Exact for the infinite
    Gaussian (`noise_kernel`).
    """
    taps = noise_kernel(corr).to(device=device, dtype=torch.float32)
    white = torch.randn(shape, generator=generator, device=device)
    if taps.numel() == 1:
        return white
    return separable_filter(white, taps)


def augment_batch(
    images: torch.Tensor,
    generator: torch.Generator,
    config: AugmentConfig | None = None,
    *,
    return_variant: bool = False,
    return_geometry: bool = False,
) -> Any:
    """Apply the transforms of ``config`` to a ``(B, 1, S, S)`` batch in [0, 1].

    Order: flips and quarter turns, integer shift, gain, offset, gamma,
    noise, then clipping to [0, 1]. Labels are unchanged by construction
    (see the module text); the caller keeps them as they are.

    With ``return_variant`` the result is the pair ``(images, variant)``:
    ``variant`` ``(B,)`` int64 is the symmetry of the square each frame got
    (`dihedral`'s numbering), the same random draws either way. With
    ``return_geometry`` it is ``(images, variant, shifts)``: ``shifts``
    ``(B, 2)`` int64, the (rows, cols) each frame was then moved by
    (`shift_batch`; zeros without shifts), so that a box found on
    `dihedral` ``variant`` of the frame plus ``shifts`` is the box on the
    augmented frame.

    Examples
    --------
    >>> g = torch.Generator().manual_seed(0)
    >>> augment_batch(torch.full((2, 1, 8, 8), 0.3), g, AugmentConfig(noise_p=0.0)).shape
    torch.Size([2, 1, 8, 8])
    """
    cfg = config or AugmentConfig()
    _check_batch(images)
    b, dev = images.shape[0], images.device
    out, variant = _flip_rotate(images, generator, cfg.flips, cfg.rot90)
    shifts = torch.zeros((b, 2), dtype=torch.int64, device=dev)
    if cfg.shift_px > 0:
        shifts = torch.randint(-cfg.shift_px, cfg.shift_px + 1, (b, 2), generator=generator,
                               device=dev)  # fmt: skip
        out = shift_batch(out, shifts)
    view = (b, 1, 1, 1)
    gain = _uniform(b, *cfg.gain, generator, dev).view(view)
    offset = _uniform(b, -cfg.offset, cfg.offset, generator, dev).view(view)
    log_lo, log_hi = math.log(cfg.gamma[0]), math.log(cfg.gamma[1])
    gamma = torch.exp(_uniform(b, log_lo, log_hi, generator, dev)).view(view)
    out = (out * gain + offset).clamp(0.0, 1.0) ** gamma
    if cfg.noise_p > 0 and cfg.noise_std[1] > 0:
        std = _uniform(b, *cfg.noise_std, generator, dev)
        std = torch.where(torch.rand(b, generator=generator, device=dev) < cfg.noise_p, std, 0.0)
        n, c, h, w = out.shape
        noise = correlated_noise((n, c, h, w), cfg.noise_corr, generator, device=dev)
        out = out + std.view(view) * noise
    out = out.clamp(0.0, 1.0)
    if return_geometry:
        return out, variant, shifts
    return (out, variant) if return_variant else out


def _robust_var(d: np.ndarray) -> float:
    # Variance of the Gaussian whose interquartile range d has: edges of the
    # robot (a few large differences) do not move it.
    q1, q3 = np.percentile(d, [25.0, 75.0])
    return float(((q3 - q1) / 1.349) ** 2)


def _lag2(corr: float) -> float:
    taps = noise_kernel(corr).numpy()
    if taps.size < 3:
        return 0.0
    return float((taps[2:] * taps[:-2]).sum() / (taps * taps).sum())


def estimate_camera_noise(images: Sequence[np.ndarray]) -> tuple[float, float]:
    """Standard deviation and neighbour correlation of the noise in ``images``.

    For noise of variance ``s^2`` and correlation ``rho_k`` between pixels
    ``k`` apart, the differences ``I[c + k] - I[c]`` of a smooth image have
    variance ``2 s^2 (1 - rho_k)``. Their variances at lags 1 and 2 (rows and
    columns pooled, each from its interquartile range so that the robot's
    edges do not count) give the ratio ``(1 - rho_2) / (1 - rho_1)``; with
    the noise model of `correlated_noise` (``rho_2`` a function of ``rho_1``
    through `noise_kernel`) that ratio fixes ``rho_1`` (bisection), and then
    ``s``. Smooth structure left in the image raises both slightly, so the
    estimate is an upper bound of the camera's noise.

    Parameters
    ----------
    images : sequence of (H, W) float arrays
        Frames as the network sees them (full scale 1.0), at least 3x3.

    Returns
    -------
    std : float
        Noise standard deviation, full-scale units.
    corr : float
        Lag-1 correlation, in [0, 0.95] (`AugmentConfig.noise_corr`'s range).
    """
    if not images:
        raise InputError("estimate_camera_noise needs at least one image")
    var = []
    for lag in (1, 2):
        parts = []
        for im in images:
            a = np.asarray(im, np.float64)
            if a.ndim != 2 or min(a.shape) < 3:
                raise InputError(f"images must be (H, W) arrays of at least 3x3, got {a.shape}")
            parts += [(a[:, lag:] - a[:, :-lag]).ravel(), (a[lag:] - a[:-lag]).ravel()]
        var.append(_robust_var(np.concatenate(parts)))
    if var[0] <= 0:
        return 0.0, 0.0
    ratio = var[1] / var[0]
    lo, hi = 0.0, 0.95
    if (1.0 - _lag2(hi)) / (1.0 - hi) <= ratio:
        lo = hi
    else:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            # (1 - rho_2) / (1 - rho_1) grows with rho_1 from 1 (white noise).
            lo, hi = (mid, hi) if (1.0 - _lag2(mid)) / (1.0 - mid) < ratio else (lo, mid)
    corr = 0.5 * (lo + hi) if lo < 0.95 else 0.95
    return float(np.sqrt(var[0] / (2.0 * (1.0 - corr)))), float(corr)
