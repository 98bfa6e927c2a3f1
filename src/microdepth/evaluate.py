"""Evaluation: accuracy of a checkpoint on a dataset, and its computational cost.

`evaluate` runs a checkpoint over its run's test split or over a whole
dataset and reports the accuracy and uncertainty metrics of
`microdepth.metrics` (overall and per depth band), predicted-vs-true and
residual-vs-depth plots, and optionally the model's cost
(`microdepth.cost.measure_cost`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.figure import Figure

from microdepth import _checkpoint as ckpt
from microdepth import _json
from microdepth._errors import ConfigError, InputError
from microdepth.calibration import calibrated_sigma
from microdepth.cost import measure_cost
from microdepth.data import frame_dataset
from microdepth.inference import predict_distribution
from microdepth.io import atomic_write_text, read_dataset
from microdepth.metrics import depth_bands, regression_metrics, uncertainty_metrics

__all__ = ["EvalResult", "evaluate", "plot_predictions"]


def plot_predictions(
    predicted: np.ndarray, true: np.ndarray, out_dir: str | os.PathLike[str], *, title: str = ""
) -> list[Path]:
    """Write ``pred_vs_true.png`` and ``residual_vs_depth.png`` into ``out_dir``.

    Parameters
    ----------
    predicted, true : (N,) array-like
        Depths in um.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = np.asarray(predicted, np.float64)
    t = np.asarray(true, np.float64)
    lo, hi = float(min(p.min(), t.min())), float(max(p.max(), t.max()))
    paths = [out / "pred_vs_true.png", out / "residual_vs_depth.png"]

    fig = Figure(figsize=(4.5, 4.5), dpi=120)
    ax = fig.subplots()
    ax.plot([lo, hi], [lo, hi], color="0.6", lw=1, label="ideal")
    ax.scatter(t, p, s=6, alpha=0.6)
    ax.set_xlabel("true depth (um)")
    ax.set_ylabel("predicted depth (um)")
    ax.set_title(title or "predicted vs true")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(paths[0])

    fig = Figure(figsize=(6, 3.5), dpi=120)
    ax = fig.subplots()
    ax.axhline(0.0, color="0.6", lw=1)
    ax.scatter(t, p - t, s=6, alpha=0.6)
    ax.set_xlabel("true depth (um)")
    ax.set_ylabel("residual, predicted - true (um)")
    ax.set_title(title or "residual vs depth")
    fig.tight_layout()
    fig.savefig(paths[1])
    return paths


@dataclass
class EvalResult:
    """What `evaluate` measured."""

    metrics: dict[str, Any]
    bands: list[dict[str, Any]]
    predicted: np.ndarray
    true: np.ndarray
    source: str
    checkpoint: str
    model: str
    plots: list[Path] = field(default_factory=list)
    cost: dict[str, Any] | None = None
    sigma: np.ndarray | None = None
    uncertainty: dict[str, Any] = field(default_factory=dict)
    sigma_source: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (metrics at top level, as ``--json`` prints)."""
        return {
            **self.metrics,
            **self.uncertainty,
            "sigma_source": self.sigma_source,
            "checkpoint": self.checkpoint,
            "model": self.model,
            "source": self.source,
            "bands": self.bands,
            "plots": [str(p) for p in self.plots],
            "cost": self.cost,
        }


def evaluate(
    checkpoint: str | os.PathLike[str],
    data: str | os.PathLike[str] | None = None,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    batch_size: int = 64,
    device: str = "auto",
    n_bands: int = 5,
    plots: bool = True,
    cost: bool = False,
    cost_batch_size: int = 128,
    progress: bool = False,
    z_step_um: float | None = None,
) -> EvalResult:
    """Evaluate a checkpoint on its run's test split, or on every frame of ``data``.

    Parameters
    ----------
    checkpoint : path
        A run folder or a ``.safetensors`` checkpoint.
    data : path, optional
        A dataset (`microdepth.io.read_dataset`); all of it is used. Without
        it, the test split recorded in the checkpoint, on the dataset it names.
    out_dir : path, optional
        Where plots and ``evaluation.json`` go; default ``<run>/eval``.
    cost : bool
        Also measure params, GFLOPs, throughput (batch ``cost_batch_size``)
        and latency on ``device``.
    z_step_um : float, optional
        z step of a TIFF z-stack ``data`` whose metadata gives none (the
        run's own dataset is read with the step it was trained with).

    Returns
    -------
    EvalResult
    """
    path = ckpt.resolve_checkpoint(checkpoint)
    model, meta = ckpt.load_model(path)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if data is not None:
        index = read_dataset(data, z_step_um=z_step_um)
        indices: Any = np.arange(len(index))
        source = f"{data} (all {len(index)} frames)"
    else:
        if meta.data is None or meta.split is None:
            raise ConfigError(
                f"{path}: the checkpoint records no dataset and split; pass --data DIR"
            )
        if not Path(meta.data).exists():
            raise InputError(
                f"{path}: the run's stored dataset path {meta.data} does not exist (moved or "
                "deleted?); pass the dataset with --data DIR (data=... in Python)"
            )
        index = read_dataset(meta.data, z_step_um=meta.z_step_um)
        if meta.split.n != len(index):
            raise InputError(
                f"{path}: the run's split is for {meta.split.n} frames; {meta.data} now holds "
                f"{len(index)}; pass --data DIR"
            )
        indices = meta.split.test
        source = f"{meta.data} (test split, {len(indices)} frames)"
        if len(indices) == 0:
            raise InputError(f"{path}: the run's test split is empty; pass --data DIR")
    dataset = frame_dataset(index, indices, meta)
    model.to(dev)
    pred, raw_sigma, true = predict_distribution(
        model, dataset, batch_size=batch_size, device=dev, progress=progress, desc="evaluate"
    )
    sigma = calibrated_sigma(raw_sigma, meta.uncertainty)
    metrics = regression_metrics(pred, true)
    uncertainty = uncertainty_metrics(pred, sigma, true)
    bands = depth_bands(pred, true, n_bands)
    out = Path(out_dir) if out_dir is not None else path.parent / "eval"
    plot_paths = plot_predictions(pred, true, out, title=meta.model.name) if plots else []
    cost_info = None
    if cost:
        timed = torch.stack([dataset[k][0] for k in range(min(len(dataset), cost_batch_size))])
        cost_info = measure_cost(model, batch_size=cost_batch_size, device=dev, frames=timed)
    result = EvalResult(
        metrics=metrics,
        bands=bands,
        predicted=pred,
        true=true,
        source=source,
        checkpoint=str(path),
        model=meta.model.name,
        plots=plot_paths,
        cost=cost_info,
        sigma=sigma,
        uncertainty=uncertainty,
        sigma_source=_sigma_source(meta),
    )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "evaluation.json", _json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def _sigma_source(meta: ckpt.CheckpointMeta) -> dict[str, Any]:
    """Where the evaluated sigma comes from, for the report."""
    head = meta.model.kwargs.get("head", "point")
    return {"head": head, "ensemble": meta.model.ensemble, **meta.uncertainty.to_dict()}
