"""Accuracy and uncertainty metrics of depth predictions (NumPy only).

Accuracy (`regression_metrics`): MSE (um^2), RMSE and MAE (um), R^2 = 1 -
SS_res / SS_tot, bias (mean of predicted - true), per depth band as well
(`depth_bands`).

Uncertainty (`calibration_metrics`): the fraction of true depths inside the
central 68 % and 95 % Gaussian intervals ``depth +- z sigma`` and the mean
widths of those intervals; an honest sigma covers about 0.68 and 0.95.
Signed depth (`sign_metrics`): how often the predicted side of the focal
plane is wrong, overall and near focus (``|z| < 1 um``), where the focus
measures alone cannot tell above from below.
"""

from __future__ import annotations

from statistics import NormalDist
from typing import Any

import numpy as np

from microdepth._errors import ConfigError, InputError

__all__ = [
    "INTERVALS",
    "NEAR_FOCUS_UM",
    "calibration_metrics",
    "depth_bands",
    "gaussian_nll_um",
    "held_out_metrics",
    "regression_metrics",
    "sign_metrics",
    "uncertainty_metrics",
]

#: Central interval probabilities reported by `calibration_metrics`.
INTERVALS = (0.68, 0.95)
#: Half-width of the band around focus where sign errors are reported separately, um.
NEAR_FOCUS_UM = 1.0


def regression_metrics(predicted: np.ndarray, true: np.ndarray) -> dict[str, Any]:
    """Depth regression metrics.

    Parameters
    ----------
    predicted, true : (N,) array-like
        Depths in um.

    Returns
    -------
    dict
        ``n``; ``mse`` (um^2); ``rmse``, ``mae``, ``bias`` (mean predicted -
        true), ``max_abs_error`` (um); ``r2`` = 1 - SS_res / SS_tot with
        SS_tot = sum (true - mean(true))^2 (NaN when the true depths are all
        equal).

    Examples
    --------
    >>> m = regression_metrics([1.0, 2.0, 3.0], [1.0, 2.0, 4.0])
    >>> round(m["mse"], 4), round(m["r2"], 4)
    (0.3333, 0.7857)
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if p.shape != t.shape:
        raise InputError(f"predicted has {p.size} values but true has {t.size}")
    if p.size == 0:
        raise InputError("no predictions to evaluate (0 frames)")
    err = p - t
    ss_res = float(np.sum(err**2))
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    mse = ss_res / p.size
    return {
        "n": int(p.size),
        "mse": mse,
        "rmse": float(np.sqrt(mse)),
        "mae": float(np.mean(np.abs(err))),
        "bias": float(np.mean(err)),
        "max_abs_error": float(np.max(np.abs(err))),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
    }


def calibration_metrics(
    predicted: np.ndarray, sigma: np.ndarray, true: np.ndarray
) -> dict[str, Any]:
    """Coverage and width of the Gaussian intervals a prediction's sigma implies.

    For each probability p in `INTERVALS` (0.68, 0.95) the interval is
    ``predicted +- z_p sigma`` with ``z_p = Phi^-1((1 + p) / 2)`` (0.994 and
    1.960).

    Parameters
    ----------
    predicted, sigma, true : (N,) array-like
        Depths and standard deviations in um. Frames with a NaN or
        non-positive sigma are left out (``n_sigma`` counts the rest).

    Returns
    -------
    dict
        ``coverage_68``, ``coverage_95`` (fraction of ``true`` inside),
        ``mean_width_68_um``, ``mean_width_95_um`` (mean of ``2 z_p
        sigma``), ``sigma_mean_um``, ``z_rms`` (RMS of ``(predicted - true) /
        sigma``; 1 for a calibrated sigma), ``nll`` (mean Gaussian negative
        log-likelihood, nats), ``n_sigma``; NaN when no frame has a sigma.

    Examples
    --------
    >>> m = calibration_metrics([0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.5, -0.5, 1.5, 3.0])
    >>> m["coverage_68"], m["coverage_95"], round(m["mean_width_95_um"], 3)
    (0.5, 0.75, 3.92)
    """
    p = np.asarray(predicted, np.float64).ravel()
    s = np.asarray(sigma, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if not (p.shape == s.shape == t.shape):
        raise InputError(
            f"predicted, sigma and true differ in length: {p.size}, {s.size}, {t.size}"
        )
    good = np.isfinite(s) & (s > 0) & np.isfinite(p)
    n = int(good.sum())
    out: dict[str, Any] = {"n_sigma": n}
    err = np.abs(p[good] - t[good])
    sg = s[good]
    for prob in INTERVALS:
        z = NormalDist().inv_cdf(0.5 + prob / 2.0)
        key = f"{round(100 * prob)}"
        out[f"coverage_{key}"] = float(np.mean(err <= z * sg)) if n else float("nan")
        out[f"mean_width_{key}_um"] = float(np.mean(2.0 * z * sg)) if n else float("nan")
    out["sigma_mean_um"] = float(np.mean(sg)) if n else float("nan")
    out["z_rms"] = float(np.sqrt(np.mean((err / sg) ** 2))) if n else float("nan")
    out["nll"] = gaussian_nll_um(p[good], sg, t[good]) if n else float("nan")
    return out


def sign_metrics(
    predicted: np.ndarray, true: np.ndarray, *, near_um: float = NEAR_FOCUS_UM
) -> dict[str, Any]:
    """How often the predicted depth lies on the wrong side of the focal plane.

    A sign error is ``sign(predicted) != sign(true)``, counted over frames
    with ``true != 0``; near focus means ``|true| < near_um``. A gross sign
    error is one on a frame farther from focus than twice the model's own
    error, ``|true| > 2 RMSE`` (RMSE of ``predicted`` over all frames): a
    frame whose side of focus the model's accuracy should leave in no doubt.

    Returns
    -------
    dict
        ``sign_error_rate`` and ``n_signed`` (all frames with a sign),
        ``sign_error_rate_near_focus`` and ``n_near_focus``, ``near_focus_um``;
        ``gross_sign_error_rate`` and ``n_gross``: the rate and the number of
        frames with ``|true| > gross_sign_um = 2 RMSE``. A rate is NaN when
        it has no frames.

    Examples
    --------
    >>> m = sign_metrics([0.4, -0.2, 3.0, -5.0], [-0.5, -0.3, 2.0, 4.0])
    >>> m["sign_error_rate"], m["sign_error_rate_near_focus"], m["n_near_focus"]
    (0.5, 0.5, 2)
    >>> m["n_gross"], m["gross_sign_error_rate"]  # RMSE 4.5 um: only |z| > 9 um counts
    (0, nan)
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if p.shape != t.shape:
        raise InputError(f"predicted has {p.size} values but true has {t.size}")
    signed = t != 0
    wrong = np.sign(p) != np.sign(t)
    near = signed & (np.abs(t) < near_um)
    gross_um = 2.0 * float(np.sqrt(np.mean((p - t) ** 2))) if p.size else float("nan")
    gross = signed & (np.abs(t) > gross_um)
    return {
        "sign_error_rate": float(np.mean(wrong[signed])) if signed.any() else float("nan"),
        "n_signed": int(signed.sum()),
        "sign_error_rate_near_focus": float(np.mean(wrong[near])) if near.any() else float("nan"),
        "n_near_focus": int(near.sum()),
        "near_focus_um": float(near_um),
        "gross_sign_error_rate": float(np.mean(wrong[gross])) if gross.any() else float("nan"),
        "n_gross": int(gross.sum()),
        "gross_sign_um": gross_um,
    }


