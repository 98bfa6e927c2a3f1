"""Prediction: depth, sigma and status of raw frames from a checkpoint, and CSV output.

`DepthEstimator` runs exactly the path of training: the frame goes through
`microdepth.data.prepare_frame` with the preprocessing record the checkpoint
holds (`microdepth.physics.preprocess.preprocess_frame` with its ROI and output
size, or a plain resize), then the model, physics branch included, in its
inference form (`microdepth.models.inference_form`: batch norms folded into
the convolutions, the faster memory layout; the same depths to float32
rounding). Every prediction carries

``depth_um``
    the model's depth;
``sigma_um``
    its standard deviation, as the checkpoint's ``uncertainty`` record
    says (`microdepth.calibration.calibrated_sigma`): a Gaussian head's or an
    ensemble's own sigma calibrated on the validation split, or a point
    model's validation RMSE;
``status``
    ``ok``, or why the depth should not steer a robot: ``no_robot``,
    ``multiple``, ``cut_by_edge`` (`microdepth.physics.quality.assess_frame`, judged
    on the raw frame before the model runs); ``no_robot`` also when the
    physics branch's localisation (`microdepth.physics.locate_robots`) finds
    no robot on the network image, whatever the raw frame showed, so that
    ``ok`` always comes with ``found``; or ``out_of_range`` (the depth lies
    beyond the training depth range stored in the checkpoint by more than
    its sigma explains: `microdepth.physics.quality.out_of_range_status` at a tail
    probability of 1 %). The checks apply in that order, the first refusal
    wins. The depth and sigma are reported either way, for inspection; a
    controller reads them only when the status is ``ok``.

With a z-stack reference of the robot (``reference=``, a
`microdepth.reference.ZStackReference`), each frame's depth is also refined
against the stack from the network's depth (``refined_depth_um``,
``refined_sigma_um``, ``match_chi2``, ``match_r2``, ``refined``); a poor
match keeps the network's depth with ``refined=False``. The status is the
network's either way.

`DepthEstimator.track` runs a constant-velocity Kalman filter
(`microdepth.tracking`) over a sequence of frames, refused frames only
predicting.

`predict_files` reads frame files, folders and TIFF stacks page by page,
keeps every good row when some files or pages are bad and lists the bad
ones. The records it returns live in `microdepth._predictions`; the ONNX
export in `microdepth.export`.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, FrameError, InputError, MicrodepthError
from microdepth._predictions import (
    CSV_COLUMNS,
    REFERENCE_COLUMNS,
    TRACK_COLUMNS,
    BatchPrediction,
    FailedInput,
    FramePrediction,
    PredictionTable,
)
from microdepth.calibration import calibrated_sigma, fallback_sigma
from microdepth.data import PreparedFrame, prepare_frame
from microdepth.io import list_frames, read_frame, read_tiff_page, tiff_page_count, to_gray
from microdepth.models import DepthRegressor, inference_form, model_spec
from microdepth.physics import locate_robots
from microdepth.physics.quality import (
    RANGE_TAIL,
    assess_frame,
    out_of_range_status,
    range_tail_probability,
)
from microdepth.reference import ZStackReference
from microdepth.tracking import filter_series

__all__ = [
    "CSV_COLUMNS",
    "TRACK_COLUMNS",
    "BatchPrediction",
    "DepthEstimator",
    "FailedInput",
    "FramePrediction",
    "PredictionTable",
    "predict_files",
]

_NAN = float("nan")
#: What `DepthEstimator.predict` takes: a raw frame array, or the path of a frame file.
Frame = np.ndarray | str | os.PathLike[str]


@dataclass
class _Prepared:
    """A frame made ready for the model, with the verdict on the raw frame
    (the frame check, still running on the side thread while ``check`` is set)."""

    image: np.ndarray
    roi: tuple[int, int, int, int]
    shape: tuple[int, int]
    status: str = "ok"
    detail: str = ""
    check: Future[tuple[str, str]] | None = None
    frame: np.ndarray | None = None

    def verdict(self) -> tuple[str, str]:
        """Status and reason, once the check is done; a check that failed on a
        frame the preparation could use gives ``error``."""
        if self.check is not None:
            try:
                self.status, self.detail = self.check.result()
            except MicrodepthError as exc:
                self.status, self.detail = "error", _problem(exc)
            self.check = None
        return self.status, self.detail


_CHECK_LOCK = threading.Lock()
_CHECK_POOL: tuple[int, ThreadPoolExecutor] | None = None


def _check_thread() -> ThreadPoolExecutor | None:
    """This module's one worker thread for the frame check beside a frame's preparation.

    None while torch runs on one thread: a caller that asked for one core
    gets the check in line, after the preparation. A forked child (a data
    loading worker) makes its own: the parent's thread does not exist there.
    """
    global _CHECK_POOL
    if torch.get_num_threads() < 2:
        return None
    with _CHECK_LOCK:
        if _CHECK_POOL is None or _CHECK_POOL[0] != os.getpid():
            executor = ThreadPoolExecutor(1, thread_name_prefix="microdepth-check")
            _CHECK_POOL = (os.getpid(), executor)
        return _CHECK_POOL[1]


def _frame_array(frame: object, source: object) -> np.ndarray:
    """One raw frame as an array the estimator reads, or `FrameError` naming what arrived.

    A str or path is read with `microdepth.io.read_frame`. An array (or a
    nested list) must be one (H, W) or (H, W, C) frame, not empty; uint8,
    uint16 and float pass as they are. Other integer types (a list gives
    int64) hold 8- or 16-bit levels when their values lie in 0..255 or
    0..65535 and are read as such; other values are refused, never scaled by
    the dtype's maximum into a black frame.
    """
    if isinstance(frame, str | os.PathLike):
        return read_frame(frame)
    if frame is None:
        raise FrameError(source, "got None; expected an (H, W) or (H, W, C) frame or a file path")
    try:
        arr = np.asarray(frame)
    except ValueError:  # ragged nested lists
        raise FrameError(
            source, f"a {type(frame).__name__} that is not one rectangular array"
        ) from None
    if arr.ndim not in (2, 3) or arr.size == 0:
        kind = "an empty" if arr.size == 0 else f"a {arr.ndim}-D"
        raise FrameError(
            source,
            f"got {kind} {type(frame).__name__} of shape {arr.shape}; expected one (H, W) or "
            "(H, W, C) frame",
        )
    if arr.dtype in (np.uint8, np.uint16) or not np.issubdtype(arr.dtype, np.integer):
        return arr
    lo, hi = int(arr.min()), int(arr.max())
    for levels in (np.uint8, np.uint16):
        if lo >= 0 and hi <= np.iinfo(levels).max:
            return arr.astype(levels)
    raise FrameError(
        source,
        f"{arr.dtype} pixels span {lo}..{hi}, outside 16-bit levels (0..65535); convert the "
        "frame to uint8, uint16 or float",
    )


def _filled_frame(
    box: tuple[int, int, int, int], shape: tuple[int, int], detail: str
) -> tuple[str, str, bool]:
    """Status, reason and found flag of a frame whose raw check saw no robot while the
    localisation on the network image found one at ``box`` (frame pixels).

    The raw check measures against the frame's border; a robot that fills the
    frame is its own border, and the network image (the ROI, padded past the
    frame) shows it reaching the frame's edge: ``cut_by_edge``, found. A box
    clear of every border is not that case: ``no_robot``, not found, as the
    raw check said.
    """
    r0, c0, r1, c1 = box
    h, w = shape
    if min(r0, c0) <= 0 or r1 >= h or c1 >= w:
        why = (
            f"the robot {box} reaches the frame's border and fills it: no background around "
            f"it on the raw frame ({detail})"
        )
        return "cut_by_edge", why, True
    return "no_robot", detail, False


def _problem(exc: MicrodepthError) -> str:
    """The reason of an error without the name of the file it came from."""
    return getattr(exc, "problem", None) or str(exc)


class DepthEstimator:
    """A trained model with its preprocessing: raw frames in; depth, sigma and status out.

    Parameters
    ----------
    model : DepthRegressor
    meta : CheckpointMeta or mapping
        The checkpoint's metadata (its preprocessing, uncertainty, depth
        range and robot span are used), or a mapping of some of its JSON
        fields (``{"preprocess": {...}}``, say), read as a checkpoint of
        ``model`` with them would be (`microdepth._checkpoint.CheckpointMeta.from_json`).
    device : str
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.
    check_frames : bool
        Judge each raw frame with `microdepth.physics.quality.assess_frame` (on a
        second thread while the frame is prepared, its robot located and its
        physics features computed, when torch runs on more than one thread;
        timings in ``benchmarks/bench_latency.py``); False skips that check,
        and a frame is ``ok`` unless no robot is found on its network image
        or its depth is out of range.
    range_tail : float
        A depth is ``out_of_range`` when it lies beyond the training depth
        range by more than ``Phi^-1(1 - range_tail)`` sigmas
        (`microdepth.physics.quality.out_of_range_status`): a frame whose true depth
        is at an end of the range is refused with this probability when the
        sigma is calibrated, one inside the range less often.
    optimise : bool
        Predict with `microdepth.models.inference_form` of the model: batch
        norms folded into the convolutions, max pools over channels-last
        memory and, on CPU, the faster of the two memory layouts for one
        frame, timed once here. The same depths to float32 rounding, in less
        time (``benchmarks/bench_latency.py``); the form is a copy, so the
        weights are held twice. False runs the model as given.
    reference : ZStackReference, optional
        A z-stack of the robot in its pose (`microdepth.reference`): each
        depth is refined against it, starting from the network's
        (`FramePrediction.refined_depth_um` and the match columns). None (the
        default) leaves predictions as they are.

    Attributes
    ----------
    model : DepthRegressor
        The model as given (on ``device``, in eval mode).
    layout : str
        Memory layout the predictions run in (``"contiguous"`` or
        ``"channels_last"``).
    meta : CheckpointMeta
        The checkpoint's metadata.
    preprocessing : Preprocessing
        How frames are prepared (`microdepth.data.prepare_frame`);
        ``image_size``, ``roi_size`` and ``preprocess`` are its fields.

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
        meta: ckpt.CheckpointMeta | Mapping[str, Any],
        device: str = "auto",
        *,
        check_frames: bool = True,
        range_tail: float = RANGE_TAIL,
        optimise: bool = True,
        reference: ZStackReference | None = None,
    ) -> None:
        if reference is not None and not isinstance(reference, ZStackReference):
            raise ConfigError(
                f"reference must be a ZStackReference, got {type(reference).__name__}"
            )
        self.reference = reference
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if not (math.isfinite(range_tail) and 0 < range_tail <= 0.5):
            raise ConfigError(f"range_tail must be a probability in (0, 0.5], got {range_tail!r}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self._net: nn.Module = self.model
        if optimise and isinstance(model, DepthRegressor):
            layout = "auto" if self.device.type == "cpu" else "contiguous"
            self._net = inference_form(model, layout)
        self.layout = str(getattr(self._net, "inference_layout", "contiguous"))
        if not isinstance(meta, ckpt.CheckpointMeta):
            # a record by hand: what a checkpoint of this model would say
            spec = model_spec(model) if isinstance(model, DepthRegressor) else {"name": "module"}
            meta = ckpt.CheckpointMeta.from_json({"model": spec, **meta})
        self.meta = meta
        self.preprocessing = meta.preprocessing
        self.image_size = self.preprocessing.image_size
        self.check_frames = bool(check_frames)
        self.range_tail = float(range_tail)
        rng = meta.depth_range_um
        self.depth_range_um: tuple[float, float] | None = (
            rng if rng is not None and rng[0] < rng[1] else None
        )
        self.robot_span_px: float | None = meta.robot_span_px

    @property
    def roi_size(self) -> int:
        """Side of the ROI cropped around the robot, frame px."""
        return self.preprocessing.roi_size

    @property
    def preprocess(self) -> bool:
        """Whether frames go through the preprocessing chain (else only a resize)."""
        return self.preprocessing.enabled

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

        ``options`` go to the constructor (``check_frames``, ``range_tail``,
        ``optimise``, ``reference``).
        """
        model, meta = ckpt.load_model(path)
        return cls(model, meta, device=device, **options)

    def prepare(self, frame: np.ndarray, *, source: object = "frame") -> PreparedFrame:
        """Raw frame -> network image ``(S, S)`` float32 in [0, 1] and its ROI in the frame.

        `microdepth.data.prepare_frame` with the checkpoint's `Preprocessing`
        record: the path training's `microdepth.data.FrameDataset` takes.
        """
        return prepare_frame(frame, self.preprocessing, source=source)

    def assess(self, frame: np.ndarray, *, source: object = "frame") -> tuple[str, str]:
        """Status and reason of a raw frame before the model (`physics.quality.assess_frame`)."""
        arr = np.asarray(frame)
        # 8-bit gray frames go as they are: the check works on 8-bit levels
        gray = arr if arr.ndim == 2 and arr.dtype == np.uint8 else to_gray(arr, source=source)
        q = assess_frame(gray, robot_span_px=self.robot_span_px, source=source)
        return q.status, q.message

    def _prepare(self, frame: Frame, source: object) -> _Prepared:
        frame = _frame_array(frame, source)
        prepared = self._prepare_image(frame, source)
        if self.reference is not None:
            prepared.frame = frame
        return prepared

    def _prepare_image(self, frame: np.ndarray, source: object) -> _Prepared:
        shape = (int(frame.shape[0]), int(frame.shape[1]))
        if not self.check_frames:
            ready = self.prepare(frame, source=source)
            return _Prepared(ready.image, ready.roi, shape, "ok", "")
        # The check and the preparation read the same raw frame and share
        # nothing: the check runs on a second thread meanwhile (their compiled
        # and OpenCV parts release the GIL), which takes it off the latency.
        # Its verdict is read only when the depth is reported (`_finish`), so
        # it also overlaps the localisation and the physics branch.
        pool = _check_thread()
        if pool is None:
            ready = self.prepare(frame, source=source)
            try:
                status, detail = self.assess(frame, source=source)
            except MicrodepthError as exc:
                status, detail = "error", _problem(exc)
            return _Prepared(ready.image, ready.roi, shape, status, detail)
        check = pool.submit(self.assess, frame, source=source)
        try:
            ready = self.prepare(frame, source=source)
        except BaseException:
            check.exception()  # let the check finish before the error goes up
            raise
        return _Prepared(ready.image, ready.roi, shape, check=check)

    def _run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Depths, calibrated sigmas, robot boxes and found flags of prepared images."""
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
            calibrated_sigma(raw, self.meta.uncertainty),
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
        out = []
        for p, d, s, box, ok in zip(prepared, depth, sigma, boxes, found, strict=True):
            status, detail = p.verdict()
            frame_box = self._to_frame(box, p.roi, p.shape)
            if status == "no_robot" and ok:
                status, detail, ok = _filled_frame(frame_box, p.shape, detail)
            elif status == "ok" and not ok:
                status = "no_robot"
                detail = (
                    "no robot found on the network image (the physics branch's localisation); "
                    "the depth was computed on the whole image"
                )
            refused = self._range_refusal(float(d), float(s)) if status == "ok" else None
            if refused is not None:
                status, detail = "out_of_range", refused
            pred = FramePrediction(
                float(d),
                frame_box,
                bool(ok),
                p.roi,
                sigma_um=float(s),
                status=status,
                detail=detail,
            )
            if self.reference is not None and p.frame is not None:
                self._refine(pred, p.frame)
            out.append(pred)
        return out

    def _refine(self, pred: FramePrediction, frame: np.ndarray) -> None:
        """Fill the reference fields of ``pred`` from its raw frame; the status stays."""
        assert self.reference is not None
        start = pred.depth_um if math.isfinite(pred.depth_um) else None
        r = self.reference.refine(frame, start, pred.sigma_um)
        pred.refined_depth_um, pred.refined_sigma_um = r.depth_um, r.sigma_um
        pred.match_chi2, pred.match_r2, pred.refined = r.chi2, r.r2, r.refined

    def predict(self, frame: Frame) -> FramePrediction:
        """Depth, sigma and status of one raw frame ``(H, W)`` or ``(H, W, C)``, or a file.

        uint8, uint16 or float pixels; other integer types (a nested list
        gives int64) when their values are 8- or 16-bit levels (0..255,
        0..65535). A str or path is read with `microdepth.io.read_frame`.
        ``float(est.predict(frame))`` is the depth in um.

        Raises
        ------
        FrameError
            For anything else (None, an empty or 1-D array, integers beyond
            16 bits), naming what arrived.
        """
        return self.predict_batch([frame])[0]

    def predict_batch(self, frames: Sequence[Frame] | np.ndarray) -> BatchPrediction:
        """Predictions of raw frames (a list, or a ``(B, H, W)`` array).

        ``np.asarray(result)`` is the ``(B,)`` float64 depth array;
        ``result.sigma_um`` and ``result.status`` hold the rest.

        Raises
        ------
        FrameError
            For a frame that cannot be used at all (wrong shape, constant).
        """
        if frames is None or isinstance(frames, str | os.PathLike):
            raise InputError(
                f"predict_batch takes a sequence of frames or a (B, H, W) array, got "
                f"{frames!r}; use predict() for one frame or file"
            )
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

    def predict_detailed(self, frames: Sequence[Frame] | np.ndarray) -> list[FramePrediction]:
        """`predict_batch` as a list of `FramePrediction`."""
        return list(self.predict_batch(frames))

    def track(
        self,
        frames: Iterable[Frame],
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
                problem = _problem(exc)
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
        return fallback_sigma(self.meta.uncertainty)

    def _range_refusal(self, depth: float, sigma: float) -> str | None:
        """Why one depth is ``out_of_range`` of the trained range; None when it is not."""
        rng = self.depth_range_um
        if rng is None or out_of_range_status(depth, sigma, rng, tail=self.range_tail) == "ok":
            return None
        lo, hi = rng
        p = range_tail_probability(depth, sigma, rng)
        return (
            f"{depth:.3f} +- {sigma:.3f} um lies beyond the trained range {lo:.3f} .. {hi:.3f} um "
            f"(probability {p:.2g} of a true depth at or inside that end, below "
            f"{self.range_tail:g})"
        )

    def _to_frame(
        self, box: np.ndarray, roi: tuple[int, int, int, int], shape: tuple[int, int]
    ) -> tuple[int, int, int, int]:
        """A box on the network image in frame pixels, clipped to the ``shape`` (H, W) frame.

        The ROI may reach past the frame (the preprocessing pads it with the
        background level); the part of the box there lies outside the frame.
        """
        r0, c0, r1, c1 = roi
        sr, sc = (r1 - r0) / self.image_size, (c1 - c0) / self.image_size
        h, w = shape
        rows = (round(float(r0 + box[0] * sr)), round(float(r0 + box[2] * sr)))
        cols = (round(float(c0 + box[1] * sc)), round(float(c0 + box[3] * sc)))
        row0, row1 = (min(max(v, 0), h) for v in rows)
        col0, col1 = (min(max(v, 0), w) for v in cols)
        return row0, col0, row1, col1


def _frames_of(path: Path) -> Iterator[tuple[int | None, np.ndarray | FailedInput]]:
    """(frame index, frame) of a file: one for an image, one per page for a TIFF stack.

    A frame that cannot be read comes as a `FailedInput` in its place (index
    None when the file as a whole cannot be read), so the other pages go on.
    """
    try:
        if path.suffix.lower() not in (".tif", ".tiff"):
            yield 0, read_frame(path)
            return
        n_pages = tiff_page_count(path)
    except MicrodepthError as exc:
        yield None, FailedInput(str(path), None, _problem(exc))
        return
    for page in range(n_pages):
        try:
            frame = read_tiff_page(path, page)
        except MicrodepthError as exc:
            yield page, FailedInput(str(path), page, _problem(exc))
            continue
        yield page, frame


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
    frames per second, filtered by `DepthEstimator.track`'s Kalman filter
    (``time_s``, ``filtered_depth_um``, ``filtered_sigma_um`` columns; a
    failed file or page is a gap in time).
    """
    if not (math.isfinite(fps) and fps > 0):
        raise ConfigError(f"fps must be a positive number of frames per second, got {fps!r}")
    files = list_frames(inputs)
    if not files:
        raise InputError(f"no frame files found in {[str(p) for p in inputs]}")
    extra = REFERENCE_COLUMNS if estimator.reference is not None else ()
    table = PredictionTable(columns=CSV_COLUMNS + extra + (TRACK_COLUMNS if track else ()))
    pending: list[tuple[str, int, _Prepared]] = []
    preds: list[FramePrediction] = []
    positions: list[int] = []  # place of each predicted frame in the recording

    def flush() -> None:
        if pending:
            prepared = [p for _, _, p in pending]
            images = np.stack([p.image for p in prepared])
            for (name, idx, _), pred in zip(
                pending, estimator._finish(prepared, *estimator._run(images)), strict=True
            ):
                table.add(name, idx, pred)
                preds.append(pred)
            pending.clear()

    position = -1
    for path in tqdm(files, desc="predict", unit="file", disable=not progress):
        for idx, frame in _frames_of(Path(path)):
            position += 1
            if isinstance(frame, FailedInput):
                table.failed.append(frame)
                continue
            assert idx is not None
            try:
                ready = estimator._prepare(frame, f"{path} frame {idx}")
            except MicrodepthError as exc:
                table.failed.append(FailedInput(str(path), idx, _problem(exc)))
                continue
            pending.append((str(path), idx, ready))
            positions.append(position)
            if len(pending) >= batch_size:
                flush()
    flush()
    if track and preds:
        t = np.asarray(positions, np.float64) / fps
        depth = np.asarray([p.depth_um if p.ok else _NAN for p in preds], np.float64)
        sigma = np.asarray([p.sigma_um for p in preds], np.float64)
        fallback = estimator._fallback_sigma()
        fd, fs = filter_series(
            depth, sigma, t, process_noise=process_noise, measurement_sigma_um=fallback
        )
        for row, (ti, d, s) in enumerate(zip(t, fd, fs, strict=True)):
            table.add_track(row, float(ti), float(d), float(s))
    return table
