"""Depth of one frame from a z-stack reference: registration, misfit per entry, Gauss-Newton.

The model is ``F(M x) = g * R(z)(x) + o``: the frame's patch ``F`` seen
through the in-plane map ``M`` (turn and shift, `Pose2D`) equals the
reference at depth ``z`` (cubic Hermite between entries, from their values
and z-slopes) with a gain ``g`` and offset ``o`` (lamp, exposure).
`refine_patch` finds ``M`` by `PolarSpectra` and phase correlation, the
misfit (least-squares residual, gain and offset fitted per entry) of the
entries near the start, its parabolic minimum between entries, then fits
turn, shift, depth, gain and offset together by Gauss-Newton (inverse
compositional: the pose derivatives come from the reference's gradients).
The depth's sigma is the chi-square curvature of the misfit with the other
parameters free, ``sigma_z^2 = 2 s^2 / (d^2 SSR / dz^2)``, with correlated noise
in the sandwich form ``(A^T A)^-1 A^T C A (A^T A)^-1`` (``C`` from the
stack's measured noise correlation); the noise ``s`` is the stack's for
the noise's part, the residual's (never below it) for the reported sigma.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from microdepth.reference._meta import ReferenceMeta
from microdepth.reference._register import (
    PolarSpectra,
    Pose2D,
    disc_mask,
    fit_gain,
    matrix,
    pose_of,
    unwarp,
    warp,
)

__all__ = ["Fit", "Refinement", "StackSampler", "parabola_min", "refine_patch"]

#: Gauss-Newton iterations at most, and the depth change (in steps) that ends them.
MAX_ITER = 5
TOL_STEPS = 2e-3


@dataclass(frozen=True)
class Refinement:
    """The refined depth of one frame.

    Attributes
    ----------
    depth_um, sigma_um : float
        The refined depth and its standard deviation (the noise's part and
        the table's floor in quadrature); the start's own when not ``refined``.
    refined : bool
        Whether the match was good enough to replace the start.
    chi2 : float
        Residual variance over the variance the stack's noise explains (about
        1 for a good match, NaN when there was no match).
    r2 : float
        Fraction of the patch's variance the model explains.
    pose : Pose2D
        Turn and shift (working px) of the reference onto the frame's patch.
    sigma_noise_um : float
        The part of the sigma the frame's noise explains: the chi-square
        curvature alone (NaN when not refined).
    detail : str
        Why the frame was not refined ("" when it was).
    """

    depth_um: float
    sigma_um: float
    refined: bool
    chi2: float = math.nan
    r2: float = math.nan
    pose: Pose2D = field(default_factory=Pose2D)
    detail: str = ""
    sigma_noise_um: float = math.nan


@dataclass(frozen=True)
class Fit:
    """The Gauss-Newton result on one patch: depth, pose, gain, offset, SSR, pixels, and
    ``sigma_um``, the depth's sigma per unit of per-pixel noise std (gray)."""

    z_um: float
    pose: Pose2D
    gain: float
    offset: float
    ssr: float
    sigma_um: float
    n: int
    ok: bool


def _clamp(x: float, lo: float, hi: float) -> float:
    """``x`` limited to [lo, hi] (a float; NaN stays NaN)."""
    return lo if x < lo else hi if x > hi else x


def inverse(m: np.ndarray) -> np.ndarray:
    """The inverse of a (3, 3) affine map."""
    out = np.eye(3)
    out[:2] = cv2.invertAffineTransform(m[:2])
    return out


def parabola_min(y: np.ndarray, k: int) -> float:
    """Fractional index of the minimum of the parabola through y[k-1], y[k], y[k+1]."""
    if k <= 0 or k >= y.size - 1:
        return float(k)
    a, b, c = float(y[k - 1]), float(y[k]), float(y[k + 1])
    denom = a - 2 * b + c
    return k + (_clamp(0.5 * (a - c) / denom, -0.5, 0.5) if denom > 0 else 0.0)


