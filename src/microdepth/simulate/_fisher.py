"""Fisher information and Cramer-Rao bounds of images whose pixels are noisy independently.

The machinery under `microdepth.simulate.depth_crlb`, for any mean-image
function: a camera pixel's noise (`PixelNoise`: shot noise, read noise,
rounding, clipping to the gray-level range), the Jacobian of a mean image by
central differences (`central_difference`, `central_jacobian`; differences at
the level of floating-point rounding count as 0, see `ROUNDING_EPS`), the
Fisher matrix of a frame (`fisher_matrix`, `fisher_information`), the same after an area resize of
the frame (`resize_weights`, `binned_fisher`), and the bounds it gives on one
parameter with the others known or unknown (`crlb`).

Intensities are in digital numbers (DN) on the 8-bit scale (a 16-bit camera
holds the 8-bit scale times 257; the information does not depend on the
scale), photons are photo-electrons.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from scipy.special import erfcx, ndtr

from microdepth._errors import ConfigError
from microdepth.physics.preprocess import resize
from microdepth.simulate._camera import Camera

__all__ = [
    "ROUNDING_EPS",
    "PixelNoise",
    "binned_fisher",
    "central_difference",
    "central_jacobian",
    "crlb",
    "fisher_information",
    "fisher_matrix",
    "resize_weights",
]

#: A mean image of parameters: theta (P,) -> (...) array.
MeanFn = Callable[[np.ndarray], np.ndarray]
#: The noise variance of each pixel of a mean image: (...) -> (...).
VarianceFn = Callable[[np.ndarray], np.ndarray]

#: Largest difference of two computed frames, in machine epsilons (of the frames' dtype)
#: times the frames' largest absolute value, that `central_difference` takes for
#: rounding and sets to 0. A frame computed through FFTs carries rounding errors of a
#: few epsilons of its largest value wherever it is (a frame that does not depend on a
#: parameter at all, such as a robot of the medium's own index, differs by up to 2 of
#: them between the two steps on the CPUs tried); 16 leaves a margin of 8. A pixel
#: whose derivative is set to 0 had one below ``f = ROUNDING_EPS * eps * max|I| /
#: (2 step)`` and would have added less than ``f^2 / var`` to the Fisher information:
#: the floor moves the bounds of the simulator's robots (dumbbell, cross4 at -10 to
#: 10 um, default steps) by less than 1e-5 of their value.
ROUNDING_EPS = 16.0

#: Ridge added to the covariance of resized pixels, relative to their mean variance.
RIDGE = 1e-10

_SQRT_2_OVER_PI = math.sqrt(2.0 / math.pi)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _pdf(t: np.ndarray) -> np.ndarray:
    return _INV_SQRT_2PI * np.exp(-0.5 * t * t)


@dataclass(frozen=True)
class PixelNoise:
    """The noise of one camera pixel, in 8-bit DN.

    A pixel of mean ``m`` DN collects ``m * photons_per_dn`` photo-electrons
    (Poisson: variance ``m / photons_per_dn`` DN^2), adds Gaussian read noise
    and the rounding to whole gray levels (uniform, ``quantisation_dn2``), and
    is clipped to ``[0, max_dn]``. The camera of the simulator
    (`Camera.expose`) draws exactly this noise, Gaussian with the Poisson
    variance.

    Parameters
    ----------
    photons_per_dn : float
        Photo-electrons per DN (the camera's ``gain_e_per_dn``).
    read_noise_dn : float
        Standard deviation of the read noise, DN.
    quantisation_dn2 : float
        Variance of the rounding, DN^2: 1/12 for 8 bits, 1 / (12 * 257^2) for 16.
    max_dn : float or None
        Top of the gray-level range, where the camera clips; None: no clipping
        (nor at 0).
    """

    photons_per_dn: float
    read_noise_dn: float = 0.0
    quantisation_dn2: float = 1.0 / 12.0
    max_dn: float | None = 255.0

    def __post_init__(self) -> None:
        if not (self.photons_per_dn > 0 and math.isfinite(self.photons_per_dn)):
            raise ConfigError(f"photons_per_dn must be positive, got {self.photons_per_dn}")
        if self.read_noise_dn < 0 or self.quantisation_dn2 < 0:
            raise ConfigError("read_noise_dn and quantisation_dn2 must be >= 0")

    @classmethod
    def from_camera(cls, camera: Camera, photons_per_pixel: float | None = None) -> PixelNoise:
        """The noise of ``camera``'s pixels.

        Parameters
        ----------
        camera : Camera
        photons_per_pixel : float, optional
            Photo-electrons of a pixel at the background level; sets
            ``photons_per_dn = photons_per_pixel / camera.background_dn`` in place
            of the camera's ``gain_e_per_dn`` (the gray levels stay those of the
            camera, so the same intensities clip). The read noise stays
            ``camera.read_noise_e`` electrons.
        """
        gain = camera.gain_e_per_dn
        if photons_per_pixel is not None:
            if not (photons_per_pixel > 0 and math.isfinite(photons_per_pixel)):
                raise ConfigError(f"photons_per_pixel must be positive, got {photons_per_pixel}")
            gain = photons_per_pixel / camera.background_dn
        step = 1.0 if camera.bit_depth == 8 else 1.0 / 257.0
        return cls(gain, camera.read_noise_e / gain, step * step / 12.0, 255.0)

    def variance(self, mean_dn: np.ndarray) -> np.ndarray:
        """Variance (DN^2) of a pixel of mean ``mean_dn`` (DN) before clipping, same shape."""
        m = np.maximum(np.asarray(mean_dn, np.float64), 0.0)
        return m / self.photons_per_dn + (self.read_noise_dn**2 + self.quantisation_dn2)

    def _standardised(self, mean_dn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sigma, a, b): the noise and the clip levels in units of it from the mean."""
        m = np.asarray(mean_dn, np.float64)
        sigma = np.sqrt(self.variance(m))
        safe = np.where(sigma > 0, sigma, 1.0)
        top = np.inf if self.max_dn is None else self.max_dn
        bottom = -np.inf if self.max_dn is None else 0.0
        return sigma, (top - m) / safe, (bottom - m) / safe

    def effective_variance(self, mean_dn: np.ndarray) -> np.ndarray:
        """Variance whose inverse is the Fisher information of the clipped pixel's mean.

        For Gaussian noise of standard deviation s clipped at the levels a and
        b standard deviations away from the mean (a censored normal), the
        information on the mean is ``c / s^2`` with
        ``c = [Phi(t) - t phi(t)]_b^a + phi(a)^2 / (1 - Phi(a)) + phi(b)^2 / Phi(b)``:
        1 far from the clip levels, 0 for a pixel saturated many s deep. This
        returns ``s^2 / c`` (DN^2; inf where c = 0), so that the information
        of the frame is that of `fisher_matrix`.
        """
        sigma, a, b = self._standardised(mean_dn)
        if self.max_dn is None:
            return sigma * sigma
        inner = (ndtr(a) - a * _pdf(a)) - (ndtr(b) - b * _pdf(b))
        # phi(x)^2 / (1 - Phi(x)) written through erfcx, finite for every x
        above = _pdf(a) * (_SQRT_2_OVER_PI / erfcx(a / math.sqrt(2.0)))
        below = _pdf(b) * (_SQRT_2_OVER_PI / erfcx(-b / math.sqrt(2.0)))
        c = np.clip(inner + above + below, 0.0, 1.0)
        with np.errstate(divide="ignore"):
            return np.where(c > 0, sigma * sigma / c, np.inf)

    def clipped_response(self, mean_dn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How the clipped pixel's mean follows the unclipped one, and its variance.

        Returns
        -------
        slope : ndarray, the shape of ``mean_dn``
            d E[clip(X)] / d mean = P(X inside the range), in [0, 1].
        variance : ndarray, the shape of ``mean_dn``
            Var[clip(X)], DN^2.
        """
        sigma, a, b = self._standardised(mean_dn)
        if self.max_dn is None:
            return np.ones_like(sigma), sigma * sigma
        upper, lower = 1.0 - ndtr(a), ndtr(b)
        slope = ndtr(a) - lower
        pa, pb = _pdf(a), _pdf(b)
        # moments of (clip(X) - mean) / sigma, with a * 0 = 0 at infinite levels
        ta = np.where(np.isfinite(a), a, 0.0)
        tb = np.where(np.isfinite(b), b, 0.0)
        first = (pb - pa) + ta * upper + tb * lower
        second = slope + tb * pb - ta * pa + ta * ta * upper + tb * tb * lower
        return slope, sigma * sigma * np.maximum(second - first * first, 0.0)


def central_difference(
    plus: np.ndarray,
    minus: np.ndarray,
    step: float,
    *,
    axes: tuple[int, ...] | None = None,
) -> np.ndarray:
    """Derivative ``(plus - minus) / (2 step)`` with the differences of rounding set to 0.

    A difference no larger than ``ROUNDING_EPS * eps * max(|plus|, |minus|)``
    (``eps`` of the inputs' floating dtype, e.g. 1.2e-7 for float32; 0 for
    integers; the maximum over ``axes``, one frame) is below what the
    computation of the frames can resolve, and counts as no dependence at all:
    the derivative there is 0 (exactly), so that a frame which does not
    depend on the parameter gives a Fisher information of 0 and an infinite
    bound on every machine, whatever its FFT's rounding.

    Parameters
    ----------
    plus, minus : (...) float ndarray
        The mean image at ``theta + step`` and ``theta - step``, as computed.
    step : float
        The step, > 0, in the parameter's unit.
    axes : tuple of int, optional
        Axes of one frame, over which the largest value is taken (default:
        all axes: the arrays are one frame).

    Returns
    -------
    (...) float64 ndarray
        The derivative, per unit of the parameter.
    """
    p, m = np.asarray(plus), np.asarray(minus)
    dtype = np.result_type(p, m)
    eps = float(np.finfo(dtype).eps) if np.issubdtype(dtype, np.floating) else 0.0
    p64, m64 = p.astype(np.float64), m.astype(np.float64)
    top = np.maximum(np.max(np.abs(p64), axis=axes, keepdims=True),
                     np.max(np.abs(m64), axis=axes, keepdims=True))  # fmt: skip
    diff = p64 - m64
    diff = np.where(np.abs(diff) <= ROUNDING_EPS * eps * top, 0.0, diff)
    return diff / (2.0 * step)


def central_jacobian(
    mean_fn: MeanFn, theta: Sequence[float] | np.ndarray, steps: Sequence[float] | np.ndarray
) -> np.ndarray:
    """Derivatives of a mean image by central differences.

    Parameters
    ----------
    mean_fn : callable
        theta (P,) float64 -> mean image, any shape (...).
    theta : (P,) float
    steps : (P,) float
        Step of each parameter, in its own unit (> 0).

    Returns
    -------
    (P, ...) float64 ndarray
        ``(mean_fn(theta + h_i e_i) - mean_fn(theta - h_i e_i)) / (2 h_i)``,
        0 where the difference is rounding (`central_difference`: no more than
        ``ROUNDING_EPS`` epsilons of the mean image's dtype times its largest value).
    """
    t = np.asarray(theta, np.float64)
    h = np.asarray(steps, np.float64)
    if t.ndim != 1 or h.shape != t.shape:
        raise ConfigError(f"theta and steps must be 1-D of one length, got {t.shape}, {h.shape}")
    if not np.all(h > 0):
        raise ConfigError(f"steps must be positive, got {h}")
    rows = []
    for i in range(t.size):
        e = np.zeros_like(t)
        e[i] = h[i]
        rows.append(central_difference(mean_fn(t + e), mean_fn(t - e), float(h[i])))
    return np.stack(rows)


def fisher_matrix(jacobian: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Fisher matrix of a frame of independent pixels.

    Parameters
    ----------
    jacobian : (P, ...) float ndarray
        d mean / d theta_i of every pixel, DN per unit of theta_i.
    variance : (...) float ndarray
        Noise variance of every pixel, DN^2; pixels with a variance of 0 or inf
        carry no information.

    Returns
    -------
    (P, P) float64 ndarray
        ``I_ij = sum_p J_ip J_jp / var_p``, in 1 / (unit_i unit_j).

    Notes
    -----
    For Poisson noise (variance = mean, in photons) this is the exact Fisher
    information; for Gaussian noise it leaves out the information in the
    variance's own dependence on theta, which for shot noise is a fraction
    1 / (2 x photons) of the rest.
    """
    j = np.asarray(jacobian, np.float64)
    v = np.asarray(variance, np.float64)
    if j.shape[1:] != v.shape:
        raise ConfigError(f"jacobian {j.shape} and variance {v.shape} do not match")
    ok = np.isfinite(v) & (v > 0)
    weight = np.divide(1.0, v, out=np.zeros_like(v), where=ok)
    flat = j.reshape(j.shape[0], -1)
    return (flat * weight.reshape(1, -1)) @ flat.T


def fisher_information(
    mean_fn: MeanFn,
    theta: Sequence[float] | np.ndarray,
    variance_fn: VarianceFn,
    steps: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Fisher matrix (P, P) of the frame ``mean_fn(theta)`` with noise ``variance_fn(mean)``.

    Derivatives by `central_jacobian` with ``steps``; the variance is taken at
    ``theta`` (see `fisher_matrix`).
    """
    mean = np.asarray(mean_fn(np.asarray(theta, np.float64)), np.float64)
    return fisher_matrix(central_jacobian(mean_fn, theta, steps), variance_fn(mean))


def crlb(
    fisher: np.ndarray, index: int = 0, *, rcond: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """Cramer-Rao bounds on parameter ``index`` from Fisher matrices.

    Parameters
    ----------
    fisher : (..., P, P) float ndarray
    index : int
        The parameter bounded.
    rcond : float
        Relative cut-off of the pseudo-inverse of the other parameters' block;
        a parameter the frame says nothing about then leaves the bound alone.

    Returns
    -------
    known : (...) float64 ndarray
        ``1 / sqrt(I_kk)``: the others known. inf where ``I_kk = 0``.
    full : (...) float64 ndarray
        ``sqrt((I^-1)_kk)``: the others unknown, >= ``known``; inf where the
        parameter cannot be told apart from the others.
    """
    f = np.asarray(fisher, np.float64)
    p = f.shape[-1]
    if f.shape[-2:] != (p, p) or not 0 <= index < p:
        raise ConfigError(f"fisher must be (..., P, P) with 0 <= index < P, got {f.shape}")
    flat = f.reshape(-1, p, p)
    known = np.full(flat.shape[0], np.inf)
    full = np.full(flat.shape[0], np.inf)
    others = [i for i in range(p) if i != index]
    for n, m in enumerate(flat):
        d = np.sqrt(np.clip(np.diag(m), 0.0, None))
        if not d[index] > 0:
            continue
        known[n] = 1.0 / d[index]
        if not others:
            full[n] = known[n]
            continue
        # correlations, so that the parameters' units do not matter
        scale = np.where(d > 0, d, 1.0)
        c = m / np.outer(scale, scale)
        c_zn = c[index, others]
        left = 1.0 - float(c_zn @ np.linalg.pinv(c[np.ix_(others, others)], rcond=rcond) @ c_zn)
        full[n] = known[n] / math.sqrt(left) if left > 1e-12 else np.inf
        full[n] = max(full[n], known[n])
    return known.reshape(f.shape[:-2]), full.reshape(f.shape[:-2])


@functools.lru_cache(maxsize=8)
def resize_weights(size_in: int, size_out: int) -> np.ndarray:
    """The matrix A of `physics.preprocess.resize` from ``size_in`` to ``size_out`` pixels.

    The resize (area averaging when shrinking, bilinear when growing) is
    linear and separable, ``resize(X) = A X A^T``; column j of A is read off
    the resize of the image whose row j is 1, everything else 0 (each row of
    A sums to 1). Read-only (size_out, size_in) float64 ndarray.
    """
    if size_in < 1 or size_out < 1:
        raise ConfigError(f"resize sizes must be positive, got {size_in} -> {size_out}")
    cols = np.empty((size_out, size_in), np.float64)
    basis = np.zeros((size_in, size_in), np.float32)
    for j in range(size_in):
        basis[j] = 1.0
        cols[:, j] = np.asarray(resize(basis, size_out), np.float64)[:, 0]
        basis[j] = 0.0
    cols[np.abs(cols) < 1e-7] = 0.0  # float32 dust where a pixel has no share
    cols.flags.writeable = False
    return cols


@functools.lru_cache(maxsize=8)
def _pair_weights(size_in: int, size_out: int) -> scipy.sparse.csr_matrix:
    """The sparse (size_out^2, size_in^2) A x A of `resize_weights`, on flattened frames."""
    sparse_a = scipy.sparse.csr_matrix(resize_weights(size_in, size_out))
    return scipy.sparse.kron(sparse_a, sparse_a, format="csr")


def binned_fisher(jacobian: np.ndarray, variance: np.ndarray, size_out: int) -> np.ndarray:
    """Fisher matrix of a frame of independent pixels after `microdepth.physics.preprocess.resize`.

    Parameters
    ----------
    jacobian : (P, H, H) float ndarray
        d mean / d theta_i of the full-resolution pixels.
    variance : (H, H) float ndarray
        Their noise variances (0 for pixels without noise or information,
        such as padding).
    size_out : int
        Side of the resized frame.

    Returns
    -------
    (P, P) float64 ndarray
        ``J_b^T S^-1 J_b`` with ``J_b = A J A^T`` (A = `resize_weights`) and
        ``S = (A x A) diag(var) (A x A)^T`` the covariance of the resized
        pixels. A resized pixel is a weighted mean of the pixels it covers (its
        mean the weighted mean, its variance the sum of squared weights times
        the variances: the mean variance over the number of pixels averaged,
        for equal weights); where the factor is not an integer, neighbours
        share source pixels and S holds those covariances (plus a ridge of
        ``RIDGE`` times its mean variance, which keeps it invertible). With locally
        constant means over each block of an integer factor the information
        equals that of the full frame; it never exceeds it.
    """
    j = np.asarray(jacobian, np.float64)
    v = np.asarray(variance, np.float64)
    if j.ndim != 3 or v.shape != j.shape[1:] or j.shape[1] != j.shape[2]:
        raise ConfigError(f"need jacobian (P, H, H) and variance (H, H); got {j.shape}, {v.shape}")
    pair = _pair_weights(j.shape[1], size_out)
    jb = pair @ j.reshape(j.shape[0], -1).T  # (h * h, P): A J A^T of each layer, flattened
    scaled = pair.copy()
    scaled.data *= np.where(np.isfinite(v), v, 0.0).ravel()[scaled.indices]
    cov = (scaled @ pair.T).tocsc()
    active = cov.diagonal() > 0
    if not np.any(active):
        return np.zeros((j.shape[0], j.shape[0]))
    if not np.all(active):
        cov, jb = cov[active][:, active].tocsc(), jb[active]
    # Neighbours whose noisy source pixels are all shared (beside padding or pixels
    # clipped deep below their noise) make S singular; a ridge of RIDGE times the mean
    # variance leaves the information of the others, lowered by about that fraction.
    ridge = RIDGE * float(np.mean(cov.diagonal()))
    cov = (cov + scipy.sparse.identity(cov.shape[0], format="csc") * ridge).tocsc()
    solved = scipy.sparse.linalg.splu(cov).solve(jb)
    out = jb.T @ solved
    return 0.5 * (out + out.T)
