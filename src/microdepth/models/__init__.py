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
resize of `microdepth.physics.preprocess`. The OTMR CNN goes through the same step so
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

from microdepth.models._backbones import OTMRCNN, SmallResNet, TorchvisionRegressor
from microdepth.models._base import (
    HEADS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    LOG_VAR_RANGE,
    DepthRegressor,
    GrayToImageNet,
)
from microdepth.models._fusion import (
    FUSIONS,
    DeepEnsemble,
    PhysicsFusionRegressor,
    PhysicsOnlyRegressor,
)
from microdepth.models._inference import LAYOUTS, inference_form, inference_network
from microdepth.models._registry import (
    ModelBuilder,
    build_model,
    create_model,
    list_models,
    model_spec,
    register_model,
    resolve_model_name,
)
from microdepth.models._weights import imagenet_weights_path

__all__ = [
    "FUSIONS",
    "HEADS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "LAYOUTS",
    "LOG_VAR_RANGE",
    "OTMRCNN",
    "DeepEnsemble",
    "DepthRegressor",
    "GrayToImageNet",
    "ModelBuilder",
    "PhysicsFusionRegressor",
    "PhysicsOnlyRegressor",
    "SmallResNet",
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
