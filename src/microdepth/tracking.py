"""Temporal filtering of per-frame depths: a constant-velocity Kalman filter.

A robot's depth changes smoothly from frame to frame, while the per-frame
estimates scatter by their own uncertainty. `DepthKalman` tracks the state
``(depth_um, velocity_um_s)`` through a stream of measurements, each with its
standard deviation, at whatever times they arrive; `filter_series` runs it
over a whole recording.

Model
-----
The depth is driven by white acceleration noise of spectral density ``q``
(``process_noise``, um^2/s^3), the continuous white-noise acceleration
model. Over a step of ``dt`` seconds the state moves as

    x' = F x,   F = [[1, dt], [0, 1]],
    Q  = q [[dt^3 / 3, dt^2 / 2], [dt^2 / 2, dt]],

which holds exactly for any ``dt``, so irregular frame times and gaps need no
special case. A measurement ``z`` with standard deviation ``sigma`` observes
the depth, ``H = [1, 0]``, ``R = sigma^2``.

Choosing ``process_noise``: the velocity random-walks by ``sqrt(q dt)`` um/s
per step of ``dt``; for motion with a typical acceleration ``a`` (um/s^2)
that changes over about ``tau`` seconds, ``q ~ a^2 tau``. A robot swinging
through ``A`` um at ``f`` Hz has ``a ~ A (2 pi f)^2``. Larger values follow
fast moves more closely and smooth less.

References
----------
Y. Bar-Shalom, X. R. Li, T. Kirubarajan, *Estimation with Applications to
Tracking and Navigation*, Wiley, 2001, sec. 6.2 (continuous white noise
acceleration model).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from microdepth._errors import ConfigError, InputError

__all__ = ["DepthKalman", "filter_series"]


def _positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    v = float(value)
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        expected = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise ConfigError(f"{name} must be {expected}, got {value!r}")
    return v


class DepthKalman:
    """Constant-velocity Kalman filter over depth measurements with uncertainty.

    Parameters
    ----------
    process_noise : float
        ``q``, the spectral density of the white acceleration noise, in
        um^2/s^3 (see the module docstring for how to choose it).
    measurement_sigma_um : float, optional
        Standard deviation used for a measurement given without one (``None``
        or NaN sigma). Without it such a measurement is an error.
    initial_velocity_sigma_um_s : float
        Prior standard deviation of the velocity at the first measurement
        (the velocity starts at 0).
    frame_interval_s : float
        Time step assumed when `update` is called without a time.
    gate : float, optional
        Reject a measurement whose innovation exceeds ``gate`` standard
        deviations of its predicted spread (the frame only predicts). ``None``
        accepts every measurement.
    max_rejections : int
        After this many gated-out measurements in a row the robot really
        moved: the filter restarts from the next measurement.

    Attributes
    ----------
    gain : tuple of float
        Kalman gain ``(K_depth, K_velocity)`` of the last accepted measurement.
    rejected : bool
        Whether the last measurement was gated out.

    Examples
    --------
    >>> kf = DepthKalman(process_noise=1.0)
    >>> kf.update(2.0, 0.5, t=0.0)
    (2.0, 0.5)
    >>> depth, sigma = kf.update(2.2, 0.5, t=0.05)
    >>> 2.0 < depth < 2.2 and sigma < 0.5
    True
    >>> kf.update(float("nan"), None, t=0.10)[1] > sigma  # a missing frame only predicts
    True
    """

    def __init__(
        self,
        process_noise: float = 10.0,
        *,
        measurement_sigma_um: float | None = None,
        initial_velocity_sigma_um_s: float = 10.0,
        frame_interval_s: float = 1.0,
        gate: float | None = None,
        max_rejections: int = 3,
    ) -> None:
        self.process_noise = _positive("process_noise", process_noise, allow_zero=True)
        self.measurement_sigma_um = (
            None
            if measurement_sigma_um is None
            else _positive("measurement_sigma_um", measurement_sigma_um)
        )
        self.initial_velocity_sigma_um_s = _positive(
            "initial_velocity_sigma_um_s", initial_velocity_sigma_um_s
        )
        self.frame_interval_s = _positive("frame_interval_s", frame_interval_s)
        self.gate = None if gate is None else _positive("gate", gate)
        if int(max_rejections) < 0:
            raise ConfigError(f"max_rejections must be 0 or more, got {max_rejections!r}")
        self.max_rejections = int(max_rejections)
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next measurement starts a new one."""
        self._t: float | None = None
        self._depth = math.nan
        self._velocity = 0.0
        # Covariance [[p00, p01], [p01, p11]] of (depth, velocity).
        self._p00 = self._p01 = self._p11 = math.nan
        self._initialised = False
        self._rejections = 0
        self.gain: tuple[float, float] = (math.nan, math.nan)
        self.rejected = False

    # ------------------------------------------------------------------ state
    @property
    def initialised(self) -> bool:
        """Whether a measurement has started the track."""
        return self._initialised

    @property
    def time_s(self) -> float | None:
        """Time of the last update (None before the first)."""
        return self._t

    @property
    def velocity_um_s(self) -> float:
        """Estimated depth velocity (NaN before the first measurement)."""
        return self._velocity if self._initialised else math.nan

    @property
    def covariance(self) -> np.ndarray:
        """(2, 2) covariance of (depth um, velocity um/s)."""
        return np.array([[self._p00, self._p01], [self._p01, self._p11]])

    def _predicted(self, dt: float) -> tuple[float, float, float, float, float]:
        q = self.process_noise
        p00, p01, p11 = self._p00, self._p01, self._p11
        depth = self._depth + dt * self._velocity
        n00 = p00 + dt * (2.0 * p01 + dt * p11) + q * dt**3 / 3.0
        n01 = p01 + dt * p11 + q * dt**2 / 2.0
        n11 = p11 + q * dt
        return depth, self._velocity, n00, n01, n11

    def _step_to(self, t: float | None) -> None:
        if t is None:
            t = 0.0 if self._t is None else self._t + self.frame_interval_s
        t = float(t)
        if not math.isfinite(t):
            raise InputError(f"t must be a finite time in seconds, got {t!r}")
        if self._t is not None and t < self._t - 1e-9:
            raise InputError(
                f"t went backwards: {t:g} s after {self._t:g} s; times must not decrease "
                "(call reset() to start a new track)"
            )
        if self._t is not None:
            t = max(t, self._t)  # rounding of summed frame times
        if self._initialised and self._t is not None and t > self._t:
            self._depth, self._velocity, self._p00, self._p01, self._p11 = self._predicted(
                t - self._t
            )
        self._t = t

    def predict(self, t: float) -> tuple[float, float]:
        """Depth and its sigma expected at time ``t`` (no state change).

        For a controller that acts later than the last frame: extrapolates
        with the current velocity. NaN before the first measurement.
        """
        if not self._initialised or self._t is None:
            return math.nan, math.nan
        dt = float(t) - self._t
        if not math.isfinite(dt) or dt < 0:
            raise InputError(f"t must be a finite time not before {self._t:g} s, got {t!r}")
        depth, _, p00, _, _ = self._predicted(dt)
        return depth, math.sqrt(p00)

    def _sigma_of(self, sigma_um: float | None) -> float:
        if sigma_um is None or math.isnan(float(sigma_um)):
            if self.measurement_sigma_um is None:
                raise ConfigError(
                    "a depth came without sigma_um; give DepthKalman(measurement_sigma_um=...) "
                    "for measurements without an uncertainty"
                )
            return self.measurement_sigma_um
        sigma = float(sigma_um)
        if not sigma > 0:
            raise InputError(f"sigma_um must be > 0 (or inf to skip the frame), got {sigma_um!r}")
        return sigma

    def _start(self, depth: float, sigma: float) -> None:
        self._depth, self._velocity = depth, 0.0
        self._p00, self._p01 = sigma * sigma, 0.0
        self._p11 = self.initial_velocity_sigma_um_s**2
        self._initialised = True
        self._rejections = 0
        self.gain = (1.0, 0.0)

    def update(
        self, depth_um: float | None, sigma_um: float | None = None, t: float | None = None
    ) -> tuple[float, float]:
        """Take one frame's measurement; return the filtered (depth_um, sigma_um).

        Parameters
        ----------
        depth_um : float or None
            The frame's depth; NaN or None (no robot, refused frame) only
            predicts to ``t``.
        sigma_um : float or None
            Its standard deviation; ``inf`` also skips the frame, None or
            NaN uses ``measurement_sigma_um``.
        t : float, optional
            Frame time in seconds, not before the previous one; default: the
            previous time plus ``frame_interval_s``.

        Returns
        -------
        (float, float)
            Filtered depth and its standard deviation at ``t`` (NaN before the
            first measurement).
        """
        self._step_to(t)
        self.rejected = False
        missing = depth_um is None or not math.isfinite(float(depth_um))
        if missing or (sigma_um is not None and math.isinf(float(sigma_um))):
            if not self._initialised:
                return math.nan, math.nan
            return self._depth, math.sqrt(self._p00)
        depth = float(depth_um)  # type: ignore[arg-type]
        sigma = self._sigma_of(sigma_um)
        if not self._initialised:
            self._start(depth, sigma)
            return depth, sigma
        r = sigma * sigma
        s = self._p00 + r
        innovation = depth - self._depth
        if self.gate is not None and innovation * innovation > self.gate**2 * s:
            self._rejections += 1
            if self._rejections <= self.max_rejections:
                self.rejected = True
                return self._depth, math.sqrt(self._p00)
            self._start(depth, sigma)
            return depth, sigma
        self._rejections = 0
        k0, k1 = self._p00 / s, self._p01 / s
        self._depth += k0 * innovation
        self._velocity += k1 * innovation
        # P - K S K^T, symmetric by construction; p00 stays p00 r / s > 0.
        p00, p01, p11 = self._p00, self._p01, self._p11
        self._p00 = p00 * r / s
        self._p01 = p01 * r / s
        self._p11 = p11 - k1 * p01
        self.gain = (k0, k1)
        return self._depth, math.sqrt(self._p00)


