"""The base of every depth regressor: the input convention, the head, the forward seam."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from microdepth._errors import ConfigError, InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Output heads: ``point`` (depth, MSE) and ``gaussian`` (depth and log-variance, Gaussian NLL).
HEADS = ("point", "gaussian")
#: Log-variance range of a Gaussian head, um^2: sigma from about 2.5e-3 um to 400 um.
LOG_VAR_RANGE = (-12.0, 12.0)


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
