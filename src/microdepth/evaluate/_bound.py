"""A depth estimator's RMSE per depth band beside the Cramer-Rao bound of its data's setup.

`input_bound` computes the bound of a simulated setup at a model's input on
depths dense in every band (`bound_grid`); `against_bound` sets predictions
against it band by band (`BandBound` rows); `compare_to_bound` does both
(`BoundComparison`). `format_ratio` writes RMSE / bound as the reports do.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from microdepth.data import Preprocessing
from microdepth.simulate import (
    DepthBound,
    SimulatedSetup,
    bin_depths,
    bound_per_bin,
    depths_in_bins,
    setup_bound,
)

__all__ = [
    "BAND_BOUND_COLUMNS",
    "BOUND_DEPTHS",
    "BandBound",
    "BoundComparison",
    "against_bound",
    "band_edges",
    "bound_grid",
    "compare_to_bound",
    "format_ratio",
    "input_bound",
]

#: About how many depths `evaluate` computes the bound at, spread over the depth bands.
BOUND_DEPTHS = 20


@dataclass(frozen=True)
class BandBound:
    """One depth band's RMSE beside the Cramer-Rao bound of the same simulated setup.

    Attributes
    ----------
    lo_um, hi_um : float
        The band, ``[lo, hi)`` (the last one closed), um.
    n : int
        Frames in the band.
    rmse_um : float
        RMSE of the predictions in the band (NaN without frames), um.
    bound_known_um, bound_full_um : float
        The bound at the network's input over the band (RMS over its depths,
        `microdepth.simulate.bound_per_bin`), pose and lamp gain known and
        unknown, um.
    ratio : float
        ``rmse_um / bound_full_um``: how many times the bound the error is.
    full_res_known_um, full_res_full_um : float
        The same bounds on the full-resolution frame, um.
    """

    lo_um: float
    hi_um: float
    n: int
    rmse_um: float
    bound_known_um: float
    bound_full_um: float
    ratio: float
    full_res_known_um: float
    full_res_full_um: float


#: Columns of a table of `BandBound` rows, in order.
BAND_BOUND_COLUMNS = tuple(f.name for f in dataclasses.fields(BandBound))


@dataclass(frozen=True)
class BoundComparison:
    """An estimator's RMSE per depth band against the bound of its data's simulated setup.

    ``setup.label`` says what the bound was computed for; ``bound`` holds it
    at every depth computed, ``bands`` the rows per band.
    """

    setup: SimulatedSetup
    bound: DepthBound
    bands: tuple[BandBound, ...]

    @property
    def label(self) -> str:
        """One sentence: which simulated setup the bound is for, and why."""
        return self.setup.label

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite numbers stay floats; `microdepth._json` writes them null)."""
        s = self.bound.settings
        return {
            "label": self.label,
            "origin": self.setup.origin,
            "robot": self.setup.robot.name,
            "photons_per_pixel": s.photons_per_pixel,
            "size": s.size,
            "network_input": {"image_size": s.image_size, "roi_size": s.roi_size, "crop": s.crop},
            "bands": [dataclasses.asdict(b) for b in self.bands],
            "depths": [dict(zip(DepthBound.COLUMNS, r, strict=True)) for r in self.bound.to_rows()],
            "setup": self.setup.to_dict(),
        }


def format_ratio(ratio: float) -> str:
    """RMSE / bound as printed: ``1980x``, ``38.5x``, ``0.25x``; beyond 1e4 or below 0.01
    in scientific notation (``2.5e+07x``, ``3.1e-05x``), never rounded to ``0x``;
    ``-`` when not finite."""
    if not math.isfinite(ratio):
        return "-"
    if ratio != 0 and not 1e-2 <= abs(ratio) < 1e4:
        return f"{ratio:.2g}x"
    return f"{ratio:.0f}x" if ratio >= 100 else f"{ratio:.3g}x"


def band_edges(bands: Sequence[dict[str, Any]]) -> np.ndarray:
    """The edges (B + 1,) of `microdepth.metrics.depth_bands` rows, um."""
    return np.array([b["lo_um"] for b in bands] + [bands[-1]["hi_um"]], np.float64)


def bound_grid(edges_um: np.ndarray, total: int = BOUND_DEPTHS) -> np.ndarray:
    """Depths (um) at which to compute the bound for bands ``edges_um``: about ``total``.

    ``max(2, ceil(total / bands))`` per band (`microdepth.simulate.depths_in_bins`);
    the one depth of a single band of zero width.
    """
    edges = np.asarray(edges_um, np.float64)
    if edges[-1] <= edges[0]:
        return edges[:1].copy()
    per_band = max(2, math.ceil(total / (edges.size - 1)))
    return depths_in_bins(edges, per_band)


def against_bound(
    predicted: np.ndarray, true: np.ndarray, bound: DepthBound, edges_um: np.ndarray
) -> tuple[BandBound, ...]:
    """RMSE per depth band beside the bound over the band (`BandBound` rows).

    Parameters
    ----------
    predicted, true : (N,) array-like
        Depths, um.
    bound : DepthBound
        Computed on depths dense in every band (`bound_grid`).
    edges_um : (B + 1,) float
        Band edges, increasing, or two equal edges for a band of zero width.
        Frames outside the bands count in none.
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    edges = np.asarray(edges_um, np.float64)
    if edges[-1] > edges[0]:
        which, over = bin_depths(t, edges), edges
    else:  # one band of zero width: every frame and the bound's depths lie in it
        which, over = np.where(t == edges[0], 0, -1), np.array([edges[0] - 1.0, edges[0] + 1.0])
    per = bound_per_bin(bound, over)
    rows = []
    for b in range(edges.size - 1):
        err = p[which == b] - t[which == b]
        rmse = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
        full = float(per.input_full_um[b])
        rows.append(
            BandBound(
                lo_um=float(edges[b]),
                hi_um=float(edges[b + 1]),
                n=int(err.size),
                rmse_um=rmse,
                bound_known_um=float(per.input_known_um[b]),
                bound_full_um=full,
                ratio=rmse / full if full > 0 else float("nan"),
                full_res_known_um=float(per.known_um[b]),
                full_res_full_um=float(per.full_um[b]),
            )
        )
    return tuple(rows)


def input_bound(
    setup: SimulatedSetup,
    edges_um: np.ndarray,
    preprocessing: Preprocessing,
    *,
    total_depths: int = BOUND_DEPTHS,
    device: str = "cpu",
    progress: bool = False,
) -> DepthBound:
    """The bound of ``setup`` on `bound_grid` depths of bands ``edges_um``, for a model's input.

    At full resolution and at the network's input as ``preprocessing`` makes
    it: the ROI around the robot (the whole frame without preprocessing)
    area-resized to its ``image_size``.
    """
    return setup_bound(
        setup,
        bound_grid(np.asarray(edges_um, np.float64), total_depths),
        image_size=preprocessing.image_size,
        roi_size=preprocessing.roi_size,
        crop=preprocessing.enabled,
        device=device,
        progress=progress,
    )


def compare_to_bound(
    predicted: np.ndarray,
    true: np.ndarray,
    edges_um: np.ndarray,
    setup: SimulatedSetup,
    preprocessing: Preprocessing,
    *,
    total_depths: int = BOUND_DEPTHS,
    device: str = "cpu",
    progress: bool = False,
) -> BoundComparison:
    """The bound of ``setup`` for a model's input (`input_bound`), against its RMSE per band."""
    bound = input_bound(
        setup, edges_um, preprocessing, total_depths=total_depths, device=device, progress=progress
    )
    return BoundComparison(setup, bound, against_bound(predicted, true, bound, edges_um))
