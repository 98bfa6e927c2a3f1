"""Depth regressors: a registry of architectures and the physics fusion wrapper.

Every model maps a batch of gray frames ``(B, 1, H, W)`` in [0, 1] to depths
in micrometres ``(B,)`` and exposes the same seam:

``forward_features(images) -> (B, D)``
    everything up to the final regression layer (for a ResNet the pooled
    2048-vector, for the OTMR CNN the 256-unit hidden layer);
``forward_head(features) -> (B,)``
    the final linear layer.

Uncertainty
-----------
A model's head is ``"point"`` (one output, trained with MSE) or
``"gaussian"`` (two outputs: the mean and the log-variance of a Gaussian
over the depth, trained with its negative log-likelihood; see `HEADS`). In
both cases `forward` returns the depth ``(B,)``; `predict_with_sigma`
returns the depth and its standard deviation (NaN for a point head, which
has no spread of its own). A `DeepEnsemble` of K members averages their
depths and reports ``sigma^2 = mean(member variance) + variance(member
depths)`` (Lakshminarayanan et al., NeurIPS 2017).

The physics models (``physics-<backbone>``) concatenate the standardised
physics features of `microdepth.physics.PhysicsBranch` with the backbone's
``forward_features`` and feed the result to a new final linear layer, as in
the paper (Fig. 1).

Input convention
----------------
Backbones see the gray frame repeated on three channels, normalised with the
ImageNet mean and standard deviation *inside* the model
(`GrayToImageNet`). ImageNet weights therefore apply unchanged, and a
checkpoint needs no preprocessing outside the model beyond the ROI crop and
resize of `microdepth.preprocess`. The OTMR CNN goes through the same step so
that every model is fed identically (this is also how the paper's 0.53
GFLOPs come out: the first convolution has three input channels).

Registry
--------
`create_model` builds a registered model by name; names not registered are
resolved as ``tv:<name>`` or a bare torchvision classification model name
(a `TorchvisionRegressor`) and ``physics-<backbone>`` for any backbone that
resolves. `register_model` refuses a name that is already taken.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from microdepth._errors import ConfigError, InputError

__all__ = [
    "HEADS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "LAYOUTS",
    "OTMRCNN",
    "DeepEnsemble",
    "DepthRegressor",
    "GrayToImageNet",
    "PhysicsFusionRegressor",
    "PhysicsOnlyRegressor",
    "TorchvisionRegressor",
    "build_model",
    "create_model",
    "imagenet_weights_path",
    "inference_form",
    "inference_network",
    "list_models",
    "model_spec",
    "register_model",
    "resolve_model_name",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Output heads: ``point`` (depth, MSE) and ``gaussian`` (depth and log-variance, Gaussian NLL).
HEADS = ("point", "gaussian")
#: Memory layouts of the convolution weights in `inference_form`; "auto" times both.
LAYOUTS = ("auto", "contiguous", "channels_last")
#: Log-variance range of a Gaussian head, um^2: sigma from about 2.5e-3 um to 400 um.
LOG_VAR_RANGE = (-12.0, 12.0)

ModelBuilder = Callable[..., "DepthRegressor"]
_REGISTRY: dict[str, ModelBuilder] = {}


# ----------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------
class GrayToImageNet(nn.Module):
    """Repeat a gray frame on three channels and normalise with ImageNet statistics.

    ``(B, 1, H, W)`` in [0, 1] -> ``(B, 3, H, W)``, channel ``c`` equal to
    ``(x - mean[c]) / std[c]``. Plain tensor arithmetic, so it adds nothing
    to a thop MAC count and exports to ONNX as elementwise ops.
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return (images.expand(-1, 3, -1, -1) - self.mean) / self.std


