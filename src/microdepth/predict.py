"""Prediction: depth of raw frames from a checkpoint, CSV output, ONNX export.

`DepthEstimator` runs exactly the path of training: the preprocessing the
checkpoint records (`microdepth.preprocess.preprocess_frame` with its ROI and
output size, or a plain resize), then the model, physics branch included.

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
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import nn

from microdepth import _checkpoint as ckpt
from microdepth._errors import FrameError, InputError, MicrodepthError
from microdepth.models import DepthRegressor

__all__ = ["DepthEstimator", "FramePrediction", "PredictionTable", "export_onnx", "predict_files"]

CSV_COLUMNS = (
    "file",
    "frame",
    "depth_um",
    "robot_found",
    "box_row0",
    "box_col0",
    "box_row1",
    "box_col1",
)


@dataclass
class FramePrediction:
    """Depth of one frame and where the robot was found.

    ``box`` is the robot's box (row0, col0, row1, col1) in the raw frame's
    pixels: the physics branch's localisation on the network image, mapped
    back through the ROI crop and resize.
    """

    depth_um: float
    box: tuple[int, int, int, int]
    found: bool
    roi: tuple[int, int, int, int]


class DepthEstimator:
    """A trained model with its preprocessing: raw frames in, depths in um out.

    Parameters
    ----------
    model : DepthRegressor
    meta : dict
        The checkpoint metadata (its ``preprocess`` record is used).
    device : str
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``.

    Examples
    --------
    >>> est = DepthEstimator.from_checkpoint("runs/robot1")  # doctest: +SKIP
    >>> est.predict(frame)  # (H, W) frame, any dtype  # doctest: +SKIP
    3.27
    """

    def __init__(self, model: nn.Module, meta: dict[str, Any], device: str = "auto") -> None:
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.meta = meta
        pre = meta.get("preprocess", {})
        self.image_size = int(pre.get("image_size", getattr(model, "image_size", 224)))
        self.roi_size = int(pre.get("roi_size", 256))
        self.preprocess = bool(pre.get("enabled", True))

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str], device: str = "auto") -> DepthEstimator:
        """Load a run folder or ``.safetensors`` checkpoint (no code is executed)."""
        model, meta = ckpt.load_model(path)
        return cls(model, meta, device=device)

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
        return np.clip(image, 0.0, 1.0).astype(np.float32), roi  # type: ignore[return-value]

    def _run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from microdepth.physics import locate_robots

        x = torch.from_numpy(np.ascontiguousarray(images, np.float32))[:, None].to(self.device)
        boxes, found = locate_robots(x[:, 0])
        with torch.inference_mode():
            depth = self.model(x, boxes.to(self.device))
        return depth.float().cpu().numpy().astype(np.float64), boxes.numpy(), found.numpy()

    def predict(self, frame: np.ndarray) -> float:
        """Depth in um of one raw frame ``(H, W)`` or ``(H, W, C)``, any dtype."""
        return float(self.predict_batch([frame])[0])

    def predict_batch(self, frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
        """Depths in um, ``(B,)`` float64, of raw frames (a list, or a ``(B, H, W)`` array)."""
        return np.asarray([p.depth_um for p in self.predict_detailed(frames)], np.float64)

    def predict_detailed(self, frames: Sequence[np.ndarray] | np.ndarray) -> list[FramePrediction]:
        """Like `predict_batch`, with the robot box in frame coordinates."""
        if isinstance(frames, np.ndarray) and frames.ndim == 2:
            raise InputError(
                "predict_batch takes a sequence of frames or a (B, H, W) array; "
                "use predict() for one (H, W) frame"
            )
        if len(frames) == 0:
            return []
        prepared = [self.prepare(f, source=f"frame {i}") for i, f in enumerate(frames)]
        images = np.stack([p[0] for p in prepared])
        depth, boxes, found = self._run(images)
        out = []
        for (_, roi), d, box, ok in zip(prepared, depth, boxes, found, strict=True):
            out.append(FramePrediction(float(d), self._to_frame(box, roi), bool(ok), roi))
        return out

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

    def write_csv(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, p)
        return p


def _frames_of(path: Path) -> Iterator[tuple[int, np.ndarray]]:
    """(frame index, frame) of a file: one for an image, one per page for a TIFF stack."""
    from microdepth.io import read_frame, read_stack

    if path.suffix.lower() in (".tif", ".tiff"):
        yield from enumerate(read_stack(path))
        return
    yield 0, read_frame(path)


def predict_files(
    estimator: DepthEstimator,
    inputs: Sequence[str | os.PathLike[str]],
    *,
    batch_size: int = 32,
    progress: bool = False,
) -> PredictionTable:
    """Predict every frame of the given files, folders and TIFF stacks.

    A file that cannot be read or preprocessed is recorded in ``failed`` with
    its problem and the others go on.
    """
    from tqdm import tqdm

    from microdepth.io import list_frames

    files = list_frames(inputs)
    if not files:
        raise InputError(f"no frame files found in {[str(p) for p in inputs]}")
    table = PredictionTable()
    pending: list[tuple[str, int, np.ndarray, tuple[int, int, int, int]]] = []

    def flush() -> None:
        if not pending:
            return
        images = np.stack([p[2] for p in pending])
        depth, boxes, found = estimator._run(images)
        for (name, idx, _, roi), d, box, ok in zip(pending, depth, boxes, found, strict=True):
            r0, c0, r1, c1 = estimator._to_frame(box, roi)
            table.rows.append(
                {
                    "file": name,
                    "frame": idx,
                    "depth_um": f"{d:.6f}",
                    "robot_found": int(ok),
                    "box_row0": r0,
                    "box_col0": c0,
                    "box_row1": r1,
                    "box_col1": c1,
                }
            )
        pending.clear()

    for path in tqdm(files, desc="predict", unit="file", disable=not progress):
        try:
            for idx, frame in _frames_of(Path(path)):
                image, roi = estimator.prepare(frame, source=f"{path} frame {idx}")
                pending.append((str(path), idx, image, roi))
                if len(pending) >= batch_size:
                    flush()
        except MicrodepthError as exc:
            table.failed.append((str(path), str(exc)))
    flush()
    return table


class _OnnxGraph(nn.Module):
    """The export form of a model: the frame size fixed, robot boxes as an input."""

    def __init__(self, model: DepthRegressor) -> None:
        super().__init__()
        self.model = model
        self.image_size = int(model.image_size)

    def _physics(self, physics: Any, images: torch.Tensor, boxes: torch.Tensor) -> Any:
        from microdepth.focus import focus_features
        from microdepth.grids import grid_partition

        size = self.image_size
        # The frame size is fixed by the model, so the grid edges are built from
        # Python integers and end up as constants of the graph.
        part = grid_partition(physics.spec, (size, size), boxes, device=images.device)
        return physics.normalise(focus_features(images, part))

    def forward(self, images: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        from microdepth.models import PhysicsFusionRegressor, PhysicsOnlyRegressor

        m: Any = self.model
        if isinstance(m, PhysicsFusionRegressor):
            deep = m.backbone.forward_features(images)
            feats = torch.cat([deep, self._physics(m.physics, images, boxes).to(deep.dtype)], 1)
        elif isinstance(m, PhysicsOnlyRegressor):
            feats = m.mlp(self._physics(m.physics, images, boxes))
        else:
            feats = m.forward_features(images)
        out: torch.Tensor = m.forward_head(feats)
        return out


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
    branch have no ``boxes`` input); output ``depth_um`` ``(B,)``. The batch
    is dynamic, the frame size fixed at the model's ``image_size``.
    """
    model: Any = checkpoint if isinstance(checkpoint, nn.Module) else ckpt.load_model(checkpoint)[0]
    model = model.cpu().float().eval()
    size = int(model.image_size)
    graph = _OnnxGraph(model).eval()
    images = torch.rand(2, 1, size, size, generator=torch.Generator().manual_seed(0))
    boxes = torch.tensor([[size // 4, size // 4, 3 * size // 4, 3 * size // 4]] * 2)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    import warnings

    _register_onnx_symbolics(opset)
    with warnings.catch_warnings(), _traceable_focus_maps():
        warnings.simplefilter("ignore")  # tracer warnings about constant sizes
        torch.onnx.export(
            graph,
            (images, boxes),
            str(out),
            input_names=["images", "boxes"],
            output_names=["depth_um"],
            dynamic_axes={"images": {0: "batch"}, "boxes": {0: "batch"}, "depth_um": {0: "batch"}},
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
