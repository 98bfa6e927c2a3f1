"""`evaluate`: accuracy of a checkpoint on a dataset, against the physical limit, and its cost.

`evaluate` runs a checkpoint over its run's test split or over a whole
dataset and returns the accuracy and uncertainty metrics of
`microdepth.metrics` (overall and per depth band), the RMSE of each band
beside the Cramer-Rao bound (`microdepth.evaluate._bound`), optionally the
depths refined against a z-stack reference (`RefinedDepths`) and the
model's cost (`microdepth.cost.measure_cost`), as an `EvalResult`, and
writes ``evaluation.json``. It draws nothing: `microdepth.report.evaluation_figures`
draws the figures of an `EvalResult`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from microdepth import _checkpoint as ckpt
from microdepth import _json
from microdepth._errors import ConfigError, InputError
from microdepth.calibration import calibrated_sigma
from microdepth.cost import measure_cost
from microdepth.data import dataset_fingerprint, frame_dataset
from microdepth.evaluate._bound import (
    BOUND_DEPTHS,
    BandBound,
    BoundComparison,
    against_bound,
    band_edges,
    compare_to_bound,
)
from microdepth.inference import predict_distribution
from microdepth.io import DatasetIndex, atomic_write_text, read_dataset
from microdepth.metrics import depth_bands, regression_metrics, uncertainty_metrics
from microdepth.reference import ZStackReference
from microdepth.simulate import dataset_setup

__all__ = ["EvalResult", "RefinedDepths", "evaluate", "refine_depths"]


@dataclass
class RefinedDepths:
    """The frames of `evaluate` refined against a z-stack reference (`microdepth.reference`).

    ``depth_um``, ``sigma_um`` (N,): the refined depth and sigma (the network's
    where the match was poor); ``refined`` (N,) bool: which frames matched;
    ``metrics`` and ``bands`` as `EvalResult`'s, of the refined depths;
    ``bound_bands``: their RMSE per band beside the same bound as the
    network's (None without a bound).
    """

    depth_um: np.ndarray
    sigma_um: np.ndarray
    refined: np.ndarray
    metrics: dict[str, Any]
    bands: list[dict[str, Any]]
    bound_bands: tuple[BandBound, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            **self.metrics,
            "n_refined": int(np.count_nonzero(self.refined)),
            "bands": self.bands,
            "bound_bands": None
            if self.bound_bands is None
            else [dataclasses.asdict(b) for b in self.bound_bands],
        }


def refine_depths(
    index: DatasetIndex,
    indices: np.ndarray,
    reference: ZStackReference,
    predicted: np.ndarray,
    sigma: np.ndarray | None,
    *,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each frame ``index.load(i)`` of ``indices`` refined from the network's depth.

    Returns the refined depths and sigmas (N,), um, and the refined flags (N,) bool.
    """
    n = len(indices)
    depth, spread, refined = np.empty(n), np.empty(n), np.zeros(n, bool)
    for k, i in enumerate(tqdm(indices, desc="refine", disable=not progress, leave=False)):
        start = float(predicted[k])
        r = reference.refine(
            index.load(int(i)),
            start if math.isfinite(start) else None,
            float(sigma[k]) if sigma is not None else math.nan,
        )
        depth[k], spread[k], refined[k] = r.depth_um, r.sigma_um, r.refined
    return depth, spread, refined