def uncertainty_metrics(
    predicted: np.ndarray, sigma: np.ndarray, true: np.ndarray
) -> dict[str, Any]:
    """`calibration_metrics` and `sign_metrics` in one dict."""
    return {**calibration_metrics(predicted, sigma, true), **sign_metrics(predicted, true)}


def depth_bands(predicted: np.ndarray, true: np.ndarray, n_bands: int = 5) -> list[dict[str, Any]]:
    """Errors by depth band: the true-depth range cut into ``n_bands`` equal intervals.

    Returns
    -------
    list of dict
        ``lo_um``, ``hi_um`` (half-open, the last closed), ``n``, ``mse``,
        ``mae``, ``bias``; bands without frames have ``n`` = 0 and NaN errors.
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if n_bands < 1:
        raise ConfigError(f"n_bands must be at least 1, got {n_bands}")
    lo, hi = float(t.min()), float(t.max())
    edges = np.linspace(lo, hi, n_bands + 1) if hi > lo else np.array([lo, hi])
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    bands = []
    for b in range(len(edges) - 1):
        sel = which == b
        err = p[sel] - t[sel]
        n = int(sel.sum())
        bands.append(
            {
                "lo_um": float(edges[b]),
                "hi_um": float(edges[b + 1]),
                "n": n,
                "mse": float(np.mean(err**2)) if n else float("nan"),
                "mae": float(np.mean(np.abs(err))) if n else float("nan"),
                "bias": float(np.mean(err)) if n else float("nan"),
            }
        )
    return bands


def gaussian_nll_um(predicted: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> float:
    """Mean Gaussian negative log-likelihood of held-out depths, nats, constant included.

    Parameters
    ----------
    predicted, sigma, true : (N,) array-like
        Depths and standard deviations in um; a sigma below 1e-12 um is raised to it.
    """
    s = np.maximum(np.asarray(sigma, np.float64), 1e-12)
    err = np.asarray(predicted, np.float64) - np.asarray(true, np.float64)
    return float(np.mean(0.5 * np.log(2 * np.pi * s**2) + err**2 / (2 * s**2)))


def held_out_metrics(predicted: np.ndarray, sigma: np.ndarray, true: np.ndarray) -> dict[str, Any]:
    """`regression_metrics` and `uncertainty_metrics` of held-out predictions in one dict."""
    return {**regression_metrics(predicted, true), **uncertainty_metrics(predicted, sigma, true)}
