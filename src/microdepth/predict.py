"""Prediction: depth, sigma and status of raw frames from a checkpoint, CSV output, ONNX export.

`DepthEstimator` runs exactly the path of training: the preprocessing the
checkpoint records (`microdepth.preprocess.preprocess_frame` with its ROI and
output size, or a plain resize), then the model, physics branch included,
in its inference form (`microdepth.models.inference_form`: batch norms
folded into the convolutions, the faster memory layout; the same depths to
float32 rounding). Every prediction carries

``depth_um``
    the model's depth;
``sigma_um``
    its standard deviation, as the checkpoint's ``uncertainty`` record
    says (`microdepth.calibration.calibrated_sigma`): a Gaussian head's or an
    ensemble's own sigma calibrated on the validation split, or a point
    model's validation RMSE;
``status``
    ``ok``, or why the depth should not steer a robot
    (`microdepth.quality`): ``no_robot``, ``multiple``, ``cut_by_edge``
    (judged on the raw frame before the model runs) or ``out_of_range``
    (the depth's 1-sigma interval leaves the training depth range stored in
    the checkpoint). The depth and sigma are reported either way, for
    inspection; a controller reads them only when the status is ``ok``.

`DepthEstimator.track` runs a constant-velocity Kalman filter
(`microdepth.tracking`) over a sequence of frames, refused frames only
predicting.

`predict_files` reads frame files, folders and TIFF stacks, keeps every good
row when some files are bad and lists the bad ones. `export_onnx` writes the
whole model to ONNX. For the physics models the robot localisation (Gaussian
blur, Otsu threshold, OpenCV contours) is not a tensor program and stays
outside the graph: the exported model takes the robot boxes as a second
input, ``boxes`` ``(B, 4)`` int64 from `microdepth.physics.locate_robots`,
and computes the grid, the six focus measures, the normalisation, the
backbone and the fused head inside the graph.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, overload

import cv2
import numpy as np
import torch
from torch import nn

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, FrameError, InputError, MicrodepthError
from microdepth._kernels import thread_pool
from microdepth.calibration import calibrated_sigma, fallback_sigma
from microdepth.models import DeepEnsemble, DepthRegressor, inference_form

__all__ = [
    "BatchPrediction",
    "DepthEstimator",
    "FramePrediction",
    "PredictionTable",
    "export_onnx",
    "predict_files",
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
#: Columns `predict_files` adds with ``track=True``.
TRACK_COLUMNS = ("time_s", "filtered_depth_um", "filtered_sigma_um")

_NAN = float("nan")


@dataclass
class FramePrediction:
    """Depth of one frame, its uncertainty and status, and where the robot was found.

    ``box`` is the robot's box (row0, col0, row1, col1) in the raw frame's
    pixels: the physics branch's localisation on the network image, mapped
    back through the ROI crop and resize. ``float(p)`` and ``np.asarray(p)``
    give ``depth_um``, so code written for plain depths keeps working.

    Attributes
    ----------
    depth_um, sigma_um : float
        Depth and its standard deviation, um (NaN for a frame that could not
        be used at all, status ``error``).
    status : str
        ``ok`` or the reason for refusal (`microdepth.quality.STATUSES`).
    detail : str
        One line saying why, for logs.
    filtered_depth_um, filtered_sigma_um, time_s : float
        Set by `DepthEstimator.track` (NaN otherwise).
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

    @property
    def ok(self) -> bool:
        """Whether the depth may steer a robot (status ``ok``)."""
        return self.status == "ok"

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


@dataclass
class _Prepared:
    """A frame made ready for the model, with the verdict on the raw frame
    (the frame check, still running on the side thread while ``check`` is set)."""

    image: np.ndarray
    roi: tuple[int, int, int, int]
    status: str = "ok"
    detail: str = ""
    check: Future[tuple[str, str]] | None = None

    def verdict(self) -> tuple[str, str]:
        """Status and reason, once the check is done; a check that failed on a
        frame the preparation could use gives ``error``."""
        if self.check is not None:
            try:
                self.status, self.detail = self.check.result()
            except MicrodepthError as exc:
                self.status, self.detail = "error", getattr(exc, "problem", None) or str(exc)
            self.check = None
        return self.status, self.detail


def _side_thread() -> ThreadPoolExecutor:
    """One worker thread, shared, for work that overlaps a frame's preparation."""
    return thread_pool("check", 1)


