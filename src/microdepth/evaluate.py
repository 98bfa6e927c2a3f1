"""Evaluation: accuracy of a checkpoint on a dataset, and its computational cost.

Accuracy (`regression_metrics`): MSE (um^2), RMSE and MAE (um), R^2 = 1 -
SS_res / SS_tot, bias (mean of predicted - true), per depth band as well
(`depth_bands`), with predicted-vs-true and residual-vs-depth plots.

Uncertainty (`calibration_metrics`): the fraction of true depths inside the
central 68 % and 95 % Gaussian intervals ``depth +- z sigma`` and the mean
widths of those intervals; an honest sigma covers about 0.68 and 0.95.
Signed depth (`sign_metrics`): how often the predicted side of the focal
plane is wrong, overall and near focus (``|z| < 1 um``), where the focus
measures alone cannot tell above from below.

Cost (`measure_cost`): parameters, GFLOPs (thop multiply-accumulates per
frame, the paper's Table I convention), throughput in frames/s at batch 128
FP32 and single-frame latency, both with warm-up and synchronised timing and
with the physics branch (robot localisation and focus measures) included, as
it is part of the model's forward pass.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError

__all__ = [
    "EvalResult",
    "calibration_metrics",
    "depth_bands",
    "evaluate",
    "measure_cost",
    "plot_predictions",
    "regression_metrics",
    "sign_metrics",
    "uncertainty_metrics",
]

#: Central interval probabilities reported by `calibration_metrics`.
INTERVALS = (0.68, 0.95)
#: Half-width of the band around focus where sign errors are reported separately, um.
NEAR_FOCUS_UM = 1.0


def regression_metrics(predicted: np.ndarray, true: np.ndarray) -> dict[str, Any]:
    """Depth regression metrics.

    Parameters
    ----------
    predicted, true : (N,) array-like
        Depths in um.

    Returns
    -------
    dict
        ``n``; ``mse`` (um^2); ``rmse``, ``mae``, ``bias`` (mean predicted -
        true), ``max_abs_error`` (um); ``r2`` = 1 - SS_res / SS_tot with
        SS_tot = sum (true - mean(true))^2 (NaN when the true depths are all
        equal).

    Examples
    --------
    >>> m = regression_metrics([1.0, 2.0, 3.0], [1.0, 2.0, 4.0])
    >>> round(m["mse"], 4), round(m["r2"], 4)
    (0.3333, 0.7857)
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if p.shape != t.shape:
        raise InputError(f"predicted has {p.size} values but true has {t.size}")
    if p.size == 0:
        raise InputError("no predictions to evaluate (0 frames)")
    err = p - t
    ss_res = float(np.sum(err**2))
    ss_tot = float(np.sum((t - t.mean()) ** 2))
    mse = ss_res / p.size
    return {
        "n": int(p.size),
        "mse": mse,
        "rmse": float(np.sqrt(mse)),
        "mae": float(np.mean(np.abs(err))),
        "bias": float(np.mean(err)),
        "max_abs_error": float(np.max(np.abs(err))),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
    }