def filter_series(
    depths_um: Sequence[float] | np.ndarray,
    sigmas_um: Sequence[float] | np.ndarray | float | None = None,
    times_s: Sequence[float] | np.ndarray | None = None,
    *,
    process_noise: float = 10.0,
    **options: object,
) -> tuple[np.ndarray, np.ndarray]:
    """Filter a whole recording causally (each output uses only earlier frames).

    Parameters
    ----------
    depths_um : (N,) array
        Per-frame depths; NaN marks frames without a measurement.
    sigmas_um : (N,) array, float or None
        Their standard deviations (one value for all, or None to use
        ``measurement_sigma_um``).
    times_s : (N,) array, optional
        Frame times in seconds, non-decreasing; default ``frame_interval_s``
        apart.
    process_noise, **options
        Passed to `DepthKalman`.

    Returns
    -------
    depths_um, sigmas_um : (N,) float64 arrays
        Filtered depth and its standard deviation at each frame.

    Examples
    --------
    >>> d, s = filter_series([1.0, 1.1, float("nan"), 1.3], 0.2, [0.0, 0.1, 0.2, 0.3])
    >>> d.shape, bool(s[1] < 0.2)
    ((4,), True)
    """
    depths = np.asarray(depths_um, np.float64)
    if depths.ndim != 1:
        raise InputError(f"depths_um must be 1-D (N,), got shape {depths.shape}")
    n = depths.size
    if sigmas_um is None:
        sigmas = np.full(n, np.nan)
    else:
        given = np.asarray(sigmas_um, np.float64)
        if given.ndim and given.shape != (n,):
            raise InputError(f"sigmas_um must be one value or shape ({n},), got {given.shape}")
        sigmas = np.broadcast_to(given, (n,)).copy()
    times: np.ndarray | None = None
    if times_s is not None:
        times = np.asarray(times_s, np.float64)
        if times.shape != (n,):
            raise InputError(f"times_s must have shape ({n},), got {times.shape}")
    kf = DepthKalman(process_noise, **options)  # type: ignore[arg-type]
    out_depth = np.empty(n)
    out_sigma = np.empty(n)
    for i in range(n):
        out_depth[i], out_sigma[i] = kf.update(
            depths[i], sigmas[i], None if times is None else float(times[i])
        )
    return out_depth, out_sigma