class DepthEstimator:
    """A trained model with its preprocessing: raw frames in; depth, sigma and status out.

    Parameters
    ----------
    model : DepthRegressor
    meta : dict
        The checkpoint metadata (``preprocess``, ``uncertainty``,
        ``depth_range_um`` and ``robot_span_px`` are used when present).
    device : str
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.
    check_frames : bool
        Judge each raw frame with `microdepth.quality.assess_frame` (about
        1.5 ms per 256x256 frame and 2 ms per 488x678 frame on one CPU core,
        on a second thread while the frame is prepared, its robot located and
        its physics features computed); False reports every frame ``ok``
        unless its depth is out of range.
    range_sigmas : float
        A depth is ``out_of_range`` when ``depth -+ range_sigmas * sigma``
        leaves the training depth range.
    optimise : bool
        Predict with `microdepth.models.inference_form` of the model: batch
        norms folded into the convolutions, max pools over channels-last
        memory and, on CPU, the faster of the two memory layouts for one
        frame, timed once here (0.5-0.7 s for a ResNet18 at 224 px on a
        2-core Xeon). The same depths to float32 rounding, in about 0.8x a
        ResNet18's time at 224 px there; the form is a copy, so the weights
        are held twice. False runs the model as given.

    Attributes
    ----------
    model : DepthRegressor
        The model as given (on ``device``, in eval mode).
    layout : str
        Memory layout the predictions run in (``"contiguous"`` or
        ``"channels_last"``).

    Examples
    --------
    >>> est = DepthEstimator.from_checkpoint("runs/robot1")  # doctest: +SKIP
    >>> p = est.predict(frame)  # (H, W) frame, any dtype  # doctest: +SKIP
    >>> p.depth_um, p.sigma_um, p.status  # doctest: +SKIP
    (3.27, 0.21, 'ok')
    """

    def __init__(
        self,
        model: nn.Module,
        meta: dict[str, Any],
        device: str = "auto",
        *,
        check_frames: bool = True,
        range_sigmas: float = 1.0,
        optimise: bool = True,
    ) -> None:
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if not (math.isfinite(range_sigmas) and range_sigmas >= 0):
            raise ConfigError(f"range_sigmas must be a number >= 0, got {range_sigmas!r}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self._net: nn.Module = self.model
        if optimise and isinstance(model, DepthRegressor):
            layout = "auto" if self.device.type == "cpu" else "contiguous"
            self._net = inference_form(model, layout)
        self.layout = str(getattr(self._net, "inference_layout", "contiguous"))
        self.meta = meta
        pre = meta.get("preprocess", {})
        self.image_size = int(pre.get("image_size", getattr(model, "image_size", 224)))
        self.roi_size = int(pre.get("roi_size", 256))
        self.preprocess = bool(pre.get("enabled", True))
        self.check_frames = bool(check_frames)
        self.range_sigmas = float(range_sigmas)
        rng = meta.get("depth_range_um")
        self.depth_range_um: tuple[float, float] | None = (
            (float(rng[0]), float(rng[1])) if rng is not None and rng[0] < rng[1] else None
        )
        span = meta.get("robot_span_px")
        self.robot_span_px: float | None = None if span is None else float(span)

    @property
    def inference_model(self) -> nn.Module:
        """The module predictions run: `model`'s inference form, or `model` itself
        without ``optimise``."""
        return self._net

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], device: str = "auto", **options: Any
    ) -> DepthEstimator:
        """Load a run folder or ``.safetensors`` checkpoint (no code is executed).

        ``options`` go to the constructor (``check_frames``, ``range_sigmas``,
        ``optimise``).
        """
        model, meta = ckpt.load_model(path)
        return cls(model, meta, device=device, **options)

    def prepare(
        self, frame: np.ndarray, *, source: object = "frame"
    ) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """Raw frame -> network image ``(S, S)`` float32 in [0, 1] and its ROI in the frame.

        Identical to `microdepth.data.FrameDataset`'s preparation of training frames.
        """
        from microdepth.io import to_gray
        from microdepth.preprocess import preprocess_frame

        arr = np.asarray(frame)
        if arr.ndim not in (2, 3):
            raise FrameError(
                source, f"expected one (H, W) or (H, W, C) frame, got shape {arr.shape}"
            )
        size = self.image_size
        if self.preprocess:
            res = preprocess_frame(arr, roi_size=self.roi_size, out_size=size, source=source)
            image, roi = np.asarray(res.image, np.float32), tuple(int(v) for v in res.roi)
        else:
            gray = to_gray(arr, source=source)
            roi = (0, 0, gray.shape[0], gray.shape[1])
            image = np.asarray(
                gray
                if gray.shape == (size, size)
                else cv2.resize(gray, (size, size), interpolation=cv2.INTER_AREA),
                np.float32,
            )
        if not np.all(np.isfinite(image)):
            raise FrameError(source, "prepared image holds NaN or Inf pixels")
        r0, c0, r1, c1 = roi
        return np.clip(image, 0.0, 1.0).astype(np.float32), (r0, c0, r1, c1)

    def assess(self, frame: np.ndarray, *, source: object = "frame") -> tuple[str, str]:
        """Status and reason of a raw frame before the model (`microdepth.quality.assess_frame`)."""
        from microdepth.io import to_gray
        from microdepth.quality import assess_frame

        arr = np.asarray(frame)
        # 8-bit gray frames go as they are: the check works on 8-bit levels
        gray = arr if arr.ndim == 2 and arr.dtype == np.uint8 else to_gray(arr, source=source)
        q = assess_frame(gray, robot_span_px=self.robot_span_px, source=source)
        return q.status, q.message

    def _prepare(self, frame: np.ndarray, source: object) -> _Prepared:
        if not self.check_frames:
            image, roi = self.prepare(frame, source=source)
            return _Prepared(image, roi, "ok", "")
        # The check and the preparation read the same raw frame and share
        # nothing: the check runs on a second thread meanwhile (their compiled
        # and OpenCV parts release the GIL), which takes it off the latency.
        # Its verdict is read only when the depth is reported (`_finish`), so
        # it also overlaps the localisation and the physics branch.
        check = _side_thread().submit(self.assess, frame, source=source)
        try:
            image, roi = self.prepare(frame, source=source)
        except BaseException:
            check.exception()  # let the check finish before the error goes up
            raise
        return _Prepared(image, roi, check=check)

    def _run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Depths, calibrated sigmas, robot boxes and found flags of prepared images."""
        from microdepth.physics import locate_robots

        x = torch.from_numpy(np.ascontiguousarray(images, np.float32))[:, None].to(self.device)
        boxes, found = locate_robots(x[:, 0])
        model: Any = self._net
        with torch.inference_mode():
            if isinstance(model, DepthRegressor):
                depth, sigma = model.predict_with_sigma(x, boxes.to(self.device))
            else:
                depth = model(x, boxes.to(self.device))
                sigma = torch.full_like(depth, _NAN)
        raw = sigma.float().cpu().numpy().astype(np.float64)
        return (
            depth.float().cpu().numpy().astype(np.float64),
            calibrated_sigma(raw, self.meta),
            boxes.numpy(),
            found.numpy(),
        )

    def _finish(
        self,
        prepared: Sequence[_Prepared],
        depth: np.ndarray,
        sigma: np.ndarray,
        boxes: np.ndarray,
        found: np.ndarray,
    ) -> list[FramePrediction]:
        from microdepth.quality import out_of_range_status

        out = []
        for p, d, s, box, ok in zip(prepared, depth, sigma, boxes, found, strict=True):
            status, detail = p.verdict()
            if status == "ok" and self.depth_range_um is not None:
                if out_of_range_status(d, s, self.depth_range_um, k=self.range_sigmas) != "ok":
                    lo, hi = self.depth_range_um
                    status = "out_of_range"
                    detail = (
                        f"{d:.3f} +- {self.range_sigmas:g} x {s:.3f} um leaves the trained "
                        f"range {lo:.3f} .. {hi:.3f} um"
                    )
            out.append(
                FramePrediction(
                    float(d),
                    self._to_frame(box, p.roi),
                    bool(ok),
                    p.roi,
                    sigma_um=float(s),
                    status=status,
                    detail=detail,
                )
            )
        return out

    def predict(self, frame: np.ndarray) -> FramePrediction:
        """Depth, sigma and status of one raw frame ``(H, W)`` or ``(H, W, C)``, any dtype.

        ``float(est.predict(frame))`` is the depth in um.
        """
        return self.predict_batch([frame])[0]

    def predict_batch(self, frames: Sequence[np.ndarray] | np.ndarray) -> BatchPrediction:
        """Predictions of raw frames (a list, or a ``(B, H, W)`` array).

        ``np.asarray(result)`` is the ``(B,)`` float64 depth array;
        ``result.sigma_um`` and ``result.status`` hold the rest.

        Raises
        ------
        FrameError
            For a frame that cannot be used at all (wrong shape, constant).
        """
        if isinstance(frames, np.ndarray) and frames.ndim == 2:
            raise InputError(
                "predict_batch takes a sequence of frames or a (B, H, W) array; "
                "use predict() for one (H, W) frame"
            )
        if len(frames) == 0:
            return BatchPrediction([])
        prepared = [self._prepare(f, f"frame {i}") for i, f in enumerate(frames)]
        images = np.stack([p.image for p in prepared])
        return BatchPrediction(self._finish(prepared, *self._run(images)))

    def predict_detailed(self, frames: Sequence[np.ndarray] | np.ndarray) -> list[FramePrediction]:
        """`predict_batch` as a list of `FramePrediction`."""
        return list(self.predict_batch(frames))

    def track(
        self,
        frames: Iterable[np.ndarray],
        times: Sequence[float] | np.ndarray | None = None,
        *,
        process_noise: float = 10.0,
        batch_size: int = 32,
        **kalman: Any,
    ) -> list[FramePrediction]:
        """Predict a sequence of frames and filter the depths over time.

        A constant-velocity Kalman filter (`microdepth.tracking.filter_series`)
        takes each ``ok`` frame's depth and sigma; a refused frame (any
        other status, or a frame that cannot be used at all, reported with
        status ``error``) only predicts. The filter is causal: each filtered
        depth uses the frames up to its own.

        Parameters
        ----------
        frames : iterable of (H, W) or (H, W, C) arrays
            In recording order (a list, a ``(N, H, W)`` array, a generator).
        times : (N,) array, optional
            Frame times in seconds, non-decreasing; default ``0, 1, 2, ...``
            (or ``frame_interval_s`` apart when given in ``kalman``).
        process_noise : float
            Acceleration noise density of the filter, um^2/s^3
            (`microdepth.tracking.DepthKalman`).
        batch_size : int
            Frames run through the model at once.
        **kalman
            Further `microdepth.tracking.DepthKalman` options (``gate``, ...).

        Returns
        -------
        list of FramePrediction
            One per frame, with the raw ``depth_um`` / ``sigma_um`` and the
            filtered ``filtered_depth_um`` / ``filtered_sigma_um`` and ``time_s``.
        """
        from microdepth.tracking import filter_series

        if batch_size < 1:
            raise ConfigError(f"batch_size must be at least 1, got {batch_size!r}")
        preds: list[FramePrediction] = []
        pending: list[_Prepared | FramePrediction] = []

        def flush() -> None:
            ready = [p for p in pending if isinstance(p, _Prepared)]
            done: Iterator[FramePrediction] = iter(())
            if ready:
                images = np.stack([p.image for p in ready])
                done = iter(self._finish(ready, *self._run(images)))
            for p in pending:
                preds.append(next(done) if isinstance(p, _Prepared) else p)
            pending.clear()

        for i, frame in enumerate(frames):
            try:
                pending.append(self._prepare(frame, f"frame {i}"))
            except MicrodepthError as exc:
                problem = getattr(exc, "problem", None) or str(exc)
                nan_box = (0, 0, 0, 0)
                pending.append(
                    FramePrediction(_NAN, nan_box, False, nan_box, status="error", detail=problem)
                )
            if len(pending) >= batch_size:
                flush()
        flush()
        if not preds:
            return preds
        depth = np.asarray([p.depth_um if p.ok else _NAN for p in preds], np.float64)
        sigma = np.asarray([p.sigma_um for p in preds], np.float64)
        if times is None:
            step = float(kalman.get("frame_interval_s", 1.0))
            t = step * np.arange(len(preds), dtype=np.float64)
        else:
            t = np.asarray(times, np.float64)
            if t.shape != (len(preds),):
                raise InputError(
                    f"times has shape {t.shape}, expected ({len(preds)},), one per frame"
                )
        kalman.setdefault("measurement_sigma_um", self._fallback_sigma())
        fd, fs = filter_series(depth, sigma, t, process_noise=process_noise, **kalman)
        for p, d, s, ti in zip(preds, fd, fs, t, strict=True):
            p.filtered_depth_um, p.filtered_sigma_um, p.time_s = float(d), float(s), float(ti)
        return preds

    def _fallback_sigma(self) -> float | None:
        """The validation RMSE, for measurements whose sigma is unknown
        (`microdepth.calibration.fallback_sigma`)."""
        return fallback_sigma(self.meta)

    def _to_frame(
        self, box: np.ndarray, roi: tuple[int, int, int, int]
    ) -> tuple[int, int, int, int]:
        r0, c0, r1, c1 = roi
        sr, sc = (r1 - r0) / self.image_size, (c1 - c0) / self.image_size
        return (
            round(float(r0 + box[0] * sr)),
            round(float(c0 + box[1] * sc)),
            round(float(r0 + box[2] * sr)),
            round(float(c0 + box[3] * sc)),
        )


@dataclass
class PredictionTable:
    """Result of `predict_files`: one row per good frame, and the bad files."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    columns: tuple[str, ...] = CSV_COLUMNS

    def write_csv(self, path: str | os.PathLike[str]) -> Path:
        import io

        from microdepth.io import atomic_write_text

        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.columns)
        writer.writeheader()
        writer.writerows(self.rows)
        return atomic_write_text(path, buf.getvalue())


