"""Refusals of a z-stack that cannot serve as a reference, each as one line naming the stack."""

from __future__ import annotations

import numpy as np

from microdepth._errors import InputError, with_source

__all__ = ["MIN_ENTRIES", "StackError", "check_depths", "check_drift", "check_focus"]

#: Fewest frames a reference stack may hold.
MIN_ENTRIES = 7
#: Steps farther from the median step than this fraction count as missing or uneven.
STEP_TOLERANCE = 0.25


class StackError(InputError):
    """A z-stack refused (as a reference, or by ``microdepth calibrate``), with the stack named."""

    def __init__(self, source: object, problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(with_source(source, problem))


def check_depths(z_um: np.ndarray, source: object) -> tuple[float, float, bool]:
    """Validate the depths of a stack's frames: (z0_um, step_um, reversed).

    The depths must be finite, at least `MIN_ENTRIES`, strictly monotonic
    (increasing or decreasing: ``reversed`` says which) and evenly spaced
    within `STEP_TOLERANCE` of their median step; ``z0_um`` is the smallest.
    """
    z = np.asarray(z_um, np.float64)
    if z.ndim != 1 or z.size < MIN_ENTRIES:
        raise StackError(source, f"{z.size} frame(s); a reference needs at least {MIN_ENTRIES}")
    if not np.all(np.isfinite(z)):
        bad = int(np.flatnonzero(~np.isfinite(z))[0])
        raise StackError(source, f"the depth of frame {bad} is missing (not a finite number)")
    d = np.diff(z)
    same = np.flatnonzero(d == 0)
    if same.size:
        k = int(same[0])
        raise StackError(source, f"frames {k} and {k + 1} repeat the depth {z[k]:g} um")
    if not (np.all(d > 0) or np.all(d < 0)):
        k = int(np.flatnonzero(np.sign(d) != np.sign(d[0]))[0])
        raise StackError(
            source,
            f"z is not monotonic: it turns back at frame {k + 1} "
            f"({z[k]:g} -> {z[k + 1]:g} -> {z[k + 2] if k + 2 < z.size else z[k + 1]:g} um)",
        )
    step = float(np.median(np.abs(d)))
    off = np.abs(np.abs(d) - step) > STEP_TOLERANCE * step
    if np.any(off):
        k = int(np.flatnonzero(off)[0])
        kind = "missing depth(s)" if abs(d[k]) > step else "an uneven step"
        raise StackError(
            source,
            f"{kind} between frames {k} and {k + 1} ({z[k]:g} -> {z[k + 1]:g} um, "
            f"the step is {step:g} um elsewhere)",
        )
    return float(z.min()), step, bool(d[0] < 0)


def check_focus(contrast: np.ndarray, z_um: np.ndarray, source: object) -> float:
    """The depth of least RMS contrast, which must lie inside the stack.

    A transparent robot is least visible in focus and gains contrast on
    both sides; a stack whose least contrast lies at one end (within two
    entries of it), or whose ends are not clearly (10 %) above it, does not
    pass through focus.
    """
    c = np.asarray(contrast, np.float64)
    k = int(np.argmin(c))
    lo, hi = float(c[: k + 1].max()), float(c[k:].max())
    if k < 2 or k > c.size - 3 or min(lo, hi) < 1.1 * c[k]:
        raise StackError(
            source,
            f"the stack does not pass through focus: its contrast has no interior minimum "
            f"(least at {z_um[k]:g} um of {z_um[0]:g} .. {z_um[-1]:g} um); record it across "
            "the focal plane",
        )
    return float(z_um[k])


def check_drift(positions: np.ndarray, max_drift_px: float, source: object) -> float:
    """Largest distance (px) of the robot's (K, 2) positions from their median; refused
    beyond the limit."""
    c = np.asarray(positions, np.float64)
    dist = np.hypot(*(c - np.median(c, axis=0)).T)
    k = int(np.argmax(dist))
    if dist[k] > max_drift_px:
        raise StackError(
            source,
            f"the robot moves within the stack: it is {dist[k]:.1f} px from its median place "
            f"at frame {k} (at most {max_drift_px:g} px allowed)",
        )
    return float(dist[k])
