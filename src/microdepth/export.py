"""ONNX export of a model, physics branch included.

`export_onnx` writes the whole model to ONNX. For the physics models the
robot localisation (Gaussian blur, Otsu threshold, OpenCV contours) is not a
tensor program and stays outside the graph: the exported model takes the
robot boxes as a second input, ``boxes`` ``(B, 4)`` int64 from
`microdepth.physics.locate_robots`, and computes the grid, the six focus
measures, the normalisation, the backbone and the fused head inside the
graph. Its ``images`` are frames prepared as the model's were
(`microdepth.data.prepare_frame` with the checkpoint's preprocessing record);
the graph is traced on two of the shipped real frames prepared that way.

The ``onnx`` package is optional (``pip install microdepth[onnx]``); without
it the export says so.
"""

from __future__ import annotations

import importlib.util
import os
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.onnx import register_custom_op_symbolic, unregister_custom_op_symbolic
from torch.onnx import symbolic_helper as sym

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.data import Preprocessing, prepare_frame
from microdepth.io import read_image
from microdepth.models import (
    DeepEnsemble,
    DepthRegressor,
    PhysicsFusionRegressor,
    PhysicsOnlyRegressor,
)
from microdepth.physics import PhysicsBranch, locate_robots
from microdepth.physics.focus import focus_features
from microdepth.physics.grids import grid_partition
from microdepth.samples import real_frame_paths

