"""Tests for microdepth.models and the checkpoint format."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.cost import count_macs, count_parameters
from microdepth.models import (
    OTMRCNN,
    create_model,
    imagenet_weights_path,
    list_models,
    model_spec,
    register_model,
)
from microdepth.models._inference import _ChannelsLastPool


def _frames(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 1, size, size, generator=g)


# ---------------------------------------------------------------------------
# every registered model
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", list_models())
def test_every_registered_model_forward_backward(name: str) -> None:
    torch.manual_seed(0)
    model = create_model(name, image_size=64)
    images = _frames(2, 64)
    depth = model(images)
    assert depth.shape == (2,)
    assert torch.isfinite(depth).all()
    depth.sum().backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads if g is not None)
    features = model.forward_features(images)
    assert features.shape == (2, model.num_features)
    assert torch.allclose(model.forward_head(features), depth, atol=1e-5)


def test_torchvision_backbone_by_name() -> None:
    model = create_model("tv:mobilenet_v3_small", image_size=64)
    assert model.model_name == "tv:mobilenet_v3_small"
    assert model(_frames(2, 64)).shape == (2,)
    assert create_model("shufflenet_v2_x0_5", image_size=64).model_name == "tv:shufflenet_v2_x0_5"


# ---------------------------------------------------------------------------
# Table I
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "params_m", "gflops"),
    [("cnn", "25.78", "0.53"), ("resnet18", "11.18", "1.82"), ("resnet50", "23.51", "4.13")],
)
def test_table_one_params_and_gflops(name: str, params_m: str, gflops: str) -> None:
    model = create_model(name)
    assert f"{count_parameters(model) / 1e6:.2f}" == params_m
    assert f"{count_macs(model) / 1e9:.2f}" == gflops


def test_cnn_parameter_count_by_hand() -> None:
    convs = (3 * 9 + 1) * 32 + (32 * 9 + 1) * 64 + (64 * 9 + 1) * 128
    dense = (128 * 28 * 28 + 1) * 256 + 257
    assert count_parameters(OTMRCNN(224)) == convs + dense


def test_fusion_adds_one_weight_per_physics_feature() -> None:
    fused = create_model("physics-resnet50")
    plain = create_model("resnet50")
    assert fused.num_features == 2048 + fused.physics.num_features
    assert count_parameters(fused) - count_parameters(plain) == fused.physics.num_features
    assert create_model("physics-resnet18", grid="uniform:4").physics.num_cells == 16


def test_models_cli_prints_table_one(
    capsys: pytest.CaptureFixture[str], run_cli: Callable[[str, list[str]], int]
) -> None:
    assert run_cli("_models", ["models"]) == 0
    lines = {ln.split()[0]: ln.split() for ln in capsys.readouterr().out.splitlines() if ln}
    assert lines["cnn"][1:3] == ["25.78", "0.53"]
    assert lines["resnet18"][1:3] == ["11.18", "1.82"]
    assert lines["resnet50"][1:3] == ["23.51", "4.13"]


# ---------------------------------------------------------------------------
# registry and bad input
# ---------------------------------------------------------------------------
def test_unknown_model_lists_valid_names() -> None:
    with pytest.raises(ConfigError, match=r"unknown model 'resnet51'.*cnn.*resnet50"):
        create_model("resnet51")


def test_duplicate_registration_is_an_error() -> None:
    with pytest.raises(ConfigError, match="already registered"):
        register_model("cnn")(lambda **kw: OTMRCNN())


@pytest.mark.parametrize(
    ("shape", "match"),
    [
        ((2, 3, 64, 64), "one gray channel"),
        ((2, 1, 32, 32), "built for 64x64"),
        ((1, 64, 64), r"\(B, 1, H, W\)"),
    ],
)
def test_bad_input_shape(shape: tuple[int, ...], match: str) -> None:
    model = create_model("cnn", image_size=64)
    with pytest.raises(InputError, match=match):
        model(torch.zeros(shape))


def test_imagenet_weights_never_downloaded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))

    def no_download(*args: object, **kwargs: object) -> None:
        raise AssertionError("a download was attempted")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", no_download)
    monkeypatch.setattr(torch.hub, "download_url_to_file", no_download)
    expected = tmp_path / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
    assert imagenet_weights_path("resnet18") == expected
    with pytest.raises(ConfigError, match=r"resnet18-f37072fd\.pth.*never downloads"):
        create_model("resnet18", weights="imagenet")


def test_imagenet_weights_load_from_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import torchvision

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    reference = torchvision.models.resnet18()
    path = imagenet_weights_path("resnet18")
    path.parent.mkdir(parents=True)
    torch.save(reference.state_dict(), path)
    model = create_model("resnet18", weights="imagenet", image_size=64)
    assert torch.equal(model.net.conv1.weight, reference.conv1.weight)
    assert "weights" not in model.model_kwargs
    with pytest.raises(ConfigError, match="no ImageNet weights"):
        create_model("cnn", weights="imagenet")


# ---------------------------------------------------------------------------
# checkpoints
# ---------------------------------------------------------------------------
def _save(model: torch.nn.Module, path: Path) -> Path:
    meta = ckpt.CheckpointMeta.from_json({"model": model_spec(model)})
    return ckpt.write_checkpoint(path, ckpt.model_tensors(model), meta)


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    model = create_model("cnn", image_size=32)
    path = _save(model, tmp_path / "run" / "model.safetensors")
    loaded, meta = ckpt.load_model(tmp_path / "run")
    assert meta.model == ckpt.ModelSpec("cnn", {"image_size": 32})
    x = _frames(3, 32)
    model.eval()
    assert torch.equal(loaded(x), model(x))
    assert not list(path.parent.glob("*.tmp"))


def test_pickled_checkpoint_is_rejected(tmp_path: Path) -> None:
    model = create_model("cnn", image_size=32)
    path = tmp_path / "model.safetensors"
    torch.save({"model": model.state_dict(), "payload": os.system}, path)
    with pytest.raises(ckpt.CheckpointError, match="pickled PyTorch file"):
        ckpt.load_model(path)
    assert issubclass(ckpt.CheckpointError, InputError)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "no-meta"])
def test_corrupt_checkpoint_is_rejected(tmp_path: Path, damage: str) -> None:
    model = create_model("cnn", image_size=32)
    path = _save(model, tmp_path / "model.safetensors")
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a checkpoint at all, just text" * 10)
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        from safetensors.torch import save_file

        save_file({"w": torch.zeros(2)}, str(path))
    with pytest.raises(ckpt.CheckpointError):
        ckpt.load_model(path)


def test_checkpoint_of_another_architecture(tmp_path: Path) -> None:
    small = create_model("cnn", image_size=32)
    path = _save(small, tmp_path / "model.safetensors")
    with pytest.raises(ckpt.CheckpointError, match="holds a cnn model, not resnet18"):
        ckpt.load_model(path, expect="resnet18")
    # Metadata that names one architecture over the weights of another.
    other = create_model("tv:shufflenet_v2_x0_5", image_size=32)
    tensors = ckpt.model_tensors(other)
    meta = ckpt.CheckpointMeta.from_json({"model": {"name": "cnn", "kwargs": {"image_size": 32}}})
    ckpt.write_checkpoint(path, tensors, meta)
    with pytest.raises(ckpt.CheckpointError, match="do not fit the architecture"):
        ckpt.load_model(path)


def test_checkpoint_metadata_is_plain_json(tmp_path: Path) -> None:
    from safetensors import safe_open

    path = _save(create_model("cnn", image_size=32), tmp_path / "m.safetensors")
    with safe_open(str(path), framework="pt") as fh:
        meta = json.loads(fh.metadata()["microdepth"])
    assert meta["format"] == "microdepth-checkpoint"


# ---------------------------------------------------------------------------
# the inference form
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "layout"),
    [
        ("physics-resnet18", "contiguous"),
        ("physics-resnet18", "channels_last"),
        ("resnet18", "auto"),
        ("cnn", "channels_last"),
        ("cnn", "contiguous"),
    ],
)
def test_inference_form_gives_the_models_depths(
    name: str, layout: str, trained_like: Callable[..., torch.nn.Module]
) -> None:
    from microdepth.models import inference_form

    torch.manual_seed(0)
    model = trained_like(create_model(name, image_size=64))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    n_norms = sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    form = inference_form(model, layout)
    images = _frames(3, 64, seed=1)
    boxes = torch.tensor([[8, 10, 40, 44], [0, 0, 64, 64], [20, 16, 52, 60]])
    with torch.inference_mode():
        want, got = model(images, boxes), form(images, boxes)
    # the same function: the unfolded model is the reference, to float32 rounding
    torch.testing.assert_close(got, want, rtol=2e-5, atol=2e-5)
    assert float(want.std()) > 1e-3  # the frames give different depths
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in form.modules())
    assert form.inference_layout in ("contiguous", "channels_last")
    if layout != "auto":
        assert form.inference_layout == layout
    convs = [m for m in form.modules() if isinstance(m, torch.nn.Conv2d)]
    fmt = (
        torch.channels_last if form.inference_layout == "channels_last" else torch.contiguous_format
    )
    assert convs and all(c.weight.is_contiguous(memory_format=fmt) for c in convs)
    assert not any(p.requires_grad for p in form.parameters())
    # every max pool reads channels-last memory
    n_pools = sum(type(m) is torch.nn.MaxPool2d for m in model.modules())
    assert n_pools == sum(isinstance(m, _ChannelsLastPool) for m in form.modules()) > 0
    # the model itself is untouched: its norms and weights as they were
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()) == n_norms
    assert (n_norms > 0) == ("resnet" in name)
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


@pytest.mark.parametrize("pool", [torch.nn.MaxPool2d(3, 2, 1), torch.nn.MaxPool2d(2)])
def test_channels_last_pool_gives_the_pools_maximum(pool: torch.nn.MaxPool2d) -> None:
    wrapped = _ChannelsLastPool(pool)
    x = torch.randn(1, 16, 33, 31, generator=torch.Generator().manual_seed(0))
    want = pool(x)
    got = wrapped(x)
    assert torch.equal(got, want)  # a maximum: exact in any layout
    assert got.is_contiguous()  # handed back in the input's layout
    last = wrapped(x.contiguous(memory_format=torch.channels_last))
    assert torch.equal(last, want) and last.is_contiguous(memory_format=torch.channels_last)
    # odd sizes, padding and ceil mode go through the pool's own arguments
    ceil = torch.nn.MaxPool2d(2, ceil_mode=True)
    assert torch.equal(_ChannelsLastPool(ceil)(x), ceil(x))
    assert ceil(x).shape[-2:] == (17, 16)


def test_inference_network_of_torchvisions_resnet18(
    trained_like: Callable[..., torch.nn.Module],
) -> None:
    import torchvision

    from microdepth.models import inference_network

    torch.manual_seed(0)
    net = trained_like(torchvision.models.resnet18())
    x = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        want = net(x)
        for layout in ("contiguous", "channels_last"):
            form = inference_network(net, layout)
            torch.testing.assert_close(form(x), want, rtol=2e-5, atol=2e-5)
            assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in form.modules())
            assert sum(isinstance(m, _ChannelsLastPool) for m in form.modules()) == 1
            fmt = torch.channels_last if layout == "channels_last" else torch.contiguous_format
            assert form.conv1.weight.is_contiguous(memory_format=fmt)
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules()) == 20  # untouched
    with pytest.raises(ConfigError, match="layout"):
        inference_network(net, "auto")


def test_inference_form_of_an_ensemble_and_a_bad_layout(
    trained_like: Callable[..., torch.nn.Module],
) -> None:
    from microdepth.models import DeepEnsemble, inference_form

    torch.manual_seed(0)
    members = [trained_like(create_model("resnet18", image_size=48), seed=s) for s in (0, 1)]
    for m in members:
        m.set_head("gaussian")
    ens = DeepEnsemble(members).eval()
    form = inference_form(ens, "contiguous")
    images = _frames(2, 48, seed=2)
    with torch.inference_mode():
        (d0, s0), (d1, s1) = ens.predict_with_sigma(images), form.predict_with_sigma(images)
    torch.testing.assert_close(d1, d0, rtol=2e-5, atol=2e-5)
    torch.testing.assert_close(s1, s0, rtol=2e-5, atol=2e-5)
    assert float((d0 - d1).abs().max()) < 1e-4 < float(s0.min())
    with pytest.raises(ConfigError, match="layout must be one of"):
        inference_form(ens, "nhwc")
