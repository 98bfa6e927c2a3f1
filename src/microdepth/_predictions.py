"""What prediction returns and writes: one frame's record, a batch's, and the CSV table.

`FramePrediction` is the depth of one frame with its sigma, status and robot
box; `BatchPrediction` holds a batch of them with the fields as arrays;
`PredictionTable` is what `microdepth.predict.predict_files` gives: one CSV
row per predicted frame and one `FailedInput` per file or page that could
not be used.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

import numpy as np

from microdepth.io import atomic_write_text

__all__ = [
    "CSV_COLUMNS",
    "REFERENCE_COLUMNS",
    "TRACK_COLUMNS",
    "BatchPrediction",
    "FailedInput",
    "FramePrediction",
    "PredictionTable",
]

CSV_COLUMNS = (
    "file",
    "frame",
    "depth_um",
    "sigma_um",
    "status",
    "robot_found",
    "box_row0",
    "box_col0",
    "box_row1",
    "box_col1",
)
#: Columns `predict_files` adds when the estimator has a z-stack reference.
REFERENCE_COLUMNS = ("refined_depth_um", "refined_sigma_um", "match_chi2", "match_r2", "refined")
#: Columns `predict_files` adds with ``track=True``.
TRACK_COLUMNS = ("time_s", "filtered_depth_um", "filtered_sigma_um")

_NAN = float("nan")


@dataclass
class FramePrediction:
    """Depth of one frame, its uncertainty and status, and where the robot was found.

    ``box`` is the robot's box (row0, col0, row1, col1) in the raw frame's
    pixels, half-open: the physics branch's localisation on the network
    image, mapped back through the ROI crop and resize and clipped to the
    frame (the ROI may reach past the frame's edge, where the preprocessing
    pads it), so ``0 <= row0 <= row1 <= H`` and ``0 <= col0 <= col1 <= W``.
    ``found`` says whether that localisation found a robot; without one the
    box is the whole network image (its part inside the frame). ``float(p)``
    and ``np.asarray(p)`` give ``depth_um``, so code written for plain
    depths keeps working.

    Status and ``found`` agree one way: ``ok`` needs the raw frame to pass
    `microdepth.physics.quality.assess_frame` (unless the estimator skips it) *and*
    the robot to be found on the network image, so an ``ok`` prediction
    always has ``found``. A frame the raw-frame check passes but whose
    network image shows no robot is ``no_robot``; a refused frame may still
    have ``found`` (a robot cut by the edge is found, say).

    Attributes
    ----------
    depth_um, sigma_um : float
        Depth and its standard deviation, um (NaN for a frame that could not
        be used at all, status ``error``).
    found : bool
        Whether the physics branch's localisation found a robot on the
        network image.
    status : str
        ``ok`` or the reason for refusal (`microdepth.physics.quality.STATUSES`):
        ``no_robot``, ``multiple``, ``cut_by_edge`` from the raw frame;
        ``no_robot`` when no robot is found on the network image;
        ``out_of_range`` (`microdepth.physics.quality.out_of_range_status`);
        ``error``. The first that applies, in this order.
    detail : str
        One line saying why, for logs.
    filtered_depth_um, filtered_sigma_um, time_s : float
        Set by `DepthEstimator.track` (NaN otherwise).
    refined_depth_um, refined_sigma_um, match_chi2, match_r2 : float
        With a z-stack reference (`microdepth.reference.ZStackReference`):
        the depth refined against the stack and its sigma (the network's own
        when the frame was not refined), the match's residual-to-noise
        variance ratio and explained variance fraction (NaN without one).
    refined : bool or None
        Whether the reference refined the depth; None without a reference.
    """

    depth_um: float
    box: tuple[int, int, int, int]
    found: bool
    roi: tuple[int, int, int, int]
    sigma_um: float = _NAN
    status: str = "ok"
    detail: str = ""
    filtered_depth_um: float = _NAN
    filtered_sigma_um: float = _NAN
    time_s: float = _NAN
    refined_depth_um: float = _NAN
    refined_sigma_um: float = _NAN
    match_chi2: float = _NAN
    match_r2: float = _NAN
    refined: bool | None = None

    @property
    def ok(self) -> bool:
        """Whether the depth may steer a robot (status ``ok``)."""
        return self.status == "ok"

    @classmethod
    def unusable(cls, problem: str) -> FramePrediction:
        """The record of a frame that could not be used at all: NaN depth and
        sigma, no robot, empty boxes, status ``error`` with ``problem``."""
        empty = (0, 0, 0, 0)
        return cls(_NAN, empty, False, empty, status="error", detail=problem)

    def __float__(self) -> float:
        return float(self.depth_um)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        return np.asarray(self.depth_um, dtype=dtype or np.float64)


class BatchPrediction(Sequence[FramePrediction]):
    """The `FramePrediction` of each frame of a batch, with the fields as arrays.

    ``np.asarray(batch)`` is the ``(B,)`` depth array, so a batch can be
    compared and stored like the plain depths of earlier versions.
    """

    def __init__(self, frames: Sequence[FramePrediction]) -> None:
        self.frames = list(frames)

    @property
    def depth_um(self) -> np.ndarray:
        """(B,) float64 depths, um."""
        return np.asarray([p.depth_um for p in self.frames], np.float64)

    @property
    def sigma_um(self) -> np.ndarray:
        """(B,) float64 standard deviations, um."""
        return np.asarray([p.sigma_um for p in self.frames], np.float64)

    @property
    def status(self) -> list[str]:
        """Status of each frame."""
        return [p.status for p in self.frames]

    @property
    def ok(self) -> np.ndarray:
        """(B,) bool: status ``ok``."""
        return np.asarray([p.ok for p in self.frames], bool)

    def __len__(self) -> int:
        return len(self.frames)

    @overload
    def __getitem__(self, k: int) -> FramePrediction: ...
    @overload
    def __getitem__(self, k: slice) -> BatchPrediction: ...
    def __getitem__(self, k: int | slice) -> FramePrediction | BatchPrediction:
        if isinstance(k, slice):
            return BatchPrediction(self.frames[k])
        return self.frames[k]

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        return np.asarray(self.depth_um, dtype=dtype or np.float64)

    def __repr__(self) -> str:
        return f"BatchPrediction(depth_um={self.depth_um!r}, status={self.status!r})"


def _num(value: float) -> str:
    return f"{value:.6f}" if math.isfinite(value) else "nan"


@dataclass(frozen=True)
class FailedInput:
    """A file, or one page of a TIFF stack, that gave no prediction, and why.

    ``frame`` is the page (or frame index) within ``file``; None when the file
    as a whole could not be read.
    """

    file: str
    frame: int | None
    problem: str

    @property
    def where(self) -> str:
        """The file, and the frame within it when there is one."""
        return self.file if self.frame is None else f"{self.file} frame {self.frame}"

    def __str__(self) -> str:
        return f"{self.where}: {self.problem}"


@dataclass
class PredictionTable:
    """Result of `microdepth.predict.predict_files`: one row per frame, and the inputs
    that failed."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    failed: list[FailedInput] = field(default_factory=list)
    columns: tuple[str, ...] = CSV_COLUMNS

    def add(self, file: str, frame: int, pred: FramePrediction) -> None:
        """Append the CSV row of frame ``frame`` of ``file``."""
        r0, c0, r1, c1 = pred.box
        self.rows.append(
            {
                "file": file,
                "frame": frame,
                "depth_um": _num(pred.depth_um),
                "sigma_um": _num(pred.sigma_um),
                "status": pred.status,
                "robot_found": int(pred.found),
                "box_row0": r0,
                "box_col0": c0,
                "box_row1": r1,
                "box_col1": c1,
            }
        )
        if "refined" in self.columns:
            self.rows[-1].update(
                refined_depth_um=_num(pred.refined_depth_um),
                refined_sigma_um=_num(pred.refined_sigma_um),
                match_chi2=_num(pred.match_chi2),
                match_r2=_num(pred.match_r2),
                refined="" if pred.refined is None else int(pred.refined),
            )

    def add_track(self, row: int, time_s: float, depth_um: float, sigma_um: float) -> None:
        """Fill the `TRACK_COLUMNS` of row ``row``."""
        self.rows[row].update(
            time_s=f"{time_s:.6f}",
            filtered_depth_um=_num(depth_um),
            filtered_sigma_um=_num(sigma_um),
        )

    def write_csv(self, path: str | os.PathLike[str]) -> Path:
        """Write the rows to ``path`` atomically, a header first."""
        buf = io.StringIO()
        self.write(buf)
        return atomic_write_text(path, buf.getvalue())

    def write(self, stream: Any) -> None:
        """Write the rows as CSV to a text stream, a header first."""
        writer = csv.DictWriter(stream, fieldnames=self.columns)
        writer.writeheader()
        writer.writerows(self.rows)
