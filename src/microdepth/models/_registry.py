"""The model registry: builders by name, `create_model`, and the spec a checkpoint keeps."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from microdepth._errors import ConfigError
from microdepth.models._backbones import OTMRCNN, SmallResNet, TorchvisionRegressor
from microdepth.models._base import HEADS, DepthRegressor
from microdepth.models._fusion import DeepEnsemble, PhysicsFusionRegressor, PhysicsOnlyRegressor
from microdepth.models._weights import _read_state_dict, _torchvision_models

ModelBuilder = Callable[..., DepthRegressor]
_REGISTRY: dict[str, ModelBuilder] = {}


def register_model(name: str) -> Callable[[ModelBuilder], ModelBuilder]:
    """Decorator registering a builder ``(**kwargs) -> DepthRegressor`` under ``name``.

    Raises
    ------
    ConfigError
        If ``name`` is already registered.
    """

    def decorate(builder: ModelBuilder) -> ModelBuilder:
        if name in _REGISTRY:
            raise ConfigError(f"a model named {name!r} is already registered")
        _REGISTRY[name] = builder
        return builder

    return decorate


def list_models() -> list[str]:
    """Names of the registered models, sorted.

    Any torchvision classification model name (also as ``tv:<name>``) and
    ``physics-<backbone>`` for any of them are accepted by `create_model`
    as well.
    """
    return sorted(_REGISTRY)


def resolve_model_name(name: str) -> str:
    """Canonical form of a model name, or `ConfigError` listing the valid ones."""
    if name in _REGISTRY:
        return name
    if name.startswith("physics-"):
        return "physics-" + resolve_model_name(name[len("physics-") :])
    tv_name = name[3:] if name.startswith("tv:") else name
    if tv_name in _torchvision_models():
        return tv_name if tv_name in _REGISTRY else f"tv:{tv_name}"
    raise ConfigError(
        f"unknown model {name!r}; registered models: {', '.join(list_models())}; also any "
        "torchvision classification model as tv:<name> (e.g. tv:mobilenet_v3_small) and "
        "physics-<backbone> for any of these"
    )


def create_model(name: str, **kwargs: Any) -> DepthRegressor:
    """Build a depth regressor by name.

    Parameters
    ----------
    name : str
        A registered name (`list_models`), ``tv:<torchvision name>``, a bare
        torchvision name, or ``physics-<backbone>``.
    **kwargs
        ``image_size`` (default 224) for all; ``weights`` (``"none"``,
        ``"imagenet"`` or a path) for torchvision backbones; ``grid``
        (``"adaptive"`` or ``"uniform:N"``), ``measures`` (``"paper"``, the
        default, or ``"signed"``; `microdepth.physics.MEASURES`) for physics
        models; ``fusion`` (``"concat"``, the default, ``"mlp"`` or ``"gated"``; see
        `PhysicsFusionRegressor`) and ``fusion_width`` for fused ones; ``head``
        (``"point"``, the default, or ``"gaussian"``; see `HEADS`) for all.

    Returns
    -------
    DepthRegressor
        Maps ``(B, 1, S, S)`` frames in [0, 1] to ``(B,)`` depths in um.

    Examples
    --------
    >>> import torch
    >>> model = create_model("cnn", image_size=64)
    >>> model(torch.zeros(2, 1, 64, 64)).shape
    torch.Size([2])
    """
    canonical = resolve_model_name(name)
    head = kwargs.pop("head", "point")
    if head not in HEADS:
        raise ConfigError(f"head must be one of {', '.join(HEADS)}, got {head!r}")
    if canonical in _REGISTRY:
        try:
            model = _REGISTRY[canonical](**kwargs)
        except TypeError as exc:
            raise ConfigError(f"model {canonical!r}: bad keyword argument ({exc})") from None
    elif canonical.startswith("physics-"):
        grid = kwargs.pop("grid", "adaptive")
        fused = {k: kwargs.pop(k) for k in _FUSED_KWARGS if k in kwargs}
        backbone = create_model(canonical[len("physics-") :], **kwargs)
        if isinstance(backbone, PhysicsFusionRegressor | PhysicsOnlyRegressor):
            raise ConfigError(f"{name!r}: the backbone of a physics model cannot be physics")
        model = PhysicsFusionRegressor(backbone, grid=grid, **fused)
        kwargs["grid"] = grid
        kwargs.update(fused)
    else:
        model = _build_torchvision(canonical[3:], **kwargs)
    if head != "point":
        model.set_head(head)
        kwargs["head"] = head
    model.model_name = canonical
    model.model_kwargs = {k: v for k, v in kwargs.items() if k != "weights"}
    return model


def model_spec(model: DepthRegressor) -> dict[str, Any]:
    """What a checkpoint records to rebuild ``model``: ``name``, ``kwargs`` (``ensemble``: K)."""
    spec: dict[str, Any] = {"name": model.model_name, "kwargs": dict(model.model_kwargs)}
    if isinstance(model, DeepEnsemble):
        spec["ensemble"] = model.size
    return spec


def build_model(spec: dict[str, Any]) -> DepthRegressor:
    """Inverse of `model_spec`: a fresh, untrained model of that architecture."""
    kwargs = dict(spec.get("kwargs", {}))
    k = int(spec.get("ensemble", 1))
    if k > 1:
        return DeepEnsemble([create_model(spec["name"], **kwargs) for _ in range(k)])
    return create_model(spec["name"], **kwargs)


def _build_torchvision(arch: str, **kwargs: Any) -> TorchvisionRegressor:
    allowed = {"image_size", "weights"}
    bad = sorted(set(kwargs) - allowed)
    if bad:
        raise ConfigError(f"model {arch!r} takes only {sorted(allowed)}, got {bad}")
    return TorchvisionRegressor(arch, **kwargs)


@register_model("cnn")
def _cnn(image_size: int = 224, weights: str | None = "none") -> DepthRegressor:
    if weights is not None and str(weights).lower() == "imagenet":
        raise ConfigError("cnn has no ImageNet weights; use --weights none or a file")
    model = OTMRCNN(image_size=image_size)
    if weights is not None and str(weights).lower() != "none":
        model.load_state_dict(_read_state_dict(Path(weights)))
    return model


@register_model("resnet-small")
def _resnet_small(image_size: int = 96, weights: str | None = "none") -> DepthRegressor:
    if weights is not None and str(weights).lower() == "imagenet":
        raise ConfigError("resnet-small has no ImageNet weights; use --weights none or a file")
    model = SmallResNet(image_size=image_size)
    if weights is not None and str(weights).lower() != "none":
        model.load_state_dict(_read_state_dict(Path(weights)))
    return model


@register_model("resnet18")
def _resnet18(image_size: int = 224, weights: str | None = "none") -> DepthRegressor:
    return TorchvisionRegressor("resnet18", image_size=image_size, weights=weights)


@register_model("resnet50")
def _resnet50(image_size: int = 224, weights: str | None = "none") -> DepthRegressor:
    return TorchvisionRegressor("resnet50", image_size=image_size, weights=weights)


#: Keyword arguments of `PhysicsFusionRegressor` beyond the grid (kept in ``model_kwargs``).
_FUSED_KWARGS = ("measures", "fusion", "fusion_width")


def _physics_builder(backbone: str) -> ModelBuilder:
    def build(grid: str = "adaptive", **kwargs: Any) -> DepthRegressor:
        fused = {k: kwargs.pop(k) for k in _FUSED_KWARGS if k in kwargs}
        return PhysicsFusionRegressor(_REGISTRY[backbone](**kwargs), grid=grid, **fused)

    build.__doc__ = f"{backbone} fused with the physics branch."
    return build


for _backbone in ("cnn", "resnet-small", "resnet18", "resnet50"):
    register_model(f"physics-{_backbone}")(_physics_builder(_backbone))


@register_model("physics-only")
def _physics_only(
    image_size: int = 224,
    grid: str = "adaptive",
    weights: str | None = "none",
    measures: str = "paper",
) -> DepthRegressor:
    if weights is not None and str(weights).lower() != "none":
        raise ConfigError("physics-only has no pretrained weights; use --weights none")
    return PhysicsOnlyRegressor(image_size=image_size, grid=grid, measures=measures)