class DepthRegressor(nn.Module):
    """Base class: gray frames ``(B, 1, S, S)`` in [0, 1] -> depth in um ``(B,)``.

    Subclasses implement `forward_features` and set ``num_features``; the head
    is one ``nn.Linear(num_features, 1)`` named ``head`` (two outputs, mean
    and log-variance, after ``set_head("gaussian")``).

    Attributes
    ----------
    image_size : int
        Side S of the square input the model was built for; `forward` checks it.
    num_features : int
        D, the width of `forward_features`.
    head_type : str
        One of `HEADS`.
    model_name, model_kwargs
        What `create_model` was called with (set by it), so a checkpoint can
        rebuild the architecture.
    inference_layout : str
        Memory layout of the convolution weights (set by `inference_form`).
    """

    image_size: int
    num_features: int
    head: nn.Module
    model_name: str
    model_kwargs: dict[str, Any]
    head_type: str = "point"
    inference_layout: str = "contiguous"

    def __init__(self, image_size: int) -> None:
        super().__init__()
        if int(image_size) < 16:
            raise ConfigError(f"image_size must be at least 16 pixels, got {image_size}")
        self.image_size = int(image_size)
        self.model_name = type(self).__name__
        self.model_kwargs = {}

    def set_head(self, kind: str) -> None:
        """Replace the head by a fresh one of kind ``kind`` (one of `HEADS`)."""
        if kind not in HEADS:
            raise ConfigError(f"head must be one of {', '.join(HEADS)}, got {kind!r}")
        self.head_type = kind
        self.head = nn.Linear(self.num_features, 2 if kind == "gaussian" else 1)

    def check_input(self, images: torch.Tensor) -> None:
        """Raise `InputError` unless ``images`` is a float ``(B, 1, S, S)`` batch."""
        if not isinstance(images, torch.Tensor):
            raise InputError(f"images must be a torch.Tensor, got {type(images).__name__}")
        if images.ndim != 4 or images.shape[1] != 1:
            raise InputError(
                f"images must have shape (B, 1, H, W) (one gray channel), got {tuple(images.shape)}"
            )
        if images.shape[2] != self.image_size or images.shape[3] != self.image_size:
            raise InputError(
                f"{self.model_name} was built for {self.image_size}x{self.image_size} frames, got "
                f"{images.shape[2]}x{images.shape[3]}; resize the frames or rebuild the model with "
                f"image_size={images.shape[2]}"
            )
        if not images.is_floating_point():
            raise InputError(f"images must be float in [0, 1], got dtype {images.dtype}")

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def forward_head(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, D)`` features -> ``(B,)`` depths in um (the mean, for a Gaussian head)."""
        out: torch.Tensor = self.head(features)
        return out[..., 0] if self.head_type == "gaussian" else out.squeeze(-1)

    def forward_head_dist(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, D)`` features -> mean ``(B,)`` um and log-variance ``(B,)`` log um^2.

        The log-variance is clamped to `LOG_VAR_RANGE`; a point head has no
        variance and raises `ConfigError`.
        """
        if self.head_type != "gaussian":
            raise ConfigError(f"{self.model_name} has a point head: no variance to return")
        out: torch.Tensor = self.head(features)
        return out[..., 0], out[..., 1].clamp(*LOG_VAR_RANGE)

    def _features(self, images: torch.Tensor, boxes: torch.Tensor | None) -> torch.Tensor:
        self.check_input(images)
        if boxes is None or not self.uses_boxes:
            return self.forward_features(images)
        return self.forward_features(images, boxes)  # type: ignore[call-arg]

    def forward(
        self,
        images: torch.Tensor,
        boxes: torch.Tensor | None = None,
        *,
        return_log_var: bool = False,
    ) -> Any:
        """``(B, 1, S, S)`` float frames in [0, 1] -> ``(B,)`` depths in um.

        ``boxes`` ``(B, 4)`` (row0, col0, row1, col1), optional: the robot
        boxes for a physics model's adaptive grid, when already known (see
        `microdepth.physics.locate_robots`); other models ignore them.
        With ``return_log_var`` (Gaussian heads only) the result is the pair
        ``(depth, log_variance)``, as the training loss needs it.
        """
        feats = self._features(images, boxes)
        if return_log_var:
            return self.forward_head_dist(feats)
        return self.forward_head(feats)

    def predict_with_sigma(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth ``(B,)`` and its standard deviation ``(B,)``, both in um.

        The sigma is the model's own: ``exp(log_var / 2)`` for a Gaussian
        head, NaN for a point head (a checkpoint supplies a validation RMSE
        for those; see `microdepth.predict.DepthEstimator`).
        """
        feats = self._features(images, boxes)
        if self.head_type == "gaussian":
            mean, log_var = self.forward_head_dist(feats)
            return mean, torch.exp(0.5 * log_var)
        depth = self.forward_head(feats)
        return depth, torch.full_like(depth, float("nan"))

    #: Whether `forward_features` takes robot boxes (the physics models).
    uses_boxes = False


class OTMRCNN(DepthRegressor):
    """The OTMR baseline CNN.

    Three 3x3 convolutions with 32, 64 and 128 channels, each followed by ReLU
    and 2x2 max-pooling, a 256-unit hidden layer with ReLU and one output.
    At 224x224: 25.78 M parameters, 0.53 GMACs (Table I).
    """

    def __init__(self, image_size: int = 224) -> None:
        super().__init__(image_size)
        if image_size % 8:
            raise ConfigError(f"cnn needs an image_size divisible by 8, got {image_size}")
        side = image_size // 8
        self.stem = GrayToImageNet()
        self.body = nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(64, 128, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Flatten(),
            nn.Linear(128 * side * side, 256),
            nn.ReLU(inplace=True),
        )
        self.num_features = 256
        self.head = nn.Linear(256, 1)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.body(self.stem(images))
        return out


def _torchvision_models() -> set[str]:
    import torchvision

    return set(torchvision.models.list_models(module=torchvision.models))


def imagenet_weights_path(arch: str) -> Path:
    """Where torchvision's cache keeps the default ImageNet weights of ``arch``.

    ``$TORCH_HOME/hub/checkpoints/<file>`` (``~/.cache/torch/hub/checkpoints``
    when ``TORCH_HOME`` is unset), the file name taken from the weights URL.
    """
    import torchvision

    try:
        weights = torchvision.models.get_model_weights(arch).DEFAULT
    except (ValueError, KeyError) as exc:
        raise ConfigError(f"torchvision has no ImageNet weights for {arch!r}") from exc
    filename = str(weights.url).rsplit("/", 1)[-1]
    return Path(torch.hub.get_dir()) / "checkpoints" / filename


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Read a state dict without running code: safetensors, or torch's weights-only loader."""
    if not path.is_file():
        raise ConfigError(f"weights file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except Exception as exc:
            raise InputError(f"{path}: not a readable safetensors file ({exc})") from None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(
            f"{path}: cannot read as a weights-only state dict ({type(exc).__name__}: {exc})"
        ) from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(f"{path}: expected a state dict, found {type(state).__name__}")
    return state


def _last_linear(net: nn.Module) -> tuple[str, nn.Linear]:
    found: tuple[str, nn.Linear] | None = None
    for name, module in net.named_modules():
        if isinstance(module, nn.Linear):
            found = (name, module)
    if found is None:
        raise ConfigError(f"{type(net).__name__} has no linear classifier to replace")
    return found


def _set_submodule(root: nn.Module, dotted: str, new: nn.Module) -> None:
    parent_name, _, child = dotted.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, child, new)


class TorchvisionRegressor(DepthRegressor):
    """Any torchvision classification backbone with a one-output regression head.

    The backbone's last ``nn.Linear`` (``fc`` of a ResNet, ``classifier[-1]``
    of a MobileNet, ...) is replaced by ``nn.Identity``; its input becomes
    ``forward_features`` and a new ``nn.Linear(D, 1)`` the head.

    Parameters
    ----------
    arch : str
        torchvision model name, e.g. ``"resnet50"``.
    image_size : int
        Input side S.
    weights : {"none", "imagenet"} or path
        ``"imagenet"`` loads torchvision's default ImageNet weights from the
        local cache only (see `imagenet_weights_path`); a path loads a state
        dict (``.safetensors`` or a weights-only ``.pth``) in torchvision's
        key layout. Nothing is ever downloaded.
    """

    def __init__(self, arch: str, image_size: int = 224, weights: str | None = "none") -> None:
        super().__init__(image_size)
        import torchvision

        if arch not in _torchvision_models():
            raise ConfigError(f"torchvision has no classification model named {arch!r}")
        extra: dict[str, Any] = {}
        if arch in ("inception_v3", "googlenet"):
            extra = {"aux_logits": False, "init_weights": False}
        net = torchvision.models.get_model(arch, weights=None, **extra)
        self.weights_source = _load_backbone_weights(net, arch, weights)
        name, linear = _last_linear(net)
        _set_submodule(net, name, nn.Identity())
        self.arch = arch
        self.stem = GrayToImageNet()
        self.net = net
        self.num_features = int(linear.in_features)
        self.head = nn.Linear(self.num_features, 1)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        out = self.net(self.stem(images))
        if not isinstance(out, torch.Tensor):  # torchvision's named-tuple outputs
            out = out[0]
        return out.flatten(1)


def _load_backbone_weights(net: nn.Module, arch: str, weights: str | None) -> str:
    """Load ``weights`` into a fresh torchvision ``net``; return a description of the source."""
    if weights is None or str(weights).lower() == "none":
        return "none"
    if str(weights).lower() == "imagenet":
        path = imagenet_weights_path(arch)
        if not path.is_file():
            raise ConfigError(
                f"ImageNet weights for {arch} are not in the local torch cache: expected "
                f"{path}. microdepth never downloads; copy that file there (torchvision's "
                f"file {path.name}, or set TORCH_HOME to a folder holding "
                f"hub/checkpoints/{path.name}), pass --weights /path/to/{path.name}, "
                "or train with --weights none"
            )
    else:
        path = Path(weights)
    state = _read_state_dict(path)
    own = net.state_dict()
    # The classifier (ImageNet's 1000 classes) is about to be dropped: skip it
    # when its shape does not fit rather than failing on it.
    usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    missing = [k for k in own if k not in usable]
    head_name, _ = _last_linear(net)
    missing_body = [k for k in missing if not k.startswith(head_name + ".")]
    if missing_body:
        raise InputError(
            f"{path}: does not fit torchvision {arch}: {len(missing_body)} tensor(s) missing or "
            f"of another shape, e.g. {missing_body[:3]}"
        )
    net.load_state_dict(usable, strict=False)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    return f"{path} (sha256 {digest})"


class PhysicsFusionRegressor(DepthRegressor):
    """The paper's model: physics features concatenated before the final linear layer.

    ``forward_features(images) = cat(backbone.forward_features(images),
    physics(images))``, width ``backbone.num_features + physics.num_features``
    (2048 + 312 for ``physics-resnet50`` on the adaptive grid); the head is a
    new ``nn.Linear`` over that concatenation. The backbone's own head is
    dropped.

    Parameters
    ----------
    backbone : DepthRegressor
        Any model of this module except another fusion model.
    grid : str
        ``"adaptive"`` or ``"uniform:N"``, passed to `PhysicsBranch`.
    """

    def __init__(self, backbone: DepthRegressor, grid: str = "adaptive") -> None:
        super().__init__(backbone.image_size)
        from microdepth.physics import PhysicsBranch

        backbone.head = nn.Identity()  # unused: the fused head replaces it
        self.backbone = backbone
        self.physics = PhysicsBranch(grid=grid)
        self.grid = grid
        self.num_features = backbone.num_features + int(self.physics.num_features)
        self.head = nn.Linear(self.num_features, 1)

    uses_boxes = True

    def forward_features(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> torch.Tensor:
        # The physics branch first: one thread, like the localisation before
        # it, so that work beside them (`microdepth.predict`'s frame check on
        # a second thread) is done before the backbone takes every core.
        # Focus measures reach ~1e6 (Tenengrad in 8-bit units): keep them out of fp16.
        with torch.autocast(device_type=images.device.type, enabled=False):
            phys = self.physics(images.float(), boxes)
        deep = self.backbone.forward_features(images)
        return torch.cat([deep, phys.to(deep.dtype)], dim=1)


class PhysicsOnlyRegressor(DepthRegressor):
    """Physics features alone through a small MLP (``312 -> 256 -> 64 -> 1`` by default)."""

    def __init__(
        self, image_size: int = 224, grid: str = "adaptive", hidden: tuple[int, ...] = (256, 64)
    ) -> None:
        super().__init__(image_size)
        from microdepth.physics import PhysicsBranch

        self.physics = PhysicsBranch(grid=grid)
        self.grid = grid
        layers: list[nn.Module] = []
        width = int(self.physics.num_features)
        for h in hidden:
            layers += [nn.Linear(width, int(h)), nn.ReLU(inplace=True)]
            width = int(h)
        self.mlp = nn.Sequential(*layers)
        self.num_features = width
        self.head = nn.Linear(width, 1)

    uses_boxes = True

    def forward_features(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> torch.Tensor:
        with torch.autocast(device_type=images.device.type, enabled=False):
            phys = self.physics(images.float(), boxes)
        out: torch.Tensor = self.mlp(phys)
        return out


class DeepEnsemble(DepthRegressor):
    """K independently trained models of one architecture, read as one estimator.

    `forward` returns the mean of the members' depths; `predict_with_sigma`
    also returns ``sigma = sqrt(mean_k var_k + mean_k (mu_k - mu)^2)``: the
    members' own variances (0 for point heads) plus the spread of their
    depths (population variance over the K members). For physics members the
    robot is located once and the boxes are shared.

    Parameters
    ----------
    members : sequence of DepthRegressor
        At least two, all built with the same `create_model` name and kwargs.
    """

    def __init__(self, members: Sequence[DepthRegressor]) -> None:
        members = list(members)
        if len(members) < 2:
            raise ConfigError(f"an ensemble needs at least 2 members, got {len(members)}")
        first = members[0]
        for k, m in enumerate(members[1:], start=1):
            if (m.model_name, m.model_kwargs) != (first.model_name, first.model_kwargs):
                raise ConfigError(
                    f"ensemble member {k} is {m.model_name} {m.model_kwargs}, member 0 is "
                    f"{first.model_name} {first.model_kwargs}; members must share one architecture"
                )
        super().__init__(first.image_size)
        self.members = nn.ModuleList(members)
        self.num_features = first.num_features
        self.head = nn.Identity()
        self.head_type = first.head_type
        self.uses_boxes = first.uses_boxes
        self.model_name = first.model_name
        self.model_kwargs = dict(first.model_kwargs)

    @property
    def size(self) -> int:
        """Number of members K."""
        return len(self.members)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        raise ConfigError("an ensemble has no single feature vector; use its members")

    def _boxes(self, images: torch.Tensor, boxes: torch.Tensor | None) -> torch.Tensor | None:
        if boxes is not None or not self.uses_boxes:
            return boxes
        from microdepth.physics import locate_robots

        located, _ = locate_robots(images[:, 0])
        return located.to(images.device)

    def member_outputs(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's depth and variance, ``(K, B)`` each (variance 0 for point heads)."""
        self.check_input(images)
        boxes = self._boxes(images, boxes)
        means, variances = [], []
        for m in self.members:
            member: DepthRegressor = m  # type: ignore[assignment]
            mean, sigma = member.predict_with_sigma(images, boxes)
            means.append(mean)
            variances.append(torch.nan_to_num(sigma * sigma, nan=0.0))
        return torch.stack(means), torch.stack(variances)

    def forward(
        self,
        images: torch.Tensor,
        boxes: torch.Tensor | None = None,
        *,
        return_log_var: bool = False,
    ) -> Any:
        if return_log_var:
            mean, sigma = self.predict_with_sigma(images, boxes)
            return mean, 2.0 * torch.log(sigma)
        self.check_input(images)
        boxes = self._boxes(images, boxes)
        return torch.stack([m(images, boxes) for m in self.members]).mean(0)

    def predict_with_sigma(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        means, variances = self.member_outputs(images, boxes)
        mean = means.mean(0)
        var = variances.mean(0) + ((means - mean) ** 2).mean(0)
        return mean, torch.sqrt(var)


# ----------------------------------------------------------------------------
# registry
# ----------------------------------------------------------------------------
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
        (``"adaptive"`` or ``"uniform:N"``) for physics models; ``head``
        (``"point"``, the default, or ``"gaussian"``; see `HEADS`) for all.

    Returns
    -------
    DepthRegressor
        Maps ``(B, 1, S, S)`` frames in [0, 1] to ``(B,)`` depths in um.

    Examples
    --------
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
        backbone = create_model(canonical[len("physics-") :], **kwargs)
        if isinstance(backbone, PhysicsFusionRegressor | PhysicsOnlyRegressor):
            raise ConfigError(f"{name!r}: the backbone of a physics model cannot be physics")
        model = PhysicsFusionRegressor(backbone, grid=grid)
        kwargs["grid"] = grid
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


@register_model("resnet18")
def _resnet18(image_size: int = 224, weights: str | None = "none") -> DepthRegressor:
    return TorchvisionRegressor("resnet18", image_size=image_size, weights=weights)


@register_model("resnet50")
def _resnet50(image_size: int = 224, weights: str | None = "none") -> DepthRegressor:
    return TorchvisionRegressor("resnet50", image_size=image_size, weights=weights)


def _physics_builder(backbone: str) -> ModelBuilder:
    def build(grid: str = "adaptive", **kwargs: Any) -> DepthRegressor:
        return PhysicsFusionRegressor(_REGISTRY[backbone](**kwargs), grid=grid)

    build.__doc__ = f"{backbone} fused with the physics branch."
    return build


for _backbone in ("cnn", "resnet18", "resnet50"):
    register_model(f"physics-{_backbone}")(_physics_builder(_backbone))


@register_model("physics-only")
def _physics_only(
    image_size: int = 224, grid: str = "adaptive", weights: str | None = "none"
) -> DepthRegressor:
    if weights is not None and str(weights).lower() != "none":
        raise ConfigError("physics-only has no pretrained weights; use --weights none")
    return PhysicsOnlyRegressor(image_size=image_size, grid=grid)


# ----------------------------------------------------------------------------
# inference
# ----------------------------------------------------------------------------
def _fold_batch_norms(net: nn.Module) -> nn.Module:
    """``net`` with each batch norm that follows a convolution folded into it.

    torch.fx traces the network and `torch.fx.experimental.optimization.fuse`
    rewrites every convolution whose only use is a batch norm as one
    convolution with the norm's scale and shift in its weights. A network
    torch.fx cannot trace is returned as it is.
    """
    from torch.fx.experimental.optimization import fuse

    try:
        folded: nn.Module = fuse(net)
    except Exception:  # not traceable (data-dependent control flow): keep its norms
        return net
    return folded


class _ChannelsLastPool(nn.Module):
    """A max pool taken over channels-last memory, returned in the input's layout.

    PyTorch's CPU max pool over one contiguous activation is several times
    slower than over the same activation stored channels-last (a ResNet18's
    stem pool on one 224 px frame: about 3 ms against 0.3 ms, 1 ms with the
    two copies, on a 2-core Xeon). The maximum is the same either way, so the
    result is exact. Other devices, and inputs already channels-last, go
    straight to the pool.
    """

    def __init__(self, pool: nn.MaxPool2d) -> None:
        super().__init__()
        self.pool = pool

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            x.dim() != 4
            or x.device.type != "cpu"
            or x.is_contiguous(memory_format=torch.channels_last)
        ):
            out: torch.Tensor = self.pool(x)
            return out
        return self.pool(x.contiguous(memory_format=torch.channels_last)).contiguous()


def _pool_channels_last(net: nn.Module) -> None:
    """Put each max pool in ``net`` (that returns no indices) in a `_ChannelsLastPool`."""
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            if type(child) is nn.MaxPool2d and not child.return_indices:
                setattr(parent, name, _ChannelsLastPool(child))


def _conv_part(model: nn.Module) -> DepthRegressor | None:
    """The first convolutional backbone inside a model (a member's, for an ensemble)."""
    for module in model.modules():
        if isinstance(module, TorchvisionRegressor | OTMRCNN):
            return module
    return None


def _set_layout(model: nn.Module, layout: str) -> None:
    fmt = torch.channels_last if layout == "channels_last" else torch.contiguous_format
    model.to(memory_format=fmt)  # 4-D tensors only: the convolution weights


def _faster_layout(model: nn.Module, rounds: int = 5) -> str:
    """The layout in which the model's backbone runs one frame faster, timed here.

    oneDNN's channels-last convolutions are faster on large frames and can be
    slower on small ones, depending on the processor, so the choice is
    measured: the backbone itself in the contiguous layout and one copy of
    it in channels-last, two calls each to warm up, then ``rounds`` calls
    each, alternating, and the lower median wins. Each keeps its weights
    through the timing, as the model will in use; the model's backbone is
    left contiguous.
    """
    import statistics
    import time

    deep = _conv_part(model)
    if deep is None:
        return "contiguous"
    param = next(deep.parameters())
    x = torch.zeros(1, 1, deep.image_size, deep.image_size, device=param.device)
    _set_layout(deep, "contiguous")
    last = copy.deepcopy(deep)
    _set_layout(last, "channels_last")
    copies: dict[str, DepthRegressor] = {"contiguous": deep, "channels_last": last}
    times: dict[str, list[float]] = {layout: [] for layout in copies}
    cuda = x.device.type == "cuda"
    with torch.inference_mode():
        for k in range(rounds + 2):
            for layout, net in copies.items():
                t0 = time.perf_counter()
                net.forward_features(x)
                if cuda:
                    torch.cuda.synchronize(x.device)
                if k >= 2:  # the first two rounds warm up
                    times[layout].append(time.perf_counter() - t0)
    return min(times, key=lambda layout: statistics.median(times[layout]))


def inference_network(net: nn.Module, layout: str = "contiguous") -> nn.Module:
    """A copy of any network with `inference_form`'s changes, in a given layout.

    Batch norms folded into the convolutions before them (`_fold_batch_norms`),
    max pools over channels-last memory on CPU (`_ChannelsLastPool`), weights
    in ``layout`` (``"contiguous"`` or ``"channels_last"``); eval mode, no
    gradients. For a network outside this module, such as torchvision's own
    ``resnet18()``, so that its time can be compared with a model's
    inference form on equal terms (``benchmarks/bench_latency.py``).
    """
    if layout not in LAYOUTS[1:]:
        raise ConfigError(f"layout must be one of {', '.join(LAYOUTS[1:])}, got {layout!r}")
    form = _fold_batch_norms(copy.deepcopy(net).eval().requires_grad_(False))
    _pool_channels_last(form)
    _set_layout(form, layout)
    return form


def inference_form(model: DepthRegressor, layout: str = "contiguous") -> DepthRegressor:
    """A copy of ``model`` for prediction only: the same function, computed faster.

    Every batch norm that follows a convolution in a torchvision backbone is
    folded into that convolution (`_fold_batch_norms`), which saves a pass
    over each activation; max pools on CPU read channels-last memory
    (`_ChannelsLastPool`); and the convolution weights are stored in
    ``layout`` (one of `LAYOUTS`; ``"auto"`` times both on this machine,
    `_faster_layout`). The outputs equal the model's to float32 rounding
    (about 1e-6 relative). The copy is in eval mode, without gradients, and
    is not meant for training: its batch norms are gone. The model itself is
    left as it is.

    The chosen layout is the copy's ``inference_layout`` attribute.
    """
    if layout not in LAYOUTS:
        raise ConfigError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    form = copy.deepcopy(model).eval().requires_grad_(False)
    for module in list(form.modules()):
        if isinstance(module, TorchvisionRegressor):
            module.net = _fold_batch_norms(module.net)
    _pool_channels_last(form)
    if layout == "auto":
        layout = _faster_layout(form)
    _set_layout(form, layout)
    form.inference_layout = layout
    return form
