"""`predict_files`: every frame of frame files, folders and TIFF stacks to a prediction table.

The frames go through `microdepth.predict.DepthEstimator.stream` in batches,
TIFF stacks page by page (`microdepth.predict._frames.frames_of_file`); a
file or page that cannot be read or prepared is listed in the table's
``failed`` and the others go on.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from tqdm import tqdm

from microdepth._errors import ConfigError, InputError
from microdepth._predictions import (
    CSV_COLUMNS,
    REFERENCE_COLUMNS,
    TRACK_COLUMNS,
    FailedInput,
    PredictionTable,
)
from microdepth.io import list_frames
from microdepth.predict._estimator import DepthEstimator
from microdepth.predict._frames import frames_of_file
from microdepth.predict._stream import StreamFrame
from microdepth.tracking import DepthKalman

__all__ = ["predict_files"]


def predict_files(
    estimator: DepthEstimator,
    inputs: Sequence[str | os.PathLike[str]],
    *,
    batch_size: int = 32,
    progress: bool = False,
    track: bool = False,
    fps: float = 1.0,
    process_noise: float = 10.0,
) -> PredictionTable:
    """Predict every frame of the given files, folders and TIFF stacks (page by page).

    A file or page that cannot be read or prepared is recorded in ``failed``
    (a `FailedInput`: file, page, problem) and the others go on. With
    ``track`` the frames, in the order given, are one recording at ``fps``
    frames per second, filtered by the Kalman filter of
    `DepthEstimator.stream` (``time_s``, ``filtered_depth_um``,
    ``filtered_sigma_um`` columns; a failed file or page is a gap in time:
    the filter only predicts over it).
    """
    if not (math.isfinite(fps) and fps > 0):
        raise ConfigError(f"fps must be a positive number of frames per second, got {fps!r}")
    files = list_frames(inputs)
    if not files:
        raise InputError(f"no frame files found in {[str(p) for p in inputs]}")
    extra = REFERENCE_COLUMNS if estimator.reference is not None else ()
    table = PredictionTable(columns=CSV_COLUMNS + extra + (TRACK_COLUMNS if track else ()))
    places: list[tuple[str, int | None]] = []  # (file, page) of each frame of the recording

    def frames() -> Iterator[StreamFrame]:
        for path in tqdm(files, desc="predict", unit="file", disable=not progress):
            for page, frame in frames_of_file(Path(path)):
                t = len(places) / fps
                places.append((str(path), page))
                if isinstance(frame, str):
                    yield StreamFrame(None, path, t, problem=frame)
                else:
                    yield StreamFrame(frame, f"{path} frame {page}", t)

    kalman = None
    if track:
        sigma = estimator.fallback_sigma_um
        kalman = DepthKalman(process_noise, measurement_sigma_um=sigma)
    for out in estimator.stream(frames(), batch_size=batch_size, kalman=kalman):
        name, page = places[out.index]
        if out.prediction is None:
            table.failed.append(FailedInput(name, page, out.problem))
            continue
        assert page is not None  # a whole file that could not be read gives no prediction
        table.add(name, page, out.prediction)
        if track:
            table.add_track(len(table.rows) - 1, out.time_s, out.filtered_depth_um,
                            out.filtered_sigma_um)  # fmt: skip
    return table
