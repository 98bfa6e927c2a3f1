"""What watch and the focus lock need of an estimator, and what they read of a frame.

`LiveEstimator` is the estimator's side (`microdepth.predict.DepthEstimator`,
or a stand-in such as `microdepth.live.truth.TrueDepthEstimator`);
`LivePrediction` what is read of one frame's prediction; `measure` turns one
frame out of the estimator's stream into the numbers a row holds.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Iterable
from typing import Protocol

from microdepth.calibration import Uncertainty
from microdepth.predict import Streamed, StreamFrame, StreamPrediction
from microdepth.tracking import DepthKalman

__all__ = [
    "NO_MATCH",
    "LiveEstimator",
    "LiveMeta",
    "LivePrediction",
    "Match",
    "Measured",
    "measure",
]

#: A frame's match against a z-stack reference: refined depth and sigma (um), chi2, r2 and
#: whether it was refined (NaN and None without a reference).
Match = tuple[float, float, float, float, "bool | None"]
NO_MATCH: Match = (math.nan, math.nan, math.nan, math.nan, None)
#: What `measure` gives for one frame: depth, sigma, status, detail and the `Match`.
Measured = tuple[float, float, str, str, Match]


class LivePrediction(StreamPrediction, Protocol):
    """What watch and the lock read of one frame's prediction
    (`microdepth.predict.FramePrediction`, or a stand-in's): the filter's fields
    (`microdepth.predict.StreamPrediction`), the reason and the reference match."""

    @property
    def detail(self) -> str: ...
    @property
    def refined_depth_um(self) -> float: ...
    @property
    def refined_sigma_um(self) -> float: ...
    @property
    def match_chi2(self) -> float: ...
    @property
    def match_r2(self) -> float: ...
    @property
    def refined(self) -> bool | None: ...


class _ModelName(Protocol):
    @property
    def name(self) -> str: ...


class LiveMeta(Protocol):
    """What watch and the lock read of a checkpoint's metadata."""

    @property
    def model(self) -> _ModelName: ...
    @property
    def uncertainty(self) -> Uncertainty: ...


class LiveEstimator(Protocol):
    """What watch and the lock need of an estimator: `microdepth.predict.DepthEstimator`,
    or a stand-in such as `microdepth.live.truth.TrueDepthEstimator`.

    ``stream`` predicts frames as they come (`DepthEstimator.stream`);
    ``meta`` names the model and holds the validation error; ``reference``
    (a z-stack reference or None) adds the match columns; ``depth_range_um``
    is the trained depth range (None: unknown); ``preprocess``, ``roi_size``
    and ``image_size`` size the warm-up frame (the ROI's side when frames are
    preprocessed, else the network's input side).
    """

    @property
    def meta(self) -> LiveMeta: ...
    @property
    def reference(self) -> object | None: ...
    @property
    def depth_range_um(self) -> tuple[float, float] | None: ...
    @property
    def preprocess(self) -> bool: ...
    @property
    def roi_size(self) -> int: ...
    @property
    def image_size(self) -> int: ...

    def stream(
        self,
        frames: Iterable[StreamFrame],
        *,
        batch_size: int = ...,
        kalman: DepthKalman | None = ...,
    ) -> Generator[Streamed[LivePrediction], None, None]: ...


def measure(out: Streamed[LivePrediction]) -> Measured:
    """(depth, sigma, status, detail, match) of one streamed frame; NaN depth and
    ``bad_frame`` for a frame that could not be read or used; the match against
    the estimator's reference (`NO_MATCH` without one)."""
    pred = out.prediction
    if pred is None:
        return math.nan, math.nan, "bad_frame", out.problem, NO_MATCH
    measured = float(pred.depth_um), float(pred.sigma_um), str(pred.status), str(pred.detail)
    if pred.refined is None:
        return (*measured, NO_MATCH)
    match: Match = (
        float(pred.refined_depth_um), float(pred.refined_sigma_um), float(pred.match_chi2),
        float(pred.match_r2), bool(pred.refined),
    )  # fmt: skip
    return (*measured, match)
