"""`DepthEstimator`: a trained model with its preprocessing, raw frames to depths.

`microdepth.predict` describes what each prediction holds. Frames reach the
model through `stream` (batches, the filter optional); `predict`,
`predict_batch`, `track` and `microdepth.predict.predict_files` all use
that path.
"""

from __future__ import annotations

import math
import os
from collections.abc import Generator, Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError, MicrodepthError
from microdepth._predictions import BatchPrediction, FramePrediction
from microdepth.calibration import calibrated_sigma, fallback_sigma
from microdepth.data import PreparedFrame, prepare_frame
from microdepth.io import to_gray
from microdepth.models import DepthRegressor, inference_form, model_spec
from microdepth.physics import locate_robots
from microdepth.physics.quality import (
    RANGE_TAIL,
    assess_frame,
    out_of_range_status,
    range_tail_probability,
)
from microdepth.predict._frames import (
    Prepared,
    check_pool,
    filled_frame,
    frame_array,
    problem_of,
)
from microdepth.predict._stream import Streamed, StreamFrame, stream_frames
from microdepth.reference import ZStackReference
from microdepth.tracking import DepthKalman

__all__ = ["DepthEstimator", "Frame"]

_NAN = float("nan")
#: What `DepthEstimator.predict` takes: a raw frame array, or the path of a frame file.
Frame = np.ndarray | str | os.PathLike[str]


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

    def _prepare(self, frame: Frame, source: object) -> Prepared:
        frame = frame_array(frame, source)
        prepared = self._prepare_image(frame, source)
        if self.reference is not None:
            prepared.frame = frame
        return prepared

    def _prepare_image(self, frame: np.ndarray, source: object) -> Prepared:
        shape = (int(frame.shape[0]), int(frame.shape[1]))
        if not self.check_frames:
            ready = self.prepare(frame, source=source)
            return Prepared(ready.image, ready.roi, shape, "ok", "")
        # The check and the preparation read the same raw frame and share
        # nothing: the check runs on a second thread meanwhile (their compiled
        # and OpenCV parts release the GIL), which takes it off the latency.
        # Its verdict is read only when the depth is reported (`_finish`), so
        # it also overlaps the localisation and the physics branch.
        pool = check_pool()
        if pool is None:
            ready = self.prepare(frame, source=source)
            try:
                status, detail = self.assess(frame, source=source)
            except MicrodepthError as exc:
                status, detail = "error", problem_of(exc)
            return Prepared(ready.image, ready.roi, shape, status, detail)
        check = pool.submit(self.assess, frame, source=source)
        try:
            ready = self.prepare(frame, source=source)
        except BaseException:
            check.exception()  # let the check finish before the error goes up
            raise
        return Prepared(ready.image, ready.roi, shape, check=check)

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
        prepared: Sequence[Prepared],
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
                status, detail, ok = filled_frame(frame_box, p.shape, detail)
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

    def stream(
        self,
        frames: Iterable[Frame | StreamFrame],
        *,
        batch_size: int = 32,
        kalman: DepthKalman | None = None,
    ) -> Generator[Streamed[FramePrediction], None, None]:
        """Predict frames as they come, ``batch_size`` at a time; the filter optional.

        Parameters
        ----------
        frames : iterable of frames, paths or StreamFrame
            Raw (H, W) or (H, W, C) frames (a list, a ``(N, H, W)`` array, a
            generator, a live source's frames) or frame files; a
            `StreamFrame` adds the frame's name in messages, its time for
            the filter, or the problem of a frame that could not be read.
        batch_size : int
            Prepared frames run through the model at once; nothing is read
            ahead of a full batch (1: each result before the next frame is
            asked for, as a control loop needs).
        kalman : DepthKalman, optional
            Updated with each frame in turn at its ``time_s``: an ``ok``
            depth with its sigma, any other frame only predicting. The
            prediction's ``filtered_depth_um``, ``filtered_sigma_um`` and
            ``time_s`` are set too.

        Yields
        ------
        Streamed
            One per frame, in order: its `FramePrediction`, or None with the
            problem of a frame that could not be read or prepared (the
            others go on).

        Raises
        ------
        ConfigError
            For a batch size below 1, or an ``ok`` depth without a sigma for
            a filter without ``measurement_sigma_um``.
        """

        def prepare(item: StreamFrame) -> Prepared:
            return self._prepare(item.image, item.source)

        def run(ready: list[Prepared]) -> list[FramePrediction]:
            return self._finish(ready, *self._run(np.stack([p.image for p in ready])))

        for out in stream_frames(frames, prepare, run, batch_size=batch_size, kalman=kalman):
            if kalman is not None and out.prediction is not None:
                out.prediction.filtered_depth_um = out.filtered_depth_um
                out.prediction.filtered_sigma_um = out.filtered_sigma_um
                out.prediction.time_s = out.time_s
            yield out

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

        A constant-velocity Kalman filter (`microdepth.tracking.DepthKalman`,
        through `stream`) takes each ``ok`` frame's depth and sigma; a
        refused frame (any other status, or a frame that cannot be used at
        all, reported with status ``error``) only predicts. The filter is
        causal: each filtered depth uses the frames up to its own.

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
        clock = None if times is None else np.asarray(times, np.float64)
        step = float(kalman.get("frame_interval_s", 1.0))
        kalman.setdefault("measurement_sigma_um", self.fallback_sigma_um)
        kf = DepthKalman(process_noise, **kalman)

        def timed() -> Iterator[StreamFrame]:
            for i, frame in enumerate(frames):
                if clock is not None and (clock.ndim != 1 or i >= clock.size):
                    raise InputError(
                        f"times has shape {clock.shape}, fewer than the frames (frame {i} has "
                        "none); give one per frame"
                    )
                t = step * float(i) if clock is None else float(clock[i])
                yield StreamFrame(frame, f"frame {i}", t)

        preds = []
        for out in self.stream(timed(), batch_size=batch_size, kalman=kf):
            pred = out.prediction or FramePrediction.unusable(out.problem)
            pred.filtered_depth_um, pred.filtered_sigma_um = (
                out.filtered_depth_um,
                (out.filtered_sigma_um),
            )
            pred.time_s = out.time_s
            preds.append(pred)
        if preds and clock is not None and clock.shape != (len(preds),):
            raise InputError(
                f"times has shape {clock.shape}, expected ({len(preds)},), one per frame"
            )
        return preds

    @property
    def fallback_sigma_um(self) -> float | None:
        """The validation RMSE, um, for measurements whose sigma is unknown
        (`microdepth.calibration.fallback_sigma`; None when the checkpoint has none)."""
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
