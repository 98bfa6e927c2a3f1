"""The cost columns of Table I: parameters, GFLOPs and throughput of each method.

`model_costs` measures each method once with `microdepth.cost.measure_cost`
on real frames of robot 1 (the physics branch localises the robot in every
frame, and on noise it finds thousands of contours) and keeps the results in
``<out>/cost.json``, keyed by method, input side, batch, repeats and device,
so a rerun does not time again. ``cost.csv`` has the `ModelCost` fields.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from microdepth.cost import count_macs, count_parameters, measure_cost
from microdepth.experiments.config import PAPER_SIZE, ReproduceConfig
from microdepth.experiments.datasets import prepared_frames
from microdepth.experiments.summary import write_records
from microdepth.io import atomic_write_text, read_dataset
from microdepth.models import create_model
from microdepth.report.records import ModelCost

__all__ = ["model_costs", "timing_frames", "write_costs"]


def timing_frames(data: Path, *, count: int, image_size: int) -> torch.Tensor:
    """``count`` preprocessed frames of a dataset, (count, 1, S, S) float32, for timing.

    The dataset's frames in order, repeated when it has fewer than ``count``.
    """
    index = read_dataset(data)
    return prepared_frames(index, image_size, np.arange(count) % len(index))


def _device(requested: str) -> str:
    if requested != "auto":
        return requested
    return "cuda" if torch.cuda.is_available() else "cpu"


def _measure(
    method: str, frames: torch.Tensor, *, image_size: int, device: str, repeats: int
) -> ModelCost:
    """Build ``method`` (seed 0) and measure it at ``image_size`` and at 224 px."""
    kwargs: dict[str, object] = {"image_size": image_size}
    if method.startswith("physics"):
        kwargs["grid"] = "adaptive"
    torch.manual_seed(0)
    model = create_model(method, **kwargs)
    timed = measure_cost(
        model,
        image_size=image_size,
        batch_size=len(frames),
        device=device,
        warmup=1,
        repeats=repeats,
        latency_repeats=max(3, repeats),
        frames=frames,
    )
    big = create_model(method, **{**kwargs, "image_size": PAPER_SIZE})
    return ModelCost(
        method=method,
        params=int(timed["params"]),
        gflops=float(timed["gflops"]),
        params_224=count_parameters(big),
        gflops_224=count_macs(big, PAPER_SIZE) / 1e9,
        throughput_fps=float(timed["throughput_fps"]),
        latency_ms=float(timed["latency_ms"]),
        batch_size=len(frames),
        image_size=image_size,
        device=device,
        device_name=str(timed["device_name"]),
        threads=int(timed["threads"]),
        load_average=os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"),
    )


def model_costs(
    cfg: ReproduceConfig, methods: Sequence[str], out: Path, data: Path
) -> dict[str, ModelCost]:
    """Method -> its cost at the recipe's input side, measured once and cached in ``cost.json``.

    Throughput is timed on ``cfg.cost.batch_size`` frames of ``data`` (robot 1),
    ``cfg.cost.repeats`` timed batches after one untimed one, with the torch
    threads of this process, on the recipe's device.
    """
    cache_path = out / "cost.json"
    cache: dict[str, dict[str, Any]] = {}
    if cache_path.is_file():
        cache = json.loads(cache_path.read_text())
    size, device = cfg.recipe.input_size, _device(cfg.recipe.device)
    key_extra = f"{size}px-b{cfg.cost.batch_size}-r{cfg.cost.repeats}-{device}-frames"
    frames: torch.Tensor | None = None
    for method in methods:
        key = f"{method}@{key_extra}"
        if key in cache:
            continue
        if frames is None:
            frames = timing_frames(data, count=cfg.cost.batch_size, image_size=size)
        cost = _measure(method, frames, image_size=size, device=device, repeats=cfg.cost.repeats)
        cache[key] = {k: v for k, v in dataclasses.asdict(cost).items() if k != "method"}
        atomic_write_text(cache_path, json.dumps(cache, indent=2) + "\n")
    return {m: ModelCost(method=m, **cache[f"{m}@{key_extra}"]) for m in methods}


def write_costs(path: Path, costs: Sequence[ModelCost]) -> Path:
    """``cost.csv``: one row per method, the `ModelCost` fields."""
    return write_records(path, costs, ModelCost)