class StackSampler:
    """A reference's entries with the model and the fits of `refine_patch`."""

    def __init__(self, entries: np.ndarray, slopes: np.ndarray, meta: ReferenceMeta) -> None:
        self.entries = np.ascontiguousarray(entries, np.float32)
        self.slopes = np.ascontiguousarray(slopes, np.float32)
        self.meta = meta
        size = meta.patch_px
        self.mask = disc_mask(size)
        self.polar = PolarSpectra(self.entries, meta.background)
        r = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
        self._rows = np.broadcast_to(r[:, None], (size, size))[self.mask]
        self._cols = np.broadcast_to(r[None, :], (size, size))[self.mask]
        self.acf = np.asarray(meta.noise_acf, np.float32).reshape(7, 7)
        flat = self.entries[:, self.mask].astype(np.float64)
        self._centred = flat - flat.mean(axis=1, keepdims=True)
        self._norms = np.maximum((self._centred**2).sum(axis=1), 1e-30)
        # the model is linear in entries and slopes: their values and gradients on the
        # mask, (K, N) each, so a depth's model and its columns are sums of rows
        self._flat = {name: self._on_mask(name) for name in ("r", "s", "ry", "rx", "sy", "sx")}

    def _on_mask(self, name: str) -> np.ndarray:
        """(K, N) float64 rows on the mask: entries "r", slopes "s", their y/x gradients."""
        base = self.entries if name[0] == "r" else self.slopes
        if len(name) > 1:
            base = np.gradient(base, axis=1 if name[1] == "y" else 2)
        return np.ascontiguousarray(base[:, self.mask], np.float64)

    def hermite(self, z_um: float) -> tuple[int, np.ndarray, np.ndarray]:
        """Entry ``k`` below ``z_um`` and the cubic Hermite weights of entries k, k+1 and their
        slopes (4,) for the value and (4,) for the z-slope (per um) there."""
        m = self.meta
        u_all = (z_um - m.z0_um) / m.z_step_um
        k = min(max(math.floor(u_all), 0), m.n_entries - 2)
        u, h = u_all - k, m.z_step_um
        u2, u3 = u * u, u * u * u
        h00, h01 = 2 * u3 - 3 * u2 + 1, 3 * u2 - 2 * u3
        value = np.array([h00, h01, (u3 - 2 * u2 + u) * h, (u3 - u2) * h])
        d00 = (6 * u2 - 6 * u) / h
        slope = np.array([d00, -d00, 3 * u2 - 4 * u + 1, 3 * u2 - 2 * u])
        return k, value, slope

    def _mix(self, kind: str, k: int, w: np.ndarray) -> np.ndarray:
        """Weights ``w`` (4,) on rows k, k+1 of "" (values) or "y"/"x" (gradients), (N,)."""
        r, s = self._flat["r" + kind], self._flat["s" + kind]
        return w[0] * r[k] + w[1] * r[k + 1] + w[2] * s[k] + w[3] * s[k + 1]

    def at(self, z_um: float) -> tuple[np.ndarray, np.ndarray]:
        """The reference and its z-slope at ``z_um`` on the mask (cubic Hermite), (N,) each."""
        k, wv, ws = self.hermite(z_um)
        return self._mix("", k, wv), self._mix("", k, ws)

    def misfits(self, patch: np.ndarray, m: np.ndarray, ks: np.ndarray) -> np.ndarray:
        """SSR of the patch seen through ``m`` against entries ``ks``, gain and offset fitted,
        over the patch's own sum of squares there (inf when it is flat)."""
        v = unwarp(patch, m)[self.mask].astype(np.float64)
        dv = v - v.mean()
        sst = float(dv @ dv)
        if not sst > 0:
            return np.full(ks.size, np.inf)
        # gain and offset per entry in one product: SSR = |dv|^2 - (e . dv)^2 / |e|^2
        rows = slice(int(ks[0]), int(ks[-1]) + 1) if _contiguous(ks) else ks
        c = self._centred[rows] @ dv
        return np.clip(sst - c * c / self._norms[rows], 0.0, None) / sst

    def register(self, patch: np.ndarray, ks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (3, 3) forward map of the reference onto the patch and the misfits of the
        entries ``ks`` through it.

        The turn comes from the entry whose spectrum matches best; of the two
        turns the spectra cannot tell apart (180 degrees apart), the one whose
        least misfit over ``ks`` is lower.
        """
        k, turn = self.polar.best_turn(patch, ks)
        best: tuple[np.ndarray, np.ndarray] | None = None
        for angle in (turn, math.remainder(turn + 180.0, 360.0)):
            dy, dx = self.polar.shift(warp(self.entries[k], Pose2D(angle)), patch)
            if max(abs(dy), abs(dx)) > self.meta.patch_px / 4:
                continue  # not this turn: the robot is never that far from its centroid
            m = matrix(self.meta.patch_px, Pose2D(angle, dy, dx))
            ssr = self.misfits(patch, m, ks)
            if best is None or ssr.min() < best[1].min():
                best = (m, ssr)
        if best is None:  # neither turn placed the robot: keep the centroid's place
            m = matrix(self.meta.patch_px, Pose2D(turn))
            best = (m, self.misfits(patch, m, ks))
        return best

    def correlated(self, weights: np.ndarray) -> float:
        """``w^T C w`` for weights ``w`` (N,) on the mask and the noise correlation C."""
        img = np.zeros(self.mask.shape, np.float32)
        img[self.mask] = weights
        blurred = cv2.filter2D(img, -1, self.acf, borderType=cv2.BORDER_CONSTANT)
        return float(weights @ blurred[self.mask].astype(np.float64))

    def columns(self, z_um: float, gain: float) -> np.ndarray:
        """(N, 6) linearised model on the mask: R(z), 1, and gain times d/dy, d/dx,
        d/dangle (per degree) of a small map of the reference, and d/dz (per um)."""
        k, wv, ws = self.hermite(z_um)
        gy, gx = self._mix("y", k, wv), self._mix("x", k, wv)
        cols = np.empty((gx.size, 6))
        cols[:, 0] = self._mix("", k, wv)
        cols[:, 1] = 1.0
        cols[:, 2], cols[:, 3] = gain * gy, gain * gx
        cols[:, 4] = (gx * self._rows - gy * self._cols) * (gain * math.pi / 180.0)
        cols[:, 5] = gain * self._mix("", k, ws)
        return cols


def _contiguous(ks: np.ndarray) -> bool:
    """Whether the indices ``ks`` are a run of consecutive entries."""
    if ks.size == 0 or int(ks[-1]) - int(ks[0]) != ks.size - 1:
        return False
    return bool(np.all(np.diff(ks) == 1))


def _solve(a: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Least-squares coefficients of ``a`` (N, 6) for ``v`` and the inverse normal matrix."""
    try:
        inv = np.linalg.inv(a.T @ a)
    except np.linalg.LinAlgError:
        return None
    return inv @ (a.T @ v), inv


def gauss_newton(sampler: StackSampler, patch: np.ndarray, m0: np.ndarray, z_um: float) -> Fit:
    """Fit turn, shift, depth, gain and offset to ``patch``; sigma from the curvature."""
    meta = sampler.meta
    size, step = meta.patch_px, meta.z_step_um
    m, gain, solved, last = m0.copy(), 1.0, None, False
    for it in range(MAX_ITER + 1):
        v = unwarp(patch, m)[sampler.mask].astype(np.float64)
        gain = fit_gain(v, sampler.at(z_um)[0])[0]
        if not gain > 0:
            break
        a = sampler.columns(z_um, gain)
        solved = _solve(a, v)
        if solved is None or last or it == MAX_ITER:
            break
        coef = solved[0]
        dy, dx = _clamp(float(coef[2]), -2, 2), _clamp(float(coef[3]), -2, 2)
        da = _clamp(float(coef[4]), -5, 5)
        dz = _clamp(float(coef[5]), -step, step)
        m = m @ inverse(matrix(size, Pose2D(da, dy, dx)))
        z_um = _clamp(z_um + dz, meta.z0_um, meta.z_max_um)
        # converged: one more pass gives the residual and curvature at the end
        last = abs(dz) < TOL_STEPS * step and abs(dx) + abs(dy) < 0.01
    if solved is None or not gain > 0:
        return Fit(z_um, pose_of(size, m), gain, 0.0, math.inf, math.inf, 0, False)
    coef, inv = solved
    resid = v - a @ coef
    ssr = float(resid @ resid)
    # chi-square curvature with the others free, (A^T A)^-1_zz = 2 / (d^2 SSR / dz^2),
    # in the sandwich that correlated noise needs: (A^T A)^-1 A^T C A (A^T A)^-1
    row = inv[5] @ a.T
    sigma = math.sqrt(max(sampler.correlated(row), 0.0))
    return Fit(z_um, pose_of(size, m), gain, float(coef[1]), ssr, sigma, v.size, True)


def candidates(meta: ReferenceMeta, start_um: float | None, search_um: float) -> np.ndarray:
    """Entries within ``search_um`` of the start (at least 3 on each side); all without one."""
    if start_um is None:
        return np.arange(meta.n_entries)
    k = (start_um - meta.z0_um) / meta.z_step_um
    reach = max(3.0, search_um / meta.z_step_um)
    lo = int(_clamp(math.floor(k - reach), 0, meta.n_entries - 1))
    hi = int(_clamp(math.ceil(k + reach), 0, meta.n_entries - 1))
    return np.arange(lo, hi + 1)


def refine_patch(
    sampler: StackSampler, patch: np.ndarray, start_um: float | None, search_um: float
) -> tuple[Fit, float, float, float]:
    """The fit of one (P, P) patch, its chi-square, its explained variance fraction and the
    per-pixel noise std the stack predicts for it (gray)."""
    meta = sampler.meta
    ks = candidates(meta, start_um, search_um)
    m, ssr = sampler.register(patch, ks)
    v = unwarp(patch, m)[sampler.mask].astype(np.float64)
    j = int(np.argmin(ssr))
    z = meta.z0_um + meta.z_step_um * (ks[0] + parabola_min(ssr, j))
    fit = gauss_newton(sampler, patch, m, z)
    sst = float(((v - v.mean()) ** 2).sum())
    expected = (fit.gain * meta.noise) ** 2 * (1.0 + meta.smoothed_gain)
    chi2 = fit.ssr / max(fit.n - 6, 1) / expected if expected > 0 else math.inf
    r2 = 1.0 - fit.ssr / sst if sst > 0 else math.nan
    # the frame's own noise: the reference's is the same for every frame at one depth
    return fit, chi2, r2, fit.gain * meta.noise
