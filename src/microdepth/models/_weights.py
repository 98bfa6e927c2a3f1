"""Backbone weights: torchvision's local ImageNet cache and state-dict files, never pickle code."""

from __future__ import annotations

import hashlib
import pickle
import re
from pathlib import Path

import torch
import torchvision
from safetensors.torch import load_file
from torch import nn

from microdepth._errors import ConfigError, InputError


def _torchvision_models() -> set[str]:
    return set(torchvision.models.list_models(module=torchvision.models))


def imagenet_weights_path(arch: str) -> Path:
    """Where torchvision's cache keeps the default ImageNet weights of ``arch``.

    ``$TORCH_HOME/hub/checkpoints/<file>`` (``~/.cache/torch/hub/checkpoints``
    when ``TORCH_HOME`` is unset), the file name taken from the weights URL.
    """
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
        try:
            return load_file(str(path))
        except Exception as exc:
            raise InputError(f"{path}: not a readable safetensors file ({exc})") from None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message is several lines of advice to unpickle it anyway
        found = re.search(r"GLOBAL (\S+)", str(exc))
        what = f" (such as {found.group(1)})" if found else ""
        raise InputError(
            f"{path}: holds pickled Python objects{what}, not a state dict of tensors; "
            "microdepth does not unpickle code: save model.state_dict() with safetensors "
            "or torch.save"
        ) from None
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise InputError(
            f"{path}: cannot read as a weights-only state dict ({type(exc).__name__}: {first})"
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
