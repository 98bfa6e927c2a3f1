"""Registration of a frame's patch to a reference entry: in-plane rotation, then shift.

The rotation comes from the Fourier-Mellin idea: the magnitude of a patch's
spectrum does not move with a shift and turns with the patch, so in polar
coordinates a rotation is a circular shift along the angle, found by
correlation against every candidate entry at once (`PolarSpectra`). The
magnitude cannot tell a turn of 180 degrees, so both are tried
(`register`) and the better least-squares match is kept; a robot with
rotational symmetry matches as well at any of its equivalent angles, which
is all the depth needs. The shift then comes from the peak of the windowed
cross-correlation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "N_ANGLES",
    "PolarSpectra",
    "Pose2D",
    "affine",
    "correlation_shift",
    "disc_mask",
    "fit_gain",
    "matrix",
    "pose_of",
    "unwarp",
    "warp",
]

#: Angle bins of the polar spectra (1 degree each).
N_ANGLES = 360


@dataclass(frozen=True)
class Pose2D:
    """An in-plane pose: the reference patch turned by ``angle_deg`` (counter-clockwise as
    displayed) about its centre, then shifted by (``dy``, ``dx``) px."""

    angle_deg: float = 0.0
    dy: float = 0.0
    dx: float = 0.0


def affine(size: int, pose: Pose2D) -> np.ndarray:
    """The (2, 3) forward map of `Pose2D` for a ``size`` px patch (OpenCV's convention)."""
    c = (size - 1) / 2.0
    m = cv2.getRotationMatrix2D((c, c), pose.angle_deg, 1.0)
    m[0, 2] += pose.dx
    m[1, 2] += pose.dy
    return m


def matrix(size: int, pose: Pose2D) -> np.ndarray:
    """`affine` as a (3, 3) matrix."""
    return np.vstack([affine(size, pose), [0.0, 0.0, 1.0]])


def pose_of(size: int, m: np.ndarray) -> Pose2D:
    """The `Pose2D` of a (3, 3) or (2, 3) forward map of a turn and a shift."""
    angle = math.degrees(math.atan2(float(m[0, 1]), float(m[0, 0])))
    base = affine(size, Pose2D(angle))
    return Pose2D(angle, float(m[1, 2] - base[1, 2]), float(m[0, 2] - base[0, 2]))


def unwarp(image: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``image`` sampled at ``m @ x`` for every pixel x (cubic, edges replicated): a frame patch
    brought into the reference's coordinates by the forward map ``m`` (3, 3)."""
    size = image.shape[0]
    return cv2.warpAffine(
        image,
        m[:2],
        (size, size),
        flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def warp(image: np.ndarray, pose: Pose2D) -> np.ndarray:
    """A (P, P) patch moved by ``pose`` (cubic, edges replicated), float32."""
    size = image.shape[0]
    return cv2.warpAffine(
        image,
        affine(size, pose),
        (size, size),
        flags=cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_REPLICATE,
    )


def disc_mask(size: int) -> np.ndarray:
    """(P, P) bool: the disc inscribed in the patch, less 2 px, the part every turn keeps."""
    r = np.arange(size) - (size - 1) / 2.0
    return np.hypot(r[:, None], r[None, :]) <= size / 2.0 - 2.0


def fit_gain(values: np.ndarray, model: np.ndarray) -> tuple[float, float, float]:
    """Least-squares gain and offset of ``model`` to ``values`` (both (N,)): (gain, offset, SSR)."""
    m_mean, v_mean = float(model.mean()), float(values.mean())
    dm = model - m_mean
    dv = values - v_mean
    smm = float(dm @ dm)
    gain = float(dm @ dv) / smm if smm > 0 else 0.0
    ssr = float(dv @ dv) - gain * float(dm @ dv)
    return gain, v_mean - gain * m_mean, max(ssr, 0.0)


class PolarSpectra:
    """Polar magnitude spectra of reference entries, for rotation by correlation.

    Parameters
    ----------
    entries : (K, P, P) float
        Reference patches.
    background : float
        Their background level (subtracted before the spectrum).
    """

    def __init__(self, entries: np.ndarray, background: float) -> None:
        self.size = int(entries.shape[-1])
        self.background = float(background)
        self.window = cv2.createHanningWindow((self.size, self.size), cv2.CV_32F)
        self.radii = slice(2, max(3, self.size // 4))
        polar = np.stack([self.polar(e) for e in entries])
        self._spectra = np.conj(np.fft.rfft(polar, axis=-1))

    def polar(self, patch: np.ndarray) -> np.ndarray:
        """(R, N_ANGLES) normalised polar magnitude spectrum of one (P, P) patch."""
        f = np.fft.fftshift(np.abs(np.fft.fft2((patch - self.background) * self.window)))
        c = self.size / 2.0
        p = cv2.warpPolar(
            np.sqrt(f).astype(np.float32),
            (self.size // 2, N_ANGLES),
            (c, c),
            c,
            cv2.INTER_LINEAR + cv2.WARP_POLAR_LINEAR,
        ).T[self.radii]
        p = p - p.mean(axis=1, keepdims=True)
        norm = float(np.sqrt((p * p).sum()))
        return p / norm if norm > 0 else p

    def best_turn(self, patch: np.ndarray, candidates: np.ndarray) -> tuple[int, float]:
        """The candidate entry whose spectrum best matches the patch, and its turn (degrees).

        The turn is modulo 180 degrees, refined parabolically between angle bins.
        """
        f = np.fft.rfft(self.polar(patch), axis=-1)
        corr = np.fft.irfft((f[None] * self._spectra[candidates]).sum(axis=1), n=N_ANGLES)
        k, lag = np.unravel_index(int(np.argmax(corr)), corr.shape)
        row = corr[k]
        a, b, c = row[(lag - 1) % N_ANGLES], row[lag], row[(lag + 1) % N_ANGLES]
        denom = a - 2 * b + c
        frac = 0.5 * (a - c) / denom if denom < 0 else 0.0
        # warpPolar's angle runs clockwise as displayed: a turn of +t moves the spectrum by -t
        turn = -(float(lag) + float(np.clip(frac, -0.5, 0.5))) * 360.0 / N_ANGLES
        return int(candidates[k]), math.remainder(turn, 360.0)

    def shift(self, model: np.ndarray, patch: np.ndarray) -> tuple[float, float]:
        """(dy, dx) px by which ``patch`` is ``model`` shifted (`correlation_shift`)."""
        return correlation_shift(model - self.background, patch - self.background, self.window)


def _vertex(lo: float, mid: float, hi: float) -> float:
    denom = lo - 2 * mid + hi
    return float(np.clip(0.5 * (lo - hi) / denom, -0.5, 0.5)) if denom < 0 else 0.0


def correlation_shift(
    a: np.ndarray, b: np.ndarray, window: np.ndarray, max_shift: int | None = None
) -> tuple[float, float]:
    """(dy, dx) px by which (H, W) image ``b`` is ``a`` shifted: the peak of their windowed
    cross-correlation (within ``max_shift`` px along each axis when given), refined by a
    parabola through its neighbours along each axis.

    Plain correlation rather than phase correlation: whitening the spectrum
    lifts the noise of a faint, defocused robot above its signal.
    """
    fa = np.fft.rfft2(a * window)
    fb = np.fft.rfft2(b * window)
    corr = np.fft.irfft2(fb * np.conj(fa), s=a.shape)
    n0, n1 = corr.shape
    if max_shift is None:
        peak = np.unravel_index(int(np.argmax(corr)), corr.shape)
        r, c = int(peak[0]), int(peak[1])
    else:
        lags = np.arange(-max_shift, max_shift + 1)
        near = corr[np.ix_(lags % n0, lags % n1)]
        i, j = np.unravel_index(int(np.argmax(near)), near.shape)
        r, c = int(lags[i] % n0), int(lags[j] % n1)
    fr = _vertex(corr[(r - 1) % n0, c], corr[r, c], corr[(r + 1) % n0, c])
    fc = _vertex(corr[r, (c - 1) % n1], corr[r, c], corr[r, (c + 1) % n1])
    return float(math.remainder(r + fr, n0)), float(math.remainder(c + fc, n1))
