"""Reading a simulated microscope without Micro-Manager, with the answers known.

`ScopeSource` yields the frames of a `microdepth.live.microscope.SimulatedMicroscope`
each rendered when the reader asks for it (`SimulatedMicroscope.source`).

`TrueDepthEstimator` stands where a `microdepth.predict.DepthEstimator`
stands (``stream``, ``meta``, ``depth_range_um``) for frames of a
simulated microscope (`microdepth.live.microscope.SimulatedMicroscope`): it looks
each image up among the frames the microscope rendered and returns the
depth that frame was exposed at plus ``N(0, sigma_um^2)`` noise from the
generator it was given. With it the quality of a focus lock is a property
of the controller alone, measured against an estimate of known error
(``sigma_um`` is its RMSE), not of how well a model trained.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from microdepth._errors import ConfigError
from microdepth.calibration import Uncertainty
from microdepth.live.sources import Frame, FrameSource
from microdepth.predict import Streamed, StreamFrame, stream_frames
from microdepth.tracking import DepthKalman

__all__ = ["ScopeSource", "TrueDepthEstimator", "TruePrediction"]


class _Shot(Protocol):
    """What a frame showed (`microdepth.live.microscope.Exposure`)."""

    @property
    def index(self) -> int: ...
    @property
    def time_s(self) -> float: ...
    @property
    def stage_um(self) -> float: ...
    @property
    def depth_um(self) -> float: ...
    @property
    def in_view(self) -> bool: ...


class _Scope(Protocol):
    size: int

    def exposure_of(self, image: np.ndarray) -> _Shot | None: ...


class _Camera(Protocol):
    def frames(self, n: int | None) -> Iterator[tuple[np.ndarray, _Shot]]: ...


class ScopeSource(FrameSource):
    """The frames of a simulated microscope, each rendered when asked for (after
    the reader has dealt with the last one), times from 0; ``stage=False``
    leaves `Frame.stage_um` NaN (a camera that does not record the stage)."""

    def __init__(self, scope: _Camera, max_frames: int | None = None, *, stage: bool = True):
        self.scope, self.max_frames, self.stage = scope, max_frames, bool(stage)

    def __iter__(self) -> Iterator[Frame]:
        t0: float | None = None
        for index, (image, shot) in enumerate(self.scope.frames(self.max_frames)):
            t0 = shot.time_s if t0 is None else t0
            stage = shot.stage_um if self.stage else math.nan
            yield Frame(index, shot.time_s - t0, image, f"sim#{shot.index}", stage_um=stage)


@dataclass(frozen=True)
class TruePrediction:
    """One frame's estimate: the fields `microdepth.live.watch` reads.

    ``status``: ``ok``; ``no_robot`` (the robot out of view, or an image the
    microscope did not render); ``out_of_range`` (the true depth outside
    ``depth_range_um``, as a model refuses depths it was not trained on).
    The match fields are those of an estimator without a z-stack reference
    (NaN, ``refined`` None).
    """

    depth_um: float
    sigma_um: float
    status: str
    found: bool
    detail: str = ""
    refined_depth_um: float = math.nan
    refined_sigma_um: float = math.nan
    match_chi2: float = math.nan
    match_r2: float = math.nan
    refined: bool | None = None


@dataclass(frozen=True)
class _ModelName:
    name: str


@dataclass(frozen=True)
class _Meta:
    model: _ModelName
    uncertainty: Uncertainty
    depth_range_um: tuple[float, float] | None


class TrueDepthEstimator:
    """The true depth of each frame plus Gaussian noise of a known sigma.

    Parameters
    ----------
    scope : SimulatedMicroscope
        The microscope whose frames are estimated (`exposure_of` finds them).
    sigma_um : float
        Standard deviation of the noise added to the true depth, um (>= 0);
        also each estimate's ``sigma_um`` and the record's RMSE.
    rng : numpy.random.Generator
        Draws the noise.
    depth_range_um : (float, float), optional
        The "trained" depth range: a frame outside it is ``out_of_range``.
    """

    preprocess = False
    #: No z-stack reference: the CSVs get no match columns.
    reference: object | None = None

    def __init__(
        self,
        scope: _Scope,
        sigma_um: float,
        rng: np.random.Generator,
        *,
        depth_range_um: tuple[float, float] | None = None,
    ) -> None:
        if not (math.isfinite(sigma_um) and sigma_um >= 0):
            raise ConfigError(f"TrueDepthEstimator: sigma_um must be >= 0, got {sigma_um!r}")
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        if depth_range_um is not None and not depth_range_um[0] < depth_range_um[1]:
            raise ConfigError(f"depth_range_um needs LO < HI, got {depth_range_um!r}")
        self.scope, self.sigma_um, self.rng = scope, float(sigma_um), rng
        self.depth_range_um = None if depth_range_um is None else (
            float(depth_range_um[0]), float(depth_range_um[1])
        )  # fmt: skip
        self.image_size = self.roi_size = int(scope.size)
        name = _ModelName(f"true depth + N(0, {self.sigma_um:g} um)")
        record = Uncertainty("residual", residual_um=self.sigma_um)
        self.meta = _Meta(name, record, self.depth_range_um)

    def predict(self, image: np.ndarray) -> TruePrediction:
        """The estimate of one (H, W) frame: its true depth + noise, um."""
        shot = self.scope.exposure_of(np.asarray(image))
        if shot is None or not shot.in_view:
            what = "not a frame of this microscope" if shot is None else "robot out of view"
            return TruePrediction(math.nan, math.nan, "no_robot", False, what)
        depth = float(shot.depth_um) + self.sigma_um * float(self.rng.standard_normal())
        lo, hi = self.depth_range_um or (-math.inf, math.inf)
        if not lo <= shot.depth_um <= hi:
            detail = f"true depth {shot.depth_um:.2f} um outside {lo:g} .. {hi:g} um"
            return TruePrediction(depth, self.sigma_um, "out_of_range", True, detail)
        return TruePrediction(depth, self.sigma_um, "ok", True)

    def predict_detailed(self, images: Sequence[Any]) -> list[TruePrediction]:
        """`predict` of each image, in order."""
        return [self.predict(image) for image in images]

    def stream(
        self,
        frames: Iterable[StreamFrame],
        *,
        batch_size: int = 1,
        kalman: DepthKalman | None = None,
    ) -> Generator[Streamed[TruePrediction], None, None]:
        """`predict` of each frame as it comes, through the loop of
        `microdepth.predict.DepthEstimator.stream` (the filter optional)."""

        def run(images: list[np.ndarray]) -> list[TruePrediction]:
            return self.predict_detailed(images)

        yield from stream_frames(
            frames, lambda item: np.asarray(item.image), run, batch_size=batch_size, kalman=kalman
        )