def calibration_metrics(
    predicted: np.ndarray, sigma: np.ndarray, true: np.ndarray
) -> dict[str, Any]:
    """Coverage and width of the Gaussian intervals a prediction's sigma implies.

    For each probability p in `INTERVALS` (0.68, 0.95) the interval is
    ``predicted +- z_p sigma`` with ``z_p = Phi^-1((1 + p) / 2)`` (0.994 and
    1.960).

    Parameters
    ----------
    predicted, sigma, true : (N,) array-like
        Depths and standard deviations in um. Frames with a NaN or
        non-positive sigma are left out (``n_sigma`` counts the rest).

    Returns
    -------
    dict
        ``coverage_68``, ``coverage_95`` (fraction of ``true`` inside),
        ``mean_width_68_um``, ``mean_width_95_um`` (mean of ``2 z_p
        sigma``), ``sigma_mean_um``, ``z_rms`` (RMS of ``(predicted - true) /
        sigma``; 1 for a calibrated sigma), ``nll`` (mean Gaussian negative
        log-likelihood, nats), ``n_sigma``; NaN when no frame has a sigma.

    Examples
    --------
    >>> m = calibration_metrics([0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.5, -0.5, 1.5, 3.0])
    >>> m["coverage_68"], m["coverage_95"], round(m["mean_width_95_um"], 3)
    (0.5, 0.75, 3.92)
    """
    from statistics import NormalDist

    p = np.asarray(predicted, np.float64).ravel()
    s = np.asarray(sigma, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if not (p.shape == s.shape == t.shape):
        raise InputError(
            f"predicted, sigma and true differ in length: {p.size}, {s.size}, {t.size}"
        )
    good = np.isfinite(s) & (s > 0) & np.isfinite(p)
    n = int(good.sum())
    out: dict[str, Any] = {"n_sigma": n}
    err = np.abs(p[good] - t[good])
    sg = s[good]
    for prob in INTERVALS:
        z = NormalDist().inv_cdf(0.5 + prob / 2.0)
        key = f"{round(100 * prob)}"
        out[f"coverage_{key}"] = float(np.mean(err <= z * sg)) if n else float("nan")
        out[f"mean_width_{key}_um"] = float(np.mean(2.0 * z * sg)) if n else float("nan")
    out["sigma_mean_um"] = float(np.mean(sg)) if n else float("nan")
    out["z_rms"] = float(np.sqrt(np.mean((err / sg) ** 2))) if n else float("nan")
    out["nll"] = (
        float(np.mean(0.5 * np.log(2 * np.pi * sg**2) + err**2 / (2 * sg**2)))
        if n
        else float("nan")
    )
    return out


def sign_metrics(
    predicted: np.ndarray, true: np.ndarray, *, near_um: float = NEAR_FOCUS_UM
) -> dict[str, Any]:
    """How often the predicted depth lies on the wrong side of the focal plane.

    A sign error is ``sign(predicted) != sign(true)``, counted over frames
    with ``true != 0``; near focus means ``|true| < near_um``.

    Returns
    -------
    dict
        ``sign_error_rate`` and ``n_signed`` (all frames with a sign),
        ``sign_error_rate_near_focus`` and ``n_near_focus``, ``near_focus_um``.
        A rate is NaN when it has no frames.

    Examples
    --------
    >>> m = sign_metrics([0.4, -0.2, 3.0, -5.0], [-0.5, -0.3, 2.0, 4.0])
    >>> m["sign_error_rate"], m["sign_error_rate_near_focus"], m["n_near_focus"]
    (0.5, 0.5, 2)
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if p.shape != t.shape:
        raise InputError(f"predicted has {p.size} values but true has {t.size}")
    signed = t != 0
    wrong = np.sign(p) != np.sign(t)
    near = signed & (np.abs(t) < near_um)
    return {
        "sign_error_rate": float(np.mean(wrong[signed])) if signed.any() else float("nan"),
        "n_signed": int(signed.sum()),
        "sign_error_rate_near_focus": float(np.mean(wrong[near])) if near.any() else float("nan"),
        "n_near_focus": int(near.sum()),
        "near_focus_um": float(near_um),
    }


def uncertainty_metrics(
    predicted: np.ndarray, sigma: np.ndarray, true: np.ndarray
) -> dict[str, Any]:
    """`calibration_metrics` and `sign_metrics` in one dict."""
    return {**calibration_metrics(predicted, sigma, true), **sign_metrics(predicted, true)}


def depth_bands(predicted: np.ndarray, true: np.ndarray, n_bands: int = 5) -> list[dict[str, Any]]:
    """Errors by depth band: the true-depth range cut into ``n_bands`` equal intervals.

    Returns
    -------
    list of dict
        ``lo_um``, ``hi_um`` (half-open, the last closed), ``n``, ``mse``,
        ``mae``, ``bias``; bands without frames have ``n`` = 0 and NaN errors.
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    if n_bands < 1:
        raise ConfigError(f"n_bands must be at least 1, got {n_bands}")
    lo, hi = float(t.min()), float(t.max())
    edges = np.linspace(lo, hi, n_bands + 1) if hi > lo else np.array([lo, hi])
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    bands = []
    for b in range(len(edges) - 1):
        sel = which == b
        err = p[sel] - t[sel]
        n = int(sel.sum())
        bands.append(
            {
                "lo_um": float(edges[b]),
                "hi_um": float(edges[b + 1]),
                "n": n,
                "mse": float(np.mean(err**2)) if n else float("nan"),
                "mae": float(np.mean(np.abs(err))) if n else float("nan"),
                "bias": float(np.mean(err)) if n else float("nan"),
            }
        )
    return bands


def plot_predictions(
    predicted: np.ndarray, true: np.ndarray, out_dir: str | os.PathLike[str], *, title: str = ""
) -> list[Path]:
    """Write ``pred_vs_true.png`` and ``residual_vs_depth.png`` into ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = np.asarray(predicted, np.float64)
    t = np.asarray(true, np.float64)
    lo, hi = float(min(p.min(), t.min())), float(max(p.max(), t.max()))
    paths = []

    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=120)
    ax.plot([lo, hi], [lo, hi], color="0.6", lw=1, label="ideal")
    ax.scatter(t, p, s=6, alpha=0.6)
    ax.set_xlabel("true depth (um)")
    ax.set_ylabel("predicted depth (um)")
    ax.set_title(title or "predicted vs true")
    ax.legend(loc="upper left")
    fig.tight_layout()
    paths.append(out / "pred_vs_true.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.axhline(0.0, color="0.6", lw=1)
    ax.scatter(t, p - t, s=6, alpha=0.6)
    ax.set_xlabel("true depth (um)")
    ax.set_ylabel("residual, predicted - true (um)")
    ax.set_title(title or "residual vs depth")
    fig.tight_layout()
    paths.append(out / "residual_vs_depth.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    return paths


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
    from microdepth.models import count_macs, count_parameters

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
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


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
    from microdepth.data import Split
    from microdepth.io import read_dataset
    from microdepth.train import calibrated_sigma, frame_dataset, predict_distribution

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
        if "data" not in meta or "split" not in meta:
            raise ConfigError(
                f"{path}: the checkpoint records no dataset and split; pass --data DIR"
            )
        index = read_dataset(meta["data"], z_step_um=meta.get("z_step_um"))
        split = Split.from_dict(meta["split"], n=len(index))
        indices = split.test
        source = f"{meta['data']} (test split, {len(indices)} frames)"
        if len(indices) == 0:
            raise InputError(f"{path}: the run's test split is empty; pass --data DIR")
    dataset = frame_dataset(index, indices, meta)
    model.to(dev)
    pred, raw_sigma, true = predict_distribution(
        model, dataset, batch_size=batch_size, device=dev, progress=progress, desc="evaluate"
    )
    sigma = calibrated_sigma(raw_sigma, meta)
    metrics = regression_metrics(pred, true)
    uncertainty = uncertainty_metrics(pred, sigma, true)
    bands = depth_bands(pred, true, n_bands)
    out = Path(out_dir) if out_dir is not None else path.parent / "eval"
    plot_paths = plot_predictions(pred, true, out, title=meta["model"]["name"]) if plots else []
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
        model=meta["model"]["name"],
        plots=plot_paths,
        cost=cost_info,
        sigma=sigma,
        uncertainty=uncertainty,
        sigma_source=_sigma_source(meta),
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "evaluation.json").write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def _sigma_source(meta: dict[str, Any]) -> dict[str, Any]:
    """Where the evaluated sigma comes from, for the report."""
    rec = meta.get("uncertainty")
    spec = meta.get("model", {})
    head = (spec.get("kwargs") or {}).get("head", "point")
    members = int(spec.get("ensemble", 1))
    out: dict[str, Any] = {"head": head, "ensemble": members}
    if isinstance(rec, dict):
        out.update(rec)
    else:
        out["kind"] = "model" if head == "gaussian" or members > 1 else "validation_mse"
    return out
