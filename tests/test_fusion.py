"""Fusion of the physics features: concat (the paper's) and mlp; measures and fusion kept
through create_model, the training config, checkpoints and the ONNX export."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth.cli._train import add_parser as add_train_parser
from microdepth.cli._train import config_from_args
from microdepth.export import export_onnx
from microdepth.models import PhysicsFusionRegressor, create_model
from microdepth.models._registry import build_model, model_spec
from microdepth.train import TrainConfig, train
from microdepth.train._recipe import RECIPES, make_optimizer
from microdepth.train._stages import make_model


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_mlp_fusion_parameter_count_and_shapes() -> None:
    concat = create_model("physics-cnn", image_size=32)
    mlp = create_model("physics-cnn", image_size=32, fusion="mlp", measures="signed")
    assert isinstance(mlp, PhysicsFusionRegressor)
    d = concat.backbone.num_features  # type: ignore[union-attr]
    p_paper, p_signed, width = 52 * 6, 52 * 8, 64
    assert concat.num_features == d + p_paper and mlp.num_features == d + width
    backbone = _count(concat.backbone)  # type: ignore[arg-type]
    assert _count(concat) == backbone + (d + p_paper + 1)
    fuse = 2 * p_signed + (p_signed * width + width) + (width * width + width)
    assert _count(mlp) == backbone + fuse + (d + width + 1)
    x = torch.rand(3, 1, 32, 32)
    assert mlp(x).shape == (3,) and mlp.forward_features(x).shape == (3, d + width)
    narrow = create_model("physics-cnn", image_size=32, fusion="mlp", fusion_width=8)
    assert narrow.num_features == d + 8
    with pytest.raises(ConfigError, match="fusion must be one of concat, mlp, gated"):
        create_model("physics-cnn", image_size=32, fusion="sum")


def test_concat_fusion_is_the_papers_model() -> None:
    """Explicit defaults build the same weights as before, and the output is the head over
    cat(backbone features, normalised physics features)."""
    torch.manual_seed(5)
    default = create_model("physics-resnet18", image_size=32).eval()
    torch.manual_seed(5)
    named = create_model(
        "physics-resnet18", image_size=32, fusion="concat", measures="paper"
    ).eval()
    sd_a, sd_b = default.state_dict(), named.state_dict()
    assert list(sd_a) == list(sd_b) and not any(k.startswith("fuse") for k in sd_a)
    for k in sd_a:
        assert torch.equal(sd_a[k], sd_b[k]), k
    x = torch.rand(2, 1, 32, 32)
    with torch.no_grad():
        out = named(x)
        deep = named.backbone.forward_features(x)  # type: ignore[operator]
        phys = named.physics(x)  # type: ignore[operator]
        by_hand = named.head(torch.cat([deep, phys], 1)).squeeze(-1)  # type: ignore[operator]
    assert torch.equal(default(x), out) and torch.equal(out, by_hand)


def test_fusion_and_measures_survive_a_spec_round_trip() -> None:
    model = create_model("physics-cnn", image_size=32, fusion="mlp", measures="signed")
    assert model.model_kwargs == {"image_size": 32, "fusion": "mlp", "measures": "signed"}
    rebuilt = build_model(model_spec(model))
    assert isinstance(rebuilt, PhysicsFusionRegressor)
    assert rebuilt.fusion == "mlp" and rebuilt.physics.measures == "signed"
    assert list(rebuilt.state_dict()) == list(model.state_dict())
    other = create_model("physics-tv:resnet18", image_size=32, fusion="mlp")
    assert other.model_kwargs["fusion"] == "mlp"
    assert build_model(model_spec(other)).fusion == "mlp"  # type: ignore[union-attr]


def test_train_config_passes_measures_and_fusion() -> None:
    cfg = TrainConfig(model="physics-cnn", image_size=32, measures="signed", fusion="mlp")
    model = make_model(cfg)
    assert model.physics.measures == "signed" and model.fusion == "mlp"  # type: ignore[union-attr]
    paper = TrainConfig(model="physics-cnn", image_size=32, recipe="paper").resolved()
    assert make_model(paper).model_kwargs == {"image_size": 32, "grid": "adaptive"}
    accurate = TrainConfig(model="physics-cnn", image_size=32).resolved()
    assert make_model(accurate).model_kwargs["fusion"] == "gated"  # the accurate recipe's default
    only = TrainConfig(model="physics-only", image_size=32).resolved()
    assert "fusion" not in make_model(only).model_kwargs
    for bad in ({"measures": "odd"}, {"fusion": "sum"}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            TrainConfig(model="physics-cnn", **bad).validate()  # type: ignore[arg-type]


def test_train_command_line_sets_measures_and_fusion() -> None:
    parser = argparse.ArgumentParser(prog="microdepth")
    add_train_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["train", "--measures", "signed", "--fusion", "mlp"])
    cfg = config_from_args(args)
    assert (cfg.measures, cfg.fusion) == ("signed", "mlp")
    default = config_from_args(parser.parse_args(["train"]))
    assert (default.measures, default.fusion) == ("paper", None)
    assert default.resolved().fusion == "gated"
    assert config_from_args(
        parser.parse_args(["train", "--recipe", "paper"])
    ).resolved().fusion == ("concat")
    assert {"measures", "fusion"} <= set(default.identity())


def test_trained_signed_mlp_checkpoint_rebuilds(
    tmp_path: Path,
    make_blur_dataset: Callable[..., np.ndarray],
    tiny_config: Callable[..., TrainConfig],
) -> None:
    data = tmp_path / "data"
    make_blur_dataset(data, n=40, size=32)
    cfg = tiny_config(data, tmp_path / "run", model="physics-cnn", measures="signed", fusion="mlp")
    train(cfg)
    model, meta = ckpt.load_model(tmp_path / "run")
    assert isinstance(model, PhysicsFusionRegressor)
    assert model.fusion == "mlp" and model.physics.measures == "signed"
    assert meta.config is not None and meta.config["measures"] == "signed"
    # the fitted statistics of the signed columns were saved: not the initial zeros and ones
    mean = model.physics.feature_mean.view(52, 8)
    assert float(mean[:36, 6:].abs().sum()) > 0.0


def test_onnx_export_of_mlp_fusion_matches_torch_and_signed_is_refused(tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=48, fusion="mlp").eval()
    model.physics.feature_std.uniform_(0.5, 2.0)  # type: ignore[operator]
    path = export_onnx(model, tmp_path / "mlp.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(3)
    images = torch.from_numpy(rng.uniform(0.3, 0.6, (2, 1, 48, 48)).astype(np.float32))
    boxes = torch.tensor([[8, 8, 40, 40], [4, 10, 44, 30]])
    got = session.run(None, {"images": images.numpy(), "boxes": boxes.numpy()})[0]
    with torch.no_grad():
        want = model(images, boxes).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    signed = create_model("physics-cnn", image_size=48, measures="signed").eval()
    with pytest.raises(ConfigError, match="measures='signed'"):
        export_onnx(signed, tmp_path / "signed.onnx")


def test_gated_fusion_starts_as_its_backbone_and_learns_to_use_the_physics() -> None:
    # At initialisation the gate is 0: the output is the backbone's head over its own
    # features, whatever the physics features; the gate alone gets a gradient at first.
    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=32, fusion="gated").eval()
    assert isinstance(model, PhysicsFusionRegressor) and model.fuse_gate is not None
    x = torch.rand(4, 1, 32, 32)
    d = model.backbone.num_features
    phys = torch.randn(4, model.physics.num_features)
    out = model(x, physics=phys)
    deep = model.backbone.forward_features(x)
    alone = deep @ model.head.weight[0, :d] + model.head.bias[0]
    assert torch.allclose(out, alone, atol=1e-6)
    assert torch.allclose(model(x, physics=100 * phys), out, atol=1e-6)
    (model(x, physics=phys) ** 2).sum().backward()
    assert float(model.fuse_gate.grad.abs()) > 0  # type: ignore[union-attr]
    fuse_grads = [p.grad for p in model.fuse.parameters()]
    assert all(g is None or float(g.abs().max()) == 0 for g in fuse_grads)
    # the gate is decayed (towards the plain backbone), the other 1-D parameters are not
    opt = make_optimizer(model, RECIPES["accurate"], lr=1e-3, weight_decay=0.05)
    decayed = next(g for g in opt.param_groups if g["weight_decay"] > 0)["params"]
    assert any(p is model.fuse_gate for p in decayed)
    assert not any(p is model.head.bias for p in decayed)
