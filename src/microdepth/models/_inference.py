"""The inference form of a model: batch norms folded, pools over channels-last memory, the
faster memory layout, timed."""

from __future__ import annotations

import copy
import statistics
import time

import torch
from torch import nn
from torch.fx.experimental.optimization import fuse

from microdepth._errors import ConfigError
from microdepth.models._backbones import OTMRCNN, TorchvisionRegressor
from microdepth.models._base import DepthRegressor

#: Memory layouts of the convolution weights in `inference_form`; "auto" times both.
LAYOUTS = ("auto", "contiguous", "channels_last")


def _fold_batch_norms(net: nn.Module) -> nn.Module:
    """``net`` with each batch norm that follows a convolution folded into it.

    torch.fx traces the network and `torch.fx.experimental.optimization.fuse`
    rewrites every convolution whose only use is a batch norm as one
    convolution with the norm's scale and shift in its weights. A network
    torch.fx cannot trace is returned as it is.
    """
    try:
        folded: nn.Module = fuse(net)
    except Exception:  # not traceable (data-dependent control flow): keep its norms
        return net
    return folded


class _ChannelsLastPool(nn.Module):
    """A max pool taken over channels-last memory, returned in the input's layout.

    PyTorch's CPU max pool over one contiguous activation is several times
    slower than over the same activation stored channels-last, even with the
    two layout copies counted (`benchmarks/bench_latency.py` times the
    inference form). The maximum is the same either way, so the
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
