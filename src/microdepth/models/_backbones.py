"""The CNN backbones: the OTMR baseline CNN and any torchvision classifier as a regressor."""

from __future__ import annotations

from typing import Any

import torch
import torchvision
from torch import nn
from torchvision.models.resnet import BasicBlock

from microdepth._errors import ConfigError
from microdepth.models._base import DepthRegressor, GrayToImageNet
from microdepth.models._weights import (
    _last_linear,
    _load_backbone_weights,
    _set_submodule,
    _torchvision_models,
)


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


class SmallResNet(DepthRegressor):
    """A narrow ResNet of torchvision ``BasicBlock`` s: one block per stage.

    ResNet-18's stem (7x7 stride-2 convolution, batch norm, ReLU, 3x3
    stride-2 max-pooling) with ``widths[0]`` channels, then one
    ``BasicBlock`` per width (stride 2 from the second on, a 1x1 projection
    where the shape changes), global average pooling. With the default
    widths 32-64-128-256: 1.22 M parameters, ``num_features`` 256.

    Parameters
    ----------
    image_size : int
    widths : tuple of int
        Channels of the stages.
    """

    def __init__(self, image_size: int = 96, widths: tuple[int, ...] = (32, 64, 128, 256)) -> None:
        super().__init__(image_size)
        w0 = int(widths[0])
        self.stem = GrayToImageNet()
        layers: list[nn.Module] = [
            nn.Conv2d(3, w0, 7, 2, 3, bias=False),
            nn.BatchNorm2d(w0),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        ]
        cin = w0
        for i, w in enumerate(int(v) for v in widths):
            stride = 1 if i == 0 else 2
            down = None
            if stride != 1 or cin != w:
                down = nn.Sequential(nn.Conv2d(cin, w, 1, stride, bias=False), nn.BatchNorm2d(w))
            layers.append(BasicBlock(cin, w, stride, down))
            cin = w
        self.body = nn.Sequential(*layers)
        self.num_features = cin
        self.head = nn.Linear(cin, 1)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.body(self.stem(images)).mean((2, 3))
        return out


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
