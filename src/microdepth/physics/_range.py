"""The ``out_of_range`` check: is a depth estimate inside the depth range a model was trained on?

A regressor reports depths near its training labels; a frame from far
beyond them comes out past the range's end, or near it with a large sigma.
`out_of_range_status` refuses a depth that lies beyond the range by more
than its sigma explains (`range_tail_probability` below a tail
probability). Its names are also `microdepth.physics.quality`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import special

from microdepth._errors import ConfigError

__all__ = ["RANGE_TAIL", "out_of_range_status", "range_tail_probability"]


def range_tail_probability(
    depth_um: float | Sequence[float] | np.ndarray,
    sigma_um: float | Sequence[float] | np.ndarray,
    trained_range: tuple[float, float],
) -> float | np.ndarray:
    """How likely a true depth on the trained side of the range's nearer end is, given a depth.

    With ``z ~ N(depth, sigma^2)`` the true depth: ``min(P(z >= lo), P(z <= hi))``
    ``= Phi(min(depth - lo, hi - depth) / sigma)``. At least 0.5 for a depth
    inside the range; below 0.5, and falling with the distance in sigmas, for
    a depth beyond it. A depth with no sigma (NaN, or 0) gives 1 inside the
    range and 0 outside; a NaN depth gives 0.

    Parameters
    ----------
    depth_um, sigma_um : float or (N,) array
        Estimated depths and their standard deviations, um.
    trained_range : (lo, hi)
        Smallest and largest training depth, um.

    Returns
    -------
    float or (N,) float64 array, shaped like ``depth_um``.
    """
    lo, hi = _trained_range(trained_range)
    d = np.asarray(depth_um, np.float64)
    s = np.abs(np.broadcast_to(np.asarray(sigma_um, np.float64), d.shape))
    margin = np.minimum(d - lo, hi - d)  # um inside the range (negative: beyond it)
    known = np.isfinite(s) & (s > 0)
    with np.errstate(invalid="ignore"):
        p = special.ndtr(margin / np.where(known, s, 1.0))
    p = np.where(known, p, (margin >= 0).astype(np.float64))
    p = np.where(np.isfinite(d), p, 0.0)
    return float(p) if p.ndim == 0 else p


def _trained_range(trained_range: tuple[float, float]) -> tuple[float, float]:
    lo, hi = (float(v) for v in trained_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ConfigError(
            f"trained_range: expected finite (lo, hi) with lo < hi, got {trained_range}"
        )
    return lo, hi


#: Default tail probability of `out_of_range_status`: the share of frames at an end of the
#: trained range that a calibrated model has refused.
RANGE_TAIL = 0.01


def out_of_range_status(
    depth_um: float | Sequence[float] | np.ndarray,
    sigma_um: float | Sequence[float] | np.ndarray,
    trained_range: tuple[float, float],
    *,
    tail: float = RANGE_TAIL,
) -> str | np.ndarray:
    """``"out_of_range"`` where a depth lies beyond the trained range by more than chance allows.

    A regressor reports depths near its training labels; a frame from far
    beyond them comes out past the range's end, or near it with a large
    sigma. A depth is refused when `range_tail_probability` is below
    ``tail``: when it lies beyond the range by more than ``k`` sigmas,
    ``k = Phi^-1(1 - tail)`` (2.33 for the default 1 %). For a frame whose
    true depth lies inside the range and a calibrated sigma (the error is
    ``N(0, sigma^2)``), that happens with probability at most ``tail`` at
    either end of the range, exactly ``tail`` at the end itself (plus the
    other end's share, negligible while sigma is small beside the range),
    and less inside it: in-range frames are rarely refused. A depth inside
    the range is never refused. With no sigma known (NaN) the depth alone is
    checked against the range.

    Parameters
    ----------
    depth_um : float or (N,) array
        Estimated depths, um.
    sigma_um : float or (N,) array
        Their standard deviations, um (NaN: no uncertainty known).
    trained_range : (lo, hi)
        Smallest and largest training depth, um.
    tail : float
        The tail probability, in (0, 0.5]: 0.5 refuses every depth beyond
        the range, smaller values allow more sigmas beyond it.

    Returns
    -------
    str or (N,) array of str
        ``"ok"`` or ``"out_of_range"``, shaped like ``depth_um``; a NaN
        depth is ``"out_of_range"``.

    Examples
    --------
    >>> out_of_range_status(10.5, 0.3, (-10.0, 10.0))  # 1.7 sigma beyond
    'ok'
    >>> out_of_range_status(10.8, 0.3, (-10.0, 10.0))  # 2.7 sigma beyond
    'out_of_range'
    """
    if not (np.isfinite(tail) and 0.0 < tail <= 0.5):
        raise ConfigError(f"tail: expected a probability in (0, 0.5], got {tail}")
    p = np.asarray(range_tail_probability(depth_um, sigma_um, trained_range))
    out = np.where(p >= tail, "ok", "out_of_range")
    return str(out) if out.ndim == 0 else out
