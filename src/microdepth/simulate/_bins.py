"""A Cramer-Rao bound over depth bins: which bin a depth is in, and the bound over each.

`bound_per_bin` summarises a `DepthBound` over depth bins (`BinnedBound`),
to print beside the RMSE of an estimator; `depths_in_bins` gives depths
dense in every bin, `bin_depths` the rule that puts a depth in a bin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from microdepth._errors import ConfigError
from microdepth.simulate._crlb import DepthBound

__all__ = ["BinnedBound", "bin_depths", "bound_per_bin", "depths_in_bins"]


@dataclass(frozen=True)
class BinnedBound:
    """A `DepthBound` summarised over depth bins (see `bound_per_bin`).

    Attributes
    ----------
    edges_um : (B + 1,) float64 ndarray
    centres_um : (B,) float64 ndarray
    counts : (B,) int64 ndarray
        Depths of the bound in each bin.
    known_um, full_um, input_known_um, input_full_um : (B,) float64 ndarray
        RMS over the bin of the corresponding bound of `DepthBound`, um.
    """

    edges_um: np.ndarray
    centres_um: np.ndarray
    counts: np.ndarray
    known_um: np.ndarray
    full_um: np.ndarray
    input_known_um: np.ndarray
    input_full_um: np.ndarray


def _check_edges(edges_um: Sequence[float] | np.ndarray) -> np.ndarray:
    edges = np.asarray(edges_um, np.float64)
    if edges.ndim != 1 or edges.size < 2 or not np.all(np.diff(edges) > 0):
        raise ConfigError(f"edges_um must be increasing, with 2 or more edges, got {edges}")
    return edges


def bin_depths(
    depths_um: Sequence[float] | np.ndarray, edges_um: Sequence[float] | np.ndarray
) -> np.ndarray:
    """The bin of each depth: bins ``[edges[i], edges[i + 1])``, the last one closed.

    Parameters
    ----------
    depths_um : (N,) float
    edges_um : (B + 1,) increasing float

    Returns
    -------
    (N,) int64 ndarray
        0 .. B - 1, or -1 for a depth outside ``[edges[0], edges[-1]]``.
    """
    edges = _check_edges(edges_um)
    depths = np.asarray(depths_um, np.float64).ravel()
    index = np.searchsorted(edges, depths, side="right") - 1
    index[depths == edges[-1]] = edges.size - 2
    index[(index < 0) | (index > edges.size - 2)] = -1
    return index.astype(np.int64)


def depths_in_bins(edges_um: Sequence[float] | np.ndarray, per_bin: int) -> np.ndarray:
    """``per_bin`` depths inside each bin, evenly spaced: where to compute a bound for it.

    Bin ``[a, b)`` gets the centres of its ``per_bin`` equal parts,
    ``a + (k + 1/2) (b - a) / per_bin``, so `bound_per_bin` averages over the
    bin evenly and no depth sits on an edge.

    Returns
    -------
    (B * per_bin,) float64 ndarray, increasing, um.
    """
    edges = _check_edges(edges_um)
    if per_bin < 1:
        raise ConfigError(f"per_bin must be >= 1, got {per_bin}")
    parts = (np.arange(per_bin) + 0.5) / per_bin
    return (edges[:-1, None] + np.diff(edges)[:, None] * parts[None, :]).ravel()


def bound_per_bin(bound: DepthBound, edges_um: Sequence[float] | np.ndarray) -> BinnedBound:
    """The bound over depth bins: the RMS of the bound at its depths inside each bin.

    An unbiased estimator reaching the bound at every depth, on frames spread
    evenly over a bin's depths, has this RMSE in the bin: the number to print
    beside an estimator's RMSE per bin. Bins are ``[edges[i], edges[i + 1])``,
    the last one closed. Compute the bound on depths dense in every bin (a
    few per bin at least); a bin holding none of them gets NaN, one holding a
    depth where the bound diverges gets inf.

    Parameters
    ----------
    bound : DepthBound
    edges_um : (B + 1,) increasing float
        Bin edges, um.

    Returns
    -------
    BinnedBound
    """
    edges = _check_edges(edges_um)
    index = bin_depths(bound.depths_um, edges)
    n_bins = edges.size - 1
    counts = np.array([np.sum(index == b) for b in range(n_bins)], np.int64)

    def rms(values: np.ndarray) -> np.ndarray:
        out = np.full(n_bins, np.nan)
        for b in range(n_bins):
            if counts[b]:
                out[b] = math.sqrt(float(np.mean(values[index == b] ** 2)))
        return out

    return BinnedBound(
        edges,
        0.5 * (edges[:-1] + edges[1:]),
        counts,
        rms(bound.crlb_known_um),
        rms(bound.crlb_full_um),
        rms(bound.input_known_um),
        rms(bound.input_full_um),
    )
