"""Sigma of a prediction: the uncertainty record, fitting it, and the one fallback sigma.

A checkpoint's `Uncertainty` record says how a prediction's sigma is formed
(`fit_uncertainty` fits it, `calibrated_sigma` applies it): a point model
gets its validation RMSE for every frame (``kind = "residual"``); a Gaussian
head or an ensemble keeps its own per-frame sigma, times one factor fitted
on the validation split (``kind = "model"``). `unfitted_uncertainty` is the
one rule for a model whose record was never fitted (a checkpoint written
during training, or before the record existed): the square root of its best
validation MSE stands in for the RMSE. `fallback_sigma` is the sigma of a
measurement that has none of its own (the Kalman filter of
`microdepth.tracking`, a point model's ONNX export): the record's RMSE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from microdepth._errors import FieldError

__all__ = [
    "MIN_CALIBRATION_FRAMES",
    "UNCERTAINTY_KINDS",
    "Uncertainty",
    "calibrated_sigma",
    "fallback_sigma",
    "fit_uncertainty",
    "unfitted_uncertainty",
]

#: ``residual``: the RMSE for every frame; ``model``: the model's own sigma times ``scale``.
UNCERTAINTY_KINDS = ("residual", "model")

#: Fewest held-out frames a sigma scale is fitted on; with fewer the model's sigma is unscaled.
#: (The scale is an RMS of normalised errors: from n frames its relative error is about
#: 1 / sqrt(2 n), 16 % at 20 frames, 50 % at 2.)
MIN_CALIBRATION_FRAMES = 20


def _finite(value: object) -> bool:
    return (
        isinstance(value, int | float | np.integer | np.floating)
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


@dataclass(frozen=True)
class Uncertainty:
    """How a model's predictions get their sigma; a checkpoint stores it as ``uncertainty``.

    Attributes
    ----------
    kind : {"residual", "model"}
        ``residual``: every prediction's sigma is ``residual_um``;
        ``model``: the model's own sigma times ``scale``.
    scale : float
        Factor on the model's own sigma, > 0 (1 for ``residual``).
    residual_um : float or None
        RMSE of the predictions on the frames the record was fitted on, um
        (>= 0); None when unknown.
    n : int
        Number of frames it was fitted on (0: not fitted, see
        `unfitted_uncertainty`).
    split : str
        The split those frames came from (``"val"``, or ``"train"`` for a run
        without a validation split).

    Raises
    ------
    FieldError
        A field outside its allowed values (a negative RMSE, say).
    """

    kind: str
    scale: float = 1.0
    residual_um: float | None = None
    n: int = 0
    split: str = "val"

    def __post_init__(self) -> None:
        if self.kind not in UNCERTAINTY_KINDS:
            raise FieldError("kind", " or ".join(map(repr, UNCERTAINTY_KINDS)), self.kind)
        if not _finite(self.scale) or float(self.scale) <= 0:
            raise FieldError("scale", "a finite number > 0", self.scale)
        if self.residual_um is not None and (
            not _finite(self.residual_um) or float(self.residual_um) < 0
        ):
            raise FieldError("residual_um", "a finite number >= 0 (um) or null", self.residual_um)
        if isinstance(self.n, bool) or not isinstance(self.n, int | np.integer) or self.n < 0:
            raise FieldError("n", "an integer >= 0 (frames)", self.n)
        if not isinstance(self.split, str):
            raise FieldError("split", "a split name", self.split)
        object.__setattr__(self, "scale", float(self.scale))
        if self.residual_um is not None:
            object.__setattr__(self, "residual_um", float(self.residual_um))
        object.__setattr__(self, "n", int(self.n))

    def to_dict(self) -> dict[str, Any]:
        """The JSON record: ``kind``, ``scale``, ``residual_um``, ``n``, ``split``."""
        return {
            "kind": self.kind,
            "scale": self.scale,
            "residual_um": self.residual_um,
            "n": self.n,
            "split": self.split,
        }


def _has_own_sigma(model: Any) -> bool:
    """A Gaussian head or an ensemble: the model gives each prediction a sigma."""
    return getattr(model, "head_type", "point") == "gaussian" or bool(
        getattr(model, "members", None)
    )


def fit_uncertainty(
    model: Any,
    predicted: np.ndarray,
    sigma: np.ndarray,
    true: np.ndarray,
    *,
    split: str = "val",
) -> Uncertainty:
    """The `Uncertainty` record, fitted on held-out predictions.

    A point model has no sigma of its own: every prediction gets the RMSE
    of ``predicted`` against ``true`` (``kind = "residual"``). A Gaussian
    head or an ensemble keeps its own per-frame sigma, times one factor
    ``scale = sqrt(mean(((predicted - true) / sigma)^2))`` so that the
    normalised errors have unit variance on these frames (``kind =
    "model"``; Kuleshov et al., ICML 2018, fit the same on held-out data).
    With fewer than `MIN_CALIBRATION_FRAMES` frames of a finite sigma the
    scale stays 1: the model's own sigma, unscaled (``n`` still counts the
    frames, so a reader can tell).

    Parameters
    ----------
    model : DepthRegressor
        Its head type and ensemble size decide the kind.
    predicted, sigma, true : (N,) array-like
        Depths, the model's own sigmas (NaN for a point head) and the true
        depths, um.
    split : str
        Name of the split the frames came from.
    """
    err = np.asarray(predicted, np.float64) - np.asarray(true, np.float64)
    s = np.asarray(sigma, np.float64)
    n = int(err.size)
    rmse = float(np.sqrt(np.mean(err**2))) if n else None
    if not _has_own_sigma(model):
        return Uncertainty("residual", 1.0, rmse, n, split)
    scale = 1.0
    good = np.isfinite(s) & (s > 0)
    if int(good.sum()) >= MIN_CALIBRATION_FRAMES:
        value = float(np.sqrt(np.mean((err[good] / s[good]) ** 2)))
        if math.isfinite(value) and value > 0:
            scale = value
    return Uncertainty("model", scale, rmse, n, split)


def unfitted_uncertainty(*, own_sigma: bool, best_val_mse: float | None) -> Uncertainty:
    """The record of a model whose sigma was never fitted on held-out frames.

    The square root of its best validation MSE stands in for the RMSE
    (unknown when the MSE is not a finite number >= 0); a model with a sigma
    of its own (``own_sigma``: a Gaussian head, an ensemble) keeps it
    unscaled. ``n`` is 0.
    """
    mse = float(best_val_mse) if _finite(best_val_mse) else math.nan  # type: ignore[arg-type]
    rmse = math.sqrt(mse) if mse >= 0 else None
    return Uncertainty("model" if own_sigma else "residual", 1.0, rmse, 0, "val")


def calibrated_sigma(raw_sigma: np.ndarray, uncertainty: Uncertainty) -> np.ndarray:
    """Sigma of predictions in um, as the checkpoint's `Uncertainty` record says.

    ``raw_sigma`` is the model's own (`DepthRegressor.predict_with_sigma`).
    ``kind = "residual"``: the record's RMSE for every frame (NaN when it is
    unknown); ``"model"``: ``scale * raw_sigma``.
    """
    raw = np.asarray(raw_sigma, np.float64)
    if uncertainty.kind == "residual":
        value = uncertainty.residual_um
        return np.full(raw.shape, math.nan if value is None else value)
    return raw * uncertainty.scale


def fallback_sigma(uncertainty: Uncertainty) -> float | None:
    """The sigma, um, of a measurement that has none of its own: the record's RMSE.

    None when it is unknown or 0.
    """
    value = uncertainty.residual_um
    return value if value is not None and value > 0 else None
