"""Cost of a model and the machine it runs on: parameters, MACs, timing, versions.

`count_parameters` and `count_macs` give the paper's Table I figures (thop's
multiply-accumulates per frame, reported as "GFLOPs"); `model_table` lists
them for every registered model. `measure_cost` times throughput at a batch
and single-frame latency, with warm-up and synchronised clocks, the physics
branch (robot localisation and focus measures) included, as it is part of
the model's forward pass. `cpu_name` and `versions` describe the machine and
the libraries beside every timing or training record.
"""

from __future__ import annotations

import copy
import platform
import statistics
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import thop
import torch
import torchvision
from torch import nn

from microdepth import __version__
from microdepth._errors import ConfigError, InputError
from microdepth.models import (
    OTMRCNN,
    DepthRegressor,
    PhysicsFusionRegressor,
    PhysicsOnlyRegressor,
    TorchvisionRegressor,
    create_model,
    list_models,
)

__all__ = [
    "count_macs",
    "count_parameters",
    "cpu_name",
    "measure_cost",
    "model_table",
    "versions",
]


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (learned tensors' elements); buffers are not counted."""
    return sum(p.numel() for p in model.parameters())


def count_macs(model: DepthRegressor, image_size: int | None = None) -> int:
    """Multiply-accumulates of one forward pass of one frame, as ``thop.profile`` counts them.

    This is the convention of the paper's Table I ("GFLOPs" there are thop's
    MACs / 1e9): convolutions, linear and normalisation layers count, ReLU,
    pooling and plain tensor arithmetic (the ImageNet normalisation, the
    physics branch's focus maps) do not.
    """
    size = image_size or model.image_size
    clone = copy.deepcopy(model).cpu().float().eval()
    x = torch.rand(1, 1, size, size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # thop's own deprecation noise
        macs, _ = thop.profile(clone, inputs=(x,), verbose=False)
    return int(macs)


def model_table(image_size: int = 224, grid: str = "adaptive") -> list[dict[str, Any]]:
    """Parameters and MACs of every registered model, with what the physics fusion adds.

    Returns
    -------
    list of dict
        One per `list_models` name: ``name``, ``params`` (int), ``params_m``,
        ``macs``, ``gflops`` (thop MACs / 1e9), ``notes``; or ``name`` and
        ``error`` when the model cannot be built here.
    """
    rows: list[dict[str, Any]] = []
    base: dict[str, tuple[int, int]] = {}
    # backbones before the physics models built on them, so the latter can report the difference
    for name in sorted(list_models(), key=lambda n: (n.startswith("physics-"), n)):
        kwargs: dict[str, Any] = {"image_size": image_size}
        if name.startswith("physics-"):
            kwargs["grid"] = grid
        try:
            model = create_model(name, **kwargs)
        except (ImportError, ConfigError) as exc:
            rows.append({"name": name, "error": str(exc)})
            continue
        params, macs = count_parameters(model), count_macs(model)
        base[name] = (params, macs)
        notes = ""
        if isinstance(model, PhysicsFusionRegressor):
            n_phys = model.num_features - model.backbone.num_features
            backbone = name[len("physics-") :]
            if backbone in base:
                d_params = params - base[backbone][0]
                d_macs = macs - base[backbone][1]
                notes = (
                    f"{backbone} + {n_phys} physics features ({grid}): "
                    f"+{d_params} params, +{d_macs} MACs"
                )
        elif isinstance(model, PhysicsOnlyRegressor):
            notes = f"{model.physics.num_features} physics features ({grid}) -> MLP"
        elif isinstance(model, OTMRCNN):
            notes = "OTMR baseline CNN"
        elif isinstance(model, TorchvisionRegressor):
            notes = f"torchvision {model.arch}, {model.num_features} pooled features"
        rows.append(
            {
                "name": name,
                "params": params,
                "params_m": params / 1e6,
                "macs": macs,
                "gflops": macs / 1e9,
                "notes": notes,
            }
        )
    return rows


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure_cost(
    model: torch.nn.Module,
    *,
    image_size: int | None = None,
    batch_size: int = 128,
    device: str | torch.device = "cpu",
    warmup: int = 2,
    repeats: int = 5,
    latency_repeats: int = 20,
    frames: torch.Tensor | None = None,
) -> dict[str, Any]:
    """Size and speed of a model: params, GFLOPs, throughput and single-frame latency.

    Timing is FP32 in eval mode under ``torch.inference_mode``, after
    ``warmup`` untimed passes, with the device synchronised before each clock
    read; the median over ``repeats`` batches (and ``latency_repeats`` single
    frames) is reported. ``frames`` ((N, 1, S, S) in [0, 1], repeated to fill
    a batch) are the images timed; without them, random frames in [0, 1],
    on which the physics branch's localisation sees only noise (the cost of
    its contour and component passes differs from a frame with a robot).

    Returns
    -------
    dict
        ``params``, ``params_m``, ``gflops``, ``throughput_fps``,
        ``latency_ms``, ``batch_size``, ``image_size``, ``device``,
        ``device_name``, ``threads``, ``dtype``.
    """
    dev = torch.device(device)
    size = int(image_size) if image_size else int(getattr(model, "image_size", 224))
    params = count_parameters(model)
    macs = count_macs(model, size)  # type: ignore[arg-type]
    model = model.to(dev).float().eval()
    if frames is not None:
        if frames.ndim != 4 or tuple(frames.shape[1:]) != (1, size, size) or len(frames) == 0:
            raise InputError(
                f"frames: expected (N, 1, {size}, {size}) images, got {tuple(frames.shape)}"
            )
        reps = -(-batch_size // len(frames))
        batch = frames.float().repeat(reps, 1, 1, 1)[:batch_size].contiguous().to(dev)
    else:
        g = torch.Generator().manual_seed(0)
        batch = torch.rand(batch_size, 1, size, size, generator=g).to(dev)
    single = batch[:1].clone()
    times: list[float] = []
    lat: list[float] = []
    with torch.inference_mode():
        for _ in range(warmup):
            model(batch)
            model(single)
        _sync(dev)
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(batch)
            _sync(dev)
            times.append(time.perf_counter() - t0)
        for _ in range(latency_repeats):
            t0 = time.perf_counter()
            model(single)
            _sync(dev)
            lat.append(time.perf_counter() - t0)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_name()
    return {
        "params": params,
        "params_m": params / 1e6,
        "gflops": macs / 1e9,
        "throughput_fps": batch_size / statistics.median(times),
        "latency_ms": 1e3 * statistics.median(lat),
        "batch_size": batch_size,
        "image_size": size,
        "device": str(dev),
        "device_name": name,
        "threads": torch.get_num_threads(),
        "dtype": "float32",
        "repeats": repeats,
        "warmup": warmup,
    }


def cpu_name() -> str:
    """The processor's model name (``/proc/cpuinfo``), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def versions() -> dict[str, str]:
    out = {
        "microdepth": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "numpy": np.__version__,
    }
    if torch.cuda.is_available():
        out["cuda"] = str(torch.version.cuda)
    return out
