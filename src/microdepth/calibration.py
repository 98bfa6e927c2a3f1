"""Sigma of a prediction: fitting it on held-out frames, and the one fallback sigma.

A checkpoint's ``uncertainty`` record says how a prediction's sigma is formed
(`fit_uncertainty` writes it, `calibrated_sigma` applies it): a point model
gets its validation RMSE for every frame; a Gaussian head or an ensemble
keeps its own per-frame sigma, times one factor fitted on the validation
split. `fallback_sigma` is the one rule for a measurement whose sigma is
unknown (the Kalman filter of `microdepth.tracking`, a point model's ONNX
export): the record's validation RMSE, or the square root of the best
validation MSE of a checkpoint written before the record existed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["calibrated_sigma", "fallback_sigma", "fit_uncertainty"]


def fit_uncertainty(
    model: Any,
    predicted: np.ndarray,
    sigma: np.ndarray,
    true: np.ndarray,
    *,
    split: str = "val",
) -> dict[str, Any]:
    """The checkpoint's ``uncertainty`` record, fitted on held-out predictions.

    A point model has no sigma of its own: every prediction gets the RMSE
    of ``predicted`` against ``true`` (``kind = "residual"``). A Gaussian
    head or an ensemble keeps its own per-frame sigma, times one factor
    ``scale = sqrt(mean(((predicted - true) / sigma)^2))`` so that the
    normalised errors have unit variance on these frames (``kind =
    "model"``; Kuleshov et al., ICML 2018, fit the same on held-out data).
    With fewer than two frames the scale stays 1.

    Returns
    -------
    dict
        ``kind``, ``scale``, ``residual_um``, ``n``, ``split``.
    """
    err = np.asarray(predicted, np.float64) - np.asarray(true, np.float64)
    s = np.asarray(sigma, np.float64)
    n = int(err.size)
    rmse = float(np.sqrt(np.mean(err**2))) if n else float("nan")
    own = getattr(model, "head_type", "point") == "gaussian" or bool(
        getattr(model, "members", None)
    )
    if not own:
        return {"kind": "residual", "scale": 1.0, "residual_um": rmse, "n": n, "split": split}
    scale = 1.0
    good = np.isfinite(s) & (s > 0)
    if int(good.sum()) >= 2:
        value = float(np.sqrt(np.mean((err[good] / s[good]) ** 2)))
        if math.isfinite(value) and value > 0:
            scale = value
    return {"kind": "model", "scale": scale, "residual_um": rmse, "n": n, "split": split}


def calibrated_sigma(raw_sigma: np.ndarray, meta: dict[str, Any]) -> np.ndarray:
    """Sigma of predictions in um, as the checkpoint's ``uncertainty`` record says.

    ``raw_sigma`` is the model's own (`DepthRegressor.predict_with_sigma`).
    ``kind = "residual"``: the validation RMSE for every frame; ``"model"``:
    ``scale * raw_sigma``. A checkpoint without the record (written before
    it existed) gives the model's raw sigma, or the square root of its best
    validation MSE for a point model.
    """
    raw = np.asarray(raw_sigma, np.float64)
    rec = meta.get("uncertainty")
    if isinstance(rec, dict) and rec.get("kind") == "residual":
        return np.full(raw.shape, float(rec.get("residual_um", float("nan"))))
    if isinstance(rec, dict):
        return raw * float(rec.get("scale", 1.0))
    if np.all(np.isnan(raw)):
        value = fallback_sigma(meta)
        return np.full(raw.shape, math.nan if value is None else value)
    return raw


def fallback_sigma(meta: dict[str, Any]) -> float | None:
    """The sigma, um, of a measurement that has none of its own: the validation RMSE.

    The ``uncertainty`` record's ``residual_um`` or, for a checkpoint written
    before the record existed, the square root of ``metrics.best_val_mse``.
    None when neither is a positive finite number.
    """
    rec = meta.get("uncertainty") or {}
    value = rec.get("residual_um") if isinstance(rec, dict) else None
    if value is None:
        mse = (meta.get("metrics") or {}).get("best_val_mse")
        try:
            value = math.sqrt(float(mse)) if mse is not None and float(mse) >= 0 else None
        except (TypeError, ValueError):
            value = None
    try:
        value = None if value is None else float(value)
    except (TypeError, ValueError):
        return None
    return value if value is not None and math.isfinite(value) and value > 0 else None