@dataclass
class EvalResult:
    """What `evaluate` measured.

    ``out_dir``: where ``evaluation.json`` (`write_json`) and the figures
    (`microdepth.report.evaluation_figures`) go; ``plots``: the figures
    drawn so far (none by `evaluate` itself).
    """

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
    bound: BoundComparison | None = None
    #: The checkpoint's training depth range (lo, hi), um; None when it holds none.
    trained_range_um: tuple[float, float] | None = None
    #: The depths refined against a z-stack reference (None without one).
    refined: RefinedDepths | None = None
    out_dir: Path | None = None

    def labels_beyond_range(self, margin_fraction: float = 0.1) -> int:
        """How many true depths lie beyond `trained_range_um` by more than
        ``margin_fraction`` of its width (0 without a range): frames the model
        never saw the like of, whose errors say little about the model."""
        if self.trained_range_um is None:
            return 0
        lo, hi = self.trained_range_um
        pad = margin_fraction * (hi - lo)
        return int(np.count_nonzero((self.true < lo - pad) | (self.true > hi + pad)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (metrics at top level, as ``--json`` prints).

        ``bound`` is `BoundComparison.to_dict` (None when not computed).
        """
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
            "bound": None if self.bound is None else self.bound.to_dict(),
            "refined": None if self.refined is None else self.refined.to_dict(),
        }

    def write_json(self) -> Path:
        """Write `to_dict` as ``<out_dir>/evaluation.json`` (strict JSON); return its path."""
        if self.out_dir is None:
            raise ConfigError("EvalResult.write_json: no out_dir to write evaluation.json into")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / "evaluation.json"
        return atomic_write_text(path, _json.dumps(self.to_dict(), indent=2) + "\n")


def evaluate(
    checkpoint: str | os.PathLike[str],
    data: str | os.PathLike[str] | None = None,
    *,
    out_dir: str | os.PathLike[str] | None = None,
    batch_size: int = 64,
    device: str = "auto",
    n_bands: int = 5,
    cost: bool = False,
    cost_batch_size: int = 128,
    progress: bool = False,
    z_step_um: float | None = None,
    bound: bool = True,
    photons_per_dn: float | None = None,
    bound_depths: int = BOUND_DEPTHS,
    reference: ZStackReference | None = None,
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
        Where ``evaluation.json`` goes (and the figures that
        `microdepth.report.evaluation_figures` draws); default ``<run>/eval``.
    cost : bool
        Also measure params, GFLOPs, throughput (batch ``cost_batch_size``)
        and latency on ``device``.
    z_step_um : float, optional
        z step of a TIFF z-stack ``data`` whose metadata gives none (the
        run's own dataset is read with the step it was trained with).
    bound : bool
        Set the RMSE of each depth band against the Cramer-Rao bound of the
        same simulated setup (`microdepth.simulate.dataset_setup`: the
        dataset's ``simulation.json``, or the nearest simulated robot for
        real frames), at the checkpoint's input and at full resolution
        (`compare_to_bound`).
    photons_per_dn : float, optional
        Photo-electrons per gray level of the camera, for the bound (default:
        the recorded cameras' for simulated data, `microdepth.simulate.Camera`'s
        10 for real frames).
    bound_depths : int
        About how many depths the bound is computed at, spread over the bands
        (at least 2 per band).
    reference : ZStackReference, optional
        Also refine every frame against this z-stack of the robot, starting
        from the network's depth, and report the refined depths' metrics and
        RMSE per band beside the same bound (`RefinedDepths`).

    Returns
    -------
    EvalResult
    """
    path = ckpt.resolve_checkpoint(checkpoint)
    model, meta = ckpt.load_model(path)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    index, indices, source = _frames_to_evaluate(path, meta, data, z_step_um)
    dataset = frame_dataset(index, indices, meta)
    model.to(dev)
    pred, raw_sigma, true = predict_distribution(
        model, dataset, batch_size=batch_size, device=dev, progress=progress, desc="evaluate"
    )
    sigma = calibrated_sigma(raw_sigma, meta.uncertainty)
    bands = depth_bands(pred, true, n_bands)
    comparison = None
    if bound:
        setup = dataset_setup(index, indices, photons_per_dn=photons_per_dn, device=dev.type)
        comparison = compare_to_bound(
            pred, true, band_edges(bands), setup, meta.preprocessing,
            total_depths=bound_depths, device=dev.type, progress=progress,
        )  # fmt: skip
    refined = None
    if reference is not None:
        refined = _refined(index, indices, reference, pred, sigma, true, n_bands, comparison,
                           progress=progress)  # fmt: skip
    cost_info = None
    if cost:
        timed = torch.stack([dataset[k][0] for k in range(min(len(dataset), cost_batch_size))])
        cost_info = measure_cost(model, batch_size=cost_batch_size, device=dev, frames=timed)
    result = EvalResult(
        metrics=regression_metrics(pred, true),
        bands=bands,
        predicted=pred,
        true=true,
        source=source,
        checkpoint=str(path),
        model=meta.model.name,
        cost=cost_info,
        sigma=sigma,
        uncertainty=uncertainty_metrics(pred, sigma, true),
        sigma_source=_sigma_source(meta),
        bound=comparison,
        trained_range_um=meta.depth_range_um,
        refined=refined,
        out_dir=Path(out_dir) if out_dir is not None else path.parent / "eval",
    )
    result.write_json()
    return result


def _refined(
    index: DatasetIndex,
    indices: np.ndarray,
    reference: ZStackReference,
    predicted: np.ndarray,
    sigma: np.ndarray | None,
    true: np.ndarray,
    n_bands: int,
    comparison: BoundComparison | None,
    *,
    progress: bool,
) -> RefinedDepths:
    """The frames refined against ``reference`` (`refine_depths`), scored as the network's."""
    depth, spread, ok = refine_depths(
        index, indices, reference, predicted, sigma, progress=progress
    )
    edges = band_edges(depth_bands(predicted, true, n_bands))
    rows = None if comparison is None else against_bound(depth, true, comparison.bound, edges)
    return RefinedDepths(
        depth, spread, ok, regression_metrics(depth, true), depth_bands(depth, true, n_bands), rows
    )


def _frames_to_evaluate(
    path: Path, meta: ckpt.CheckpointMeta, data: str | os.PathLike[str] | None,
    z_step_um: float | None,
) -> tuple[DatasetIndex, np.ndarray, str]:  # fmt: skip
    """The dataset, the frames evaluated and a description: all of ``data``, or the test split."""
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
        now = dataset_fingerprint(index)
        if meta.data_fingerprint is not None and now != meta.data_fingerprint:
            raise InputError(
                f"{path}: {meta.data} is not the dataset the run was trained on (fingerprint "
                f"{meta.data_fingerprint}, now {now}: file names, sizes or labels differ), so "
                "its test split would score other frames; pass --data DIR to score all of it"
            )
        indices = meta.split.test
        source = f"{meta.data} (test split, {len(indices)} frames)"
        if len(indices) == 0:
            raise InputError(f"{path}: the run's test split is empty; pass --data DIR")
    return index, np.asarray(indices, np.int64), source


def _sigma_source(meta: ckpt.CheckpointMeta) -> dict[str, Any]:
    """Where the evaluated sigma comes from, for the report."""
    head = meta.model.kwargs.get("head", "point")
    return {"head": head, "ensemble": meta.model.ensemble, **meta.uncertainty.to_dict()}