def _frames_of(path: Path) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, frame) of a file: one for an image, one per page for a TIFF stack."""
    from microdepth.io import read_frame, read_stack

    if path.suffix.lower() in (".tif", ".tiff"):
        yield from enumerate(read_stack(path))
        return
    yield 0, read_frame(path)


def _num(value: float) -> str:
    return f"{value:.6f}" if math.isfinite(value) else "nan"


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
    """Predict every frame of the given files, folders and TIFF stacks.

    A file that cannot be read or preprocessed is recorded in ``failed`` with
    its problem and the others go on. With ``track`` the frames, in the
    order given, are one recording at ``fps`` frames per second, filtered by
    `DepthEstimator.track`'s Kalman filter (``time_s``,
    ``filtered_depth_um``, ``filtered_sigma_um`` columns; a failed file is a
    gap in time).
    """
    from tqdm import tqdm

    from microdepth.io import list_frames

    if not (math.isfinite(fps) and fps > 0):
        raise ConfigError(f"fps must be a positive number of frames per second, got {fps!r}")
    files = list_frames(inputs)
    if not files:
        raise InputError(f"no frame files found in {[str(p) for p in inputs]}")
    table = PredictionTable(columns=CSV_COLUMNS + (TRACK_COLUMNS if track else ()))
    pending: list[tuple[str, int, _Prepared]] = []
    preds: list[FramePrediction] = []
    positions: list[int] = []
    position = 0

    def flush() -> None:
        if not pending:
            return
        prepared = [p[2] for p in pending]
        results = estimator._finish(
            prepared, *estimator._run(np.stack([p.image for p in prepared]))
        )
        for (name, idx, _), pred in zip(pending, results, strict=True):
            r0, c0, r1, c1 = pred.box
            table.rows.append(
                {
                    "file": name,
                    "frame": idx,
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
            preds.append(pred)
        pending.clear()

    for path in tqdm(files, desc="predict", unit="file", disable=not progress):
        try:
            for idx, frame in _frames_of(Path(path)):
                prepared = estimator._prepare(frame, f"{path} frame {idx}")
                pending.append((str(path), idx, prepared))
                positions.append(position)
                position += 1
                if len(pending) >= batch_size:
                    flush()
        except MicrodepthError as exc:
            table.failed.append((str(path), str(exc)))
            position += 1
    flush()
    if track and preds:
        from microdepth.tracking import filter_series

        t = np.asarray(positions, np.float64) / fps
        depth = np.asarray([p.depth_um if p.ok else _NAN for p in preds], np.float64)
        sigma = np.asarray([p.sigma_um for p in preds], np.float64)
        fd, fs = filter_series(
            depth,
            sigma,
            t,
            process_noise=process_noise,
            measurement_sigma_um=estimator._fallback_sigma(),
        )
        for row, ti, d, s in zip(table.rows, t, fd, fs, strict=True):
            row.update(time_s=f"{ti:.6f}", filtered_depth_um=_num(d), filtered_sigma_um=_num(s))
    return table


class _OnnxGraph(nn.Module):
    """The export form of a model: the frame size fixed, robot boxes as an input.

    Outputs the depth and, for a Gaussian head or an ensemble, the sigma
    times ``sigma_scale`` (the checkpoint's calibration).
    """

    def __init__(self, model: DepthRegressor, sigma_scale: float = 1.0) -> None:
        super().__init__()
        self.model = model
        self.image_size = int(model.image_size)
        self.sigma_scale = float(sigma_scale)
        self.with_sigma = model.head_type == "gaussian" or isinstance(model, DeepEnsemble)

    def _physics(self, physics: Any, images: torch.Tensor, boxes: torch.Tensor) -> Any:
        from microdepth.focus import focus_features
        from microdepth.grids import grid_partition

        size = self.image_size
        # The frame size is fixed by the model, so the grid edges are built from
        # Python integers and end up as constants of the graph.
        part = grid_partition(physics.spec, (size, size), boxes, device=images.device)
        return physics.normalise(focus_features(images, part))

    def _features(self, m: Any, images: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        from microdepth.models import PhysicsFusionRegressor, PhysicsOnlyRegressor

        if isinstance(m, PhysicsFusionRegressor):
            deep = m.backbone.forward_features(images)
            return torch.cat([deep, self._physics(m.physics, images, boxes).to(deep.dtype)], 1)
        if isinstance(m, PhysicsOnlyRegressor):
            out: torch.Tensor = m.mlp(self._physics(m.physics, images, boxes))
            return out
        feats: torch.Tensor = m.forward_features(images)
        return feats

    def _member(
        self, m: Any, images: torch.Tensor, boxes: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        feats = self._features(m, images, boxes)
        if m.head_type == "gaussian":
            mean, log_var = m.forward_head_dist(feats)
            return mean, torch.exp(log_var)
        depth: torch.Tensor = m.forward_head(feats)
        return depth, torch.zeros_like(depth)

    def forward(self, images: torch.Tensor, boxes: torch.Tensor) -> Any:
        m: Any = self.model
        if isinstance(m, DeepEnsemble):
            outs = [self._member(member, images, boxes) for member in m.members]
            means = torch.stack([o[0] for o in outs])
            mean = means.mean(0)
            var = torch.stack([o[1] for o in outs]).mean(0) + ((means - mean) ** 2).mean(0)
        else:
            mean, var = self._member(m, images, boxes)
        if not self.with_sigma:
            return mean
        return mean, self.sigma_scale * torch.sqrt(var)


def export_onnx(
    checkpoint: str | os.PathLike[str] | nn.Module,
    path: str | os.PathLike[str],
    *,
    opset: int = 18,
) -> Path:
    """Export a model (a checkpoint or a module) to ONNX, physics branch included.

    The graph has the input ``images`` ``(B, 1, S, S)`` float32 in [0, 1]
    and, for physics models, ``boxes`` ``(B, 4)`` int64 robot boxes (row0,
    col0, row1, col1) on those images from `microdepth.physics.locate_robots`
    (the OpenCV localisation is not exportable; models without a physics
    branch have no ``boxes`` input); output ``depth_um`` ``(B,)`` and, for a
    Gaussian head or an ensemble, ``sigma_um`` ``(B,)`` (calibrated as the
    checkpoint's ``uncertainty`` record says; a point model's constant
    sigma is the record's ``residual_um``). The batch is dynamic, the frame
    size fixed at the model's ``image_size``. The frame checks of
    `microdepth.quality` are not part of the graph.
    """
    scale = 1.0
    if isinstance(checkpoint, nn.Module):
        model: Any = checkpoint
    else:
        model, meta = ckpt.load_model(checkpoint)
        rec = meta.get("uncertainty") or {}
        if rec.get("kind") == "model":
            scale = float(rec.get("scale", 1.0))
    model = model.cpu().float().eval()
    size = int(model.image_size)
    graph = _OnnxGraph(model, sigma_scale=scale).eval()
    images = torch.rand(2, 1, size, size, generator=torch.Generator().manual_seed(0))
    boxes = torch.tensor([[size // 4, size // 4, 3 * size // 4, 3 * size // 4]] * 2)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    import warnings

    outputs = ["depth_um", "sigma_um"] if graph.with_sigma else ["depth_um"]
    axes = {"images": {0: "batch"}, "boxes": {0: "batch"}} | {o: {0: "batch"} for o in outputs}
    _register_onnx_symbolics(opset)
    with warnings.catch_warnings(), _traceable_focus_maps():
        warnings.simplefilter("ignore")  # tracer warnings about constant sizes
        torch.onnx.export(
            graph,
            (images, boxes),
            str(out),
            input_names=["images", "boxes"],
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=opset,
            dynamo=False,
        )
    return out


@contextmanager
def _traceable_focus_maps() -> Iterator[None]:
    """Swap in a Brenner map the tracer records (it drops ``torch.sub(..., out=view)``).

    Same values: (I[r, c+2] - I[r, c])^2 for c < W - 2 and zero in the last
    two columns, built with a pad instead of a write into a slice.
    """
    import torch.nn.functional as F

    from microdepth import focus

    original = focus.focus_maps

    def focus_maps(frames: torch.Tensor) -> Any:
        maps = original(frames)
        diff = frames[:, :, 2:] - frames[:, :, :-2]
        return maps._replace(brenner=F.pad(diff * diff, (0, 2)))

    focus.focus_maps = focus_maps
    try:
        yield
    finally:
        focus.focus_maps = original


def _register_onnx_symbolics(opset: int) -> None:
    """ONNX forms of the scatter-max the focus pooling uses (``index_reduce`` "amax").

    ``out.index_reduce_(0, index, src, "amax", include_self=True)`` with a 1-D
    ``index`` is ScatterND(out, index[:, None], src, reduction="max")
    (reductions need opset 18).
    """
    if opset < 18:
        raise InputError(f"ONNX export needs opset 18 or newer (scatter max), got {opset}")
    from torch.onnx import register_custom_op_symbolic

    def index_reduce(
        g: Any, self: Any, dim: Any, index: Any, source: Any, reduce: Any, include_self: Any
    ) -> Any:
        from torch.onnx import symbolic_helper as sym

        d = sym._get_const(dim, "i", "dim")
        how = sym._get_const(reduce, "s", "reduce")
        keep = sym._get_const(include_self, "b", "include_self")
        if d != 0 or how != "amax" or not keep:
            raise InputError(f"ONNX export: index_reduce(dim={d}, {how!r}) is not supported")
        axis = g.op("Constant", value_t=torch.tensor([1], dtype=torch.int64))
        idx = g.op("Unsqueeze", index, axis)
        return g.op("ScatterND", self, idx, source, reduction_s="max")

    def bincount(g: Any, self: Any, weights: Any, minlength: Any) -> Any:
        # Only the form the focus pooling uses: no weights, every value below
        # minlength, so the result has exactly minlength bins.
        from torch.onnx import symbolic_helper as sym

        if not sym._is_none(weights):
            raise InputError("ONNX export: weighted bincount is not supported")
        one = g.op("Constant", value_t=torch.tensor([1], dtype=torch.int64))
        length = g.op("Reshape", g.op("Cast", minlength, to_i=7), one)
        zeros = g.op("ConstantOfShape", length, value_t=torch.tensor([0], dtype=torch.int64))
        index = g.op(
            "Reshape", g.op("Cast", self, to_i=7), g.op("Constant", value_t=torch.tensor([-1]))
        )
        ones = g.op(
            "ConstantOfShape", g.op("Shape", index), value_t=torch.tensor([1], dtype=torch.int64)
        )
        return g.op("ScatterElements", zeros, index, ones, axis_i=0, reduction_s="add")

    def index_add(g: Any, self: Any, dim: Any, index: Any, source: Any, alpha: Any) -> Any:
        # torch's own form scatters without reduction: wrong for repeated indices.
        from torch.onnx import symbolic_helper as sym

        d = sym._get_const(dim, "i", "dim")
        if d != 0 or (not sym._is_none(alpha) and sym._maybe_get_const(alpha, "f") != 1):
            raise InputError(f"ONNX export: index_add(dim={d}) with alpha is not supported")
        axis = g.op("Constant", value_t=torch.tensor([1], dtype=torch.int64))
        idx = g.op("Unsqueeze", index, axis)
        return g.op("ScatterND", self, idx, source, reduction_s="add")

    register_custom_op_symbolic("aten::index_reduce", index_reduce, opset)
    register_custom_op_symbolic("aten::index_add", index_add, opset)
    register_custom_op_symbolic("aten::bincount", bincount, opset)