__all__ = ["export_onnx"]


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
        size = self.image_size
        # The frame size is fixed by the model, so the grid edges are built from
        # Python integers and end up as constants of the graph.
        part = grid_partition(physics.spec, (size, size), boxes, device=images.device)
        return physics.normalise(focus_features(images, part))

    def _features(self, m: Any, images: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        if isinstance(m, PhysicsFusionRegressor):
            deep = m.backbone.forward_features(images)
            return m.join(deep, self._physics(m.physics, images, boxes))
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


def _example_inputs(preprocessing: Preprocessing) -> tuple[torch.Tensor, torch.Tensor]:
    """Two shipped real frames prepared as the model's frames are ``(2, 1, S, S)``, and
    their robot boxes ``(2, 4)``: what the graph is traced on."""
    paths = real_frame_paths()[:2]
    images = np.stack([prepare_frame(read_image(p), preprocessing, source=p).image for p in paths])
    x = torch.from_numpy(images)[:, None]
    boxes, _ = locate_robots(x[:, 0])
    return x, boxes


def export_onnx(
    checkpoint: str | os.PathLike[str] | nn.Module,
    path: str | os.PathLike[str],
    *,
    opset: int = 18,
) -> Path:
    """Export a model (a checkpoint or a module) to ONNX, physics branch included.

    The graph has the input ``images`` ``(B, 1, S, S)`` float32 in [0, 1]
    (frames prepared by `microdepth.data.prepare_frame` with the checkpoint's
    `microdepth.data.Preprocessing`) and, for physics models, ``boxes``
    ``(B, 4)`` int64 robot boxes (row0, col0, row1, col1) on those images
    from `microdepth.physics.locate_robots` (the OpenCV localisation is not
    exportable; models without a physics branch have no ``boxes`` input);
    output ``depth_um`` ``(B,)`` and, for a Gaussian head or an ensemble,
    ``sigma_um`` ``(B,)`` (calibrated as the checkpoint's ``uncertainty``
    record says; a point model's constant sigma is the record's
    ``residual_um``). The batch is dynamic, the frame size fixed at the
    model's ``image_size``. The frame checks of `microdepth.physics.quality` are not
    part of the graph.

    Raises
    ------
    ConfigError
        Without the ``onnx`` package, or for a physics branch with the
        ``signed`` measures (not exportable).
    """
    if importlib.util.find_spec("onnx") is None:
        raise ConfigError(
            "ONNX export needs the onnx package, which is not installed: "
            "pip install 'microdepth[onnx]' (or pip install onnx)"
        )
    scale = 1.0
    if isinstance(checkpoint, nn.Module):
        model: Any = checkpoint
        preprocessing = Preprocessing(image_size=int(model.image_size))
    else:
        model, meta = ckpt.load_model(checkpoint)
        preprocessing = meta.preprocessing
        if meta.uncertainty.kind == "model":
            scale = meta.uncertainty.scale
    model = model.cpu().float().eval()
    signed = [m.measures for m in model.modules() if isinstance(m, PhysicsBranch)]
    if any(measures != "paper" for measures in signed):
        raise ConfigError(
            f"ONNX export covers the paper's focus measures only; this model's physics branch "
            f"uses measures={signed[0]!r} (its background median has no ONNX form here)"
        )
    graph = _OnnxGraph(model, sigma_scale=scale).eval()
    images, boxes = _example_inputs(preprocessing)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    outputs = ["depth_um", "sigma_um"] if graph.with_sigma else ["depth_um"]
    axes = {"images": {0: "batch"}, "boxes": {0: "batch"}} | {o: {0: "batch"} for o in outputs}
    with warnings.catch_warnings(), _onnx_symbolics(opset):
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
def _onnx_symbolics(opset: int) -> Iterator[None]:
    """ONNX forms of the scatters the focus pooling uses, registered for one export.

    ``out.index_reduce_(0, index, src, "amax", include_self=True)`` with a 1-D
    ``index`` is ScatterND(out, index[:, None], src, reduction="max");
    ``index_add_`` the same with "add"; ``scatter_reduce_(dim, index, src,
    "amax")`` is ScatterElements(reduction="max") (torch's own form wraps it
    in an If whose declared output shape onnxruntime finds wrong at run time,
    VerifyOutputSizes); ``bincount`` a ScatterElements add into zeros
    (reductions need opset 18). They are torch's registrations for this
    export only: on leaving, torch's own symbolics are back.
    """
    if opset < 18:
        raise InputError(f"ONNX export needs opset 18 or newer (scatter max), got {opset}")

    def max_axis(name: str, dim: Any, reduce: Any, include_self: Any) -> int:
        # The axis of a scatter-max that keeps the target's values, else an error.
        d = int(sym._get_const(dim, "i", "dim"))
        how = sym._get_const(reduce, "s", "reduce")
        if how != "amax" or not sym._get_const(include_self, "b", "include_self"):
            raise InputError(f"ONNX export: {name}(dim={d}, {how!r}) is not supported")
        return d

    def index_reduce(
        g: Any, self: Any, dim: Any, index: Any, source: Any, reduce: Any, include_self: Any
    ) -> Any:
        if max_axis("index_reduce", dim, reduce, include_self) != 0:
            raise InputError("ONNX export: index_reduce along a dim other than 0 is not supported")
        axis = g.op("Constant", value_t=torch.tensor([1], dtype=torch.int64))
        idx = g.op("Unsqueeze", index, axis)
        return g.op("ScatterND", self, idx, source, reduction_s="max")

    def bincount(g: Any, self: Any, weights: Any, minlength: Any) -> Any:
        # Only the form the focus pooling uses: no weights, every value below
        # minlength, so the result has exactly minlength bins.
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
        d = sym._get_const(dim, "i", "dim")
        if d != 0 or (not sym._is_none(alpha) and sym._maybe_get_const(alpha, "f") != 1):
            raise InputError(f"ONNX export: index_add(dim={d}) with alpha is not supported")
        axis = g.op("Constant", value_t=torch.tensor([1], dtype=torch.int64))
        idx = g.op("Unsqueeze", index, axis)
        return g.op("ScatterND", self, idx, source, reduction_s="add")

    def scatter_reduce(
        g: Any, self: Any, dim: Any, index: Any, source: Any, reduce: Any, include_self: Any
    ) -> Any:
        d = max_axis("scatter_reduce", dim, reduce, include_self)
        return g.op("ScatterElements", self, index, source, axis_i=d, reduction_s="max")

    symbolics: dict[str, Callable[..., Any]] = {
        "aten::index_reduce": index_reduce,
        "aten::index_add": index_add,
        "aten::bincount": bincount,
        "aten::scatter_reduce": scatter_reduce,
    }
    for name, fn in symbolics.items():
        register_custom_op_symbolic(name, fn, opset)
    try:
        yield
    finally:
        for name in symbolics:
            unregister_custom_op_symbolic(name, opset)
