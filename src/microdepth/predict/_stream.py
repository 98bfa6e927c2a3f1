"""One prediction stream: frames in, predictions out in batches, the Kalman filter optional.

`stream_frames` is the loop behind `microdepth.predict.DepthEstimator.stream`
(and a stand-in estimator's, `microdepth.live.truth.TrueDepthEstimator`):
each frame is prepared as it arrives, the prepared ones run through the
model ``batch_size`` at a time, and the results come back in input order,
each as soon as the frames before it are done. A frame that cannot be read
or prepared gives no prediction (`Streamed.problem` says why) and the
others go on. With a `microdepth.tracking.DepthKalman`, every frame
updates it at its time: an ``ok`` depth with its sigma, any other frame
only predicting, so each filtered depth uses the frames up to its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

from microdepth._errors import ConfigError, MicrodepthError
from microdepth.predict._frames import problem_of
from microdepth.tracking import DepthKalman

__all__ = ["StreamFrame", "StreamPrediction", "Streamed", "stream_frames"]

_NAN = float("nan")


class StreamPrediction(Protocol):
    """What the filter reads of a prediction."""

    @property
    def depth_um(self) -> float: ...
    @property
    def sigma_um(self) -> float: ...
    @property
    def status(self) -> str: ...


P = TypeVar("P", bound=StreamPrediction)
P_co = TypeVar("P_co", bound=StreamPrediction, covariant=True)
R = TypeVar("R")


@dataclass(frozen=True)
class StreamFrame:
    """One frame into a stream: the frame, its name in messages and its time.

    ``image`` is a raw (H, W) or (H, W, C) frame or the path of a frame file;
    ``source`` names it in error messages (default ``frame N``, N its place
    in the stream); ``time_s`` is its time for the filter, s (default: the
    filter's ``frame_interval_s`` after the previous frame); a non-empty
    ``problem`` marks a frame that could not be read, which gives no
    prediction and only moves the filter on in time.
    """

    image: Any
    source: object = None
    time_s: float | None = None
    problem: str = ""


@dataclass(frozen=True)
class Streamed(Generic[P_co]):
    """One frame out of a stream.

    ``index`` is its place in the stream (from 0) and ``frame`` what came
    in; ``prediction`` None means the frame could not be read or prepared,
    and ``problem`` says why. ``filtered_depth_um``, ``filtered_sigma_um``
    (um) and ``time_s`` (s) are the filter's after this frame (NaN without a
    filter, or before its first ``ok`` depth).
    """

    index: int
    frame: StreamFrame
    prediction: P_co | None
    problem: str = ""
    filtered_depth_um: float = _NAN
    filtered_sigma_um: float = _NAN
    time_s: float = _NAN


def _as_item(index: int, item: object) -> StreamFrame:
    if isinstance(item, StreamFrame):
        return item if item.source is not None else StreamFrame(
            item.image, f"frame {index}", item.time_s, item.problem
        )  # fmt: skip
    return StreamFrame(item, f"frame {index}")


def _filtered(kalman: DepthKalman | None, out: Streamed[P]) -> Streamed[P]:
    """``out`` with the filter's depth after it (the filter updated at its time)."""
    if kalman is None:
        return out
    pred = out.prediction
    depth = _NAN if pred is None else float(pred.depth_um)
    sigma = _NAN if pred is None else float(pred.sigma_um)
    good = pred is not None and pred.status == "ok" and math.isfinite(depth)
    if good and not math.isfinite(sigma) and kalman.measurement_sigma_um is None:
        raise ConfigError(
            "the model gives no sigma_um and its checkpoint no validation "
            "error: give the filter a measurement sigma (--sigma) or --no-track"
        )
    fd, fs = kalman.update(depth if good else _NAN, sigma, out.frame.time_s)
    t = out.frame.time_s if out.frame.time_s is not None else kalman.time_s
    return Streamed(out.index, out.frame, pred, out.problem, fd, fs, float(t or 0.0))


def stream_frames(
    frames: Iterable[object],
    prepare: Callable[[StreamFrame], R],
    run: Callable[[list[R]], Sequence[P]],
    *,
    batch_size: int = 32,
    kalman: DepthKalman | None = None,
) -> Iterator[Streamed[P]]:
    """Predictions of ``frames`` (raw frames, paths or `StreamFrame`), in their order.

    ``prepare`` makes one frame ready for the model (raising a
    `microdepth._errors.MicrodepthError` for one it cannot use); ``run``
    predicts a list of prepared frames at once, one prediction each, in
    order. Up to ``batch_size`` prepared frames wait for their batch; the
    last batch runs when ``frames`` ends. Nothing is read ahead of a full
    batch, so with ``batch_size=1`` each frame's result comes before the next
    frame is asked for. ``kalman`` (optional) is updated with each frame in
    turn (`Streamed.filtered_depth_um`).
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size must be at least 1, got {batch_size!r}")
    pending: list[tuple[int, StreamFrame, R | None, str]] = []

    def flush() -> Iterator[Streamed[P]]:
        ready = [r for _, _, r, _ in pending if r is not None]
        done = iter(run(ready) if ready else ())
        for index, item, r, problem in pending:
            pred = next(done) if r is not None else None
            yield _filtered(kalman, Streamed(index, item, pred, problem))
        pending.clear()

    n_ready = 0
    for index, raw in enumerate(frames):
        item = _as_item(index, raw)
        prepared: R | None = None
        problem = item.problem
        if not problem:
            try:
                prepared = prepare(item)
            except MicrodepthError as exc:
                problem = problem_of(exc)
        pending.append((index, item, prepared, problem))
        n_ready += prepared is not None
        if n_ready >= batch_size or n_ready == 0:
            yield from flush()
            n_ready = 0
    yield from flush()
