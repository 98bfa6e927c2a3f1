"""ONNX export: the graph agrees with torch, onnxruntime runs it without warnings, and the
export leaves torch's ONNX registry and microdepth's modules as they were."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from microdepth.data import Preprocessing, prepare_frame
from microdepth.export import export_onnx
from microdepth.io import read_image
from microdepth.models import create_model
from microdepth.physics import extract_features, focus, locate_robots
from microdepth.samples import real_frame_paths

ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

SIZE = 64


def _prepared(frames: list[np.ndarray]) -> torch.Tensor:
    pre = Preprocessing(image_size=SIZE)
    return torch.from_numpy(np.stack([prepare_frame(f, pre).image for f in frames]))[:, None]


@pytest.fixture(scope="module")
def gaussian_model(trained_like: Callable[..., nn.Module], sim_robot: Any) -> nn.Module:
    """A Gaussian-head ``physics-resnet18`` whose feature normalisation is fitted on 40
    frames of one simulated robot and the shipped frames, as training leaves it: features
    that barely vary over such a set get a small spread, so their rounding shows in the
    depth."""
    torch.manual_seed(0)
    model: Any = trained_like(create_model("physics-resnet18", image_size=SIZE, head="gaussian"))
    frames = list(sim_robot.frames(np.linspace(1.0, 5.0, 40), seed=11))
    train = _prepared(frames + [read_image(p) for p in real_frame_paths()])
    boxes, _ = locate_robots(train[:, 0])
    model.physics.fit_normalisation(extract_features(train, model.physics.spec, boxes=boxes))
    return model.eval()


@pytest.mark.numerics
def test_onnx_agrees_with_torch_on_shipped_and_simulated_frames(
    gaussian_model: Any, sim_robot: Any, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    path = export_onnx(gaussian_model, tmp_path / "model.onnx")
    frames = [read_image(p) for p in real_frame_paths()]
    frames += list(sim_robot.frames(np.linspace(-6.0, 8.0, 54), seed=3))
    x = _prepared(frames)
    boxes, _ = locate_robots(x[:, 0])
    capfd.readouterr()
    options = ort.SessionOptions()
    options.log_severity_level = 1  # info and up: VerifyOutputSizes is a warning
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    depth, sigma = session.run(None, {"images": x.numpy(), "boxes": boxes.numpy()})
    printed = capfd.readouterr()
    assert "VerifyOutputSizes" not in printed.out + printed.err
    with torch.no_grad():  # torch takes the compiled kernel on the CPU, the graph torch's ops
        ref_depth, ref_sigma = gaussian_model.predict_with_sigma(x, boxes)
    assert float(ref_depth.std()) > 0.05  # the depths vary over the frames
    assert np.max(np.abs(depth - ref_depth.numpy())) < 1e-3
    assert np.max(np.abs(sigma - ref_sigma.numpy())) < 1e-3


def _scatter_graph(path: Path) -> list[tuple[str, list[bytes]]]:
    """Nodes of a graph with an index_add and a scatter-max, exported by torch's own forms."""

    class Scatters(nn.Module):
        def forward(self, src: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            added = torch.zeros(3).index_add(0, idx, src)
            return torch.zeros(3).scatter_reduce(0, idx, src, "amax", include_self=True) + added

    args = (torch.ones(3), torch.tensor([0, 0, 2]))
    torch.onnx.export(Scatters(), args, str(path), opset_version=18, dynamo=False)
    nodes = onnx.load(str(path)).graph.node
    return [(n.op_type, [a.s for a in n.attribute if a.name == "reduction"]) for n in nodes]


def test_export_leaves_torch_and_microdepth_as_they_were(
    gaussian_model: Any, tmp_path: Path
) -> None:
    before = _scatter_graph(tmp_path / "before.onnx")
    maps = focus.focus_maps
    export_onnx(gaussian_model, tmp_path / "model.onnx")
    assert focus.focus_maps is maps
    assert _scatter_graph(tmp_path / "after.onnx") == before


@pytest.mark.numerics
@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
@pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:FutureWarning")
def test_traced_focus_maps_equal_eager_ones() -> None:
    """The graph records every step of the maps (the Brenner map included), so an export
    needs no stand-in for them."""
    frames = torch.rand(2, 40, 33, generator=torch.Generator().manual_seed(1))
    traced = torch.jit.trace(lambda f: tuple(focus.focus_maps(f)), (frames,))
    other = torch.rand(2, 40, 33, generator=torch.Generator().manual_seed(2))
    for got, want in zip(traced(other), focus.focus_maps(other), strict=True):
        assert torch.equal(got, want)
    assert float(focus.focus_maps(other).brenner[:, :, :-2].min()) >= 0.0
    assert torch.count_nonzero(focus.focus_maps(other).brenner[:, :, -2:]) == 0


#: float32 rounding of a sum of about 1000 terms (a 64 px frame's cells, a 256-wide
#: layer), relative to the size of the result: 1000 * 2**-24 ~ 6e-5, here 1e-4.
F32_SUM = 1000 * float(np.finfo(np.float32).eps) / 2


@pytest.mark.parametrize("fusion", ["concat", "mlp"])
def test_fused_small_model_onnx_agrees_with_torch_one_frame_and_many(
    fusion: str, trained_like: Callable[..., nn.Module], sim_robot: Any, tmp_path: Path
) -> None:
    """``physics-resnet-small`` with each fusion, a Gaussian head and a fitted feature
    normalisation: the graph gives torch's depth and sigma on a batch and frame by frame
    (the batch is dynamic, the graph traced on two frames), to float32 rounding."""
    torch.manual_seed(1)
    model: Any = trained_like(
        create_model("physics-resnet-small", image_size=SIZE, head="gaussian", fusion=fusion)
    )
    train = _prepared(list(sim_robot.frames(np.linspace(1.0, 5.0, 30), seed=12)))
    boxes, _ = locate_robots(train[:, 0])
    model.physics.fit_normalisation(extract_features(train, model.physics.spec, boxes=boxes))
    model.eval()
    path = export_onnx(model, tmp_path / f"{fusion}.onnx")
    frames = [read_image(p) for p in real_frame_paths()]
    x = _prepared(frames + list(sim_robot.frames(np.linspace(-6.0, 8.0, 9), seed=5)))
    boxes, _ = locate_robots(x[:, 0])
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref_depth, ref_sigma = (t.numpy() for t in model.predict_with_sigma(x, boxes))
    assert float(ref_depth.std()) > 1e-3  # the depths vary over the frames
    depth, sigma = session.run(None, {"images": x.numpy(), "boxes": boxes.numpy()})
    single = [
        session.run(None, {"images": x[k : k + 1].numpy(), "boxes": boxes[k : k + 1].numpy()})
        for k in range(len(x))
    ]
    scale = 1.0 + float(np.abs(ref_depth).max())
    for got_depth, got_sigma in (
        (depth, sigma),
        tuple(np.concatenate(o) for o in zip(*single, strict=True)),
    ):
        np.testing.assert_allclose(got_depth, ref_depth, rtol=0, atol=F32_SUM * scale)
        np.testing.assert_allclose(got_sigma, ref_sigma, rtol=F32_SUM, atol=F32_SUM * scale)
