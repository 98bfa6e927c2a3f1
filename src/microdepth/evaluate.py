"""Evaluation: accuracy of a checkpoint on a dataset, against the physical limit, and its cost.

`evaluate` runs a checkpoint over its run's test split or over a whole
dataset and reports the accuracy and uncertainty metrics of
`microdepth.metrics` (overall and per depth band), predicted-vs-true and
residual-vs-depth plots, and optionally the model's cost
(`microdepth.cost.measure_cost`). Beside the RMSE of each depth band it
sets the Cramer-Rao bound of the same simulated setup
(`microdepth.simulate.dataset_setup`, `microdepth.simulate.setup_bound`):
`compare_to_bound` and `against_bound` make the `BandBound` rows,
`plot_against_bound` the figure; the reproduction report uses the same.
"""

from __future__ import annotations

import dataclasses
import math
import os
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from tqdm.auto import tqdm

from microdepth import _checkpoint as ckpt
from microdepth import _json
from microdepth._errors import ConfigError, InputError
from microdepth.calibration import calibrated_sigma
from microdepth.cost import measure_cost
from microdepth.data import Preprocessing, dataset_fingerprint, frame_dataset
from microdepth.inference import predict_distribution
from microdepth.io import DatasetIndex, atomic_write_text, read_dataset
from microdepth.metrics import depth_bands, regression_metrics, uncertainty_metrics
from microdepth.reference import ZStackReference
from microdepth.simulate import (
    DepthBound,
    SimulatedSetup,
    bin_depths,
    bound_per_bin,
    dataset_setup,
    depths_in_bins,
    setup_bound,
)

__all__ = [
    "BAND_BOUND_COLUMNS",
    "BOUND_DEPTHS",
    "BandBound",
    "BoundComparison",
    "EvalResult",
    "against_bound",
    "band_edges",
    "bound_grid",
    "compare_to_bound",
    "draw_against_bound",
    "evaluate",
    "format_ratio",
    "input_bound",
    "plot_against_bound",
    "plot_predictions",
]

#: About how many depths `evaluate` computes the bound at, spread over the depth bands.
BOUND_DEPTHS = 20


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


@dataclass(frozen=True)
class BandBound:
    """One depth band's RMSE beside the Cramer-Rao bound of the same simulated setup.

    Attributes
    ----------
    lo_um, hi_um : float
        The band, ``[lo, hi)`` (the last one closed), um.
    n : int
        Frames in the band.
    rmse_um : float
        RMSE of the predictions in the band (NaN without frames), um.
    bound_known_um, bound_full_um : float
        The bound at the network's input over the band (RMS over its depths,
        `microdepth.simulate.bound_per_bin`), pose and lamp gain known and
        unknown, um.
    ratio : float
        ``rmse_um / bound_full_um``: how many times the bound the error is.
    full_res_known_um, full_res_full_um : float
        The same bounds on the full-resolution frame, um.
    """

    lo_um: float
    hi_um: float
    n: int
    rmse_um: float
    bound_known_um: float
    bound_full_um: float
    ratio: float
    full_res_known_um: float
    full_res_full_um: float


#: Columns of a table of `BandBound` rows, in order.
BAND_BOUND_COLUMNS = tuple(f.name for f in dataclasses.fields(BandBound))


@dataclass(frozen=True)
class BoundComparison:
    """An estimator's RMSE per depth band against the bound of its data's simulated setup.

    ``setup.label`` says what the bound was computed for; ``bound`` holds it
    at every depth computed, ``bands`` the rows per band.
    """

    setup: SimulatedSetup
    bound: DepthBound
    bands: tuple[BandBound, ...]

    @property
    def label(self) -> str:
        """One sentence: which simulated setup the bound is for, and why."""
        return self.setup.label

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite numbers stay floats; `microdepth._json` writes them null)."""
        s = self.bound.settings
        return {
            "label": self.label,
            "origin": self.setup.origin,
            "robot": self.setup.robot.name,
            "photons_per_pixel": s.photons_per_pixel,
            "size": s.size,
            "network_input": {"image_size": s.image_size, "roi_size": s.roi_size, "crop": s.crop},
            "bands": [dataclasses.asdict(b) for b in self.bands],
            "depths": [dict(zip(DepthBound.COLUMNS, r, strict=True)) for r in self.bound.to_rows()],
            "setup": self.setup.to_dict(),
        }


def format_ratio(ratio: float) -> str:
    """RMSE / bound as printed: ``1980x``, ``38.5x``, ``0.25x``; beyond 1e4 or below 0.01
    in scientific notation (``2.5e+07x``, ``3.1e-05x``), never rounded to ``0x``;
    ``-`` when not finite."""
    if not math.isfinite(ratio):
        return "-"
    if ratio != 0 and not 1e-2 <= abs(ratio) < 1e4:
        return f"{ratio:.2g}x"
    return f"{ratio:.0f}x" if ratio >= 100 else f"{ratio:.3g}x"


def band_edges(bands: Sequence[dict[str, Any]]) -> np.ndarray:
    """The edges (B + 1,) of `microdepth.metrics.depth_bands` rows, um."""
    return np.array([b["lo_um"] for b in bands] + [bands[-1]["hi_um"]], np.float64)


def bound_grid(edges_um: np.ndarray, total: int = BOUND_DEPTHS) -> np.ndarray:
    """Depths (um) at which to compute the bound for bands ``edges_um``: about ``total``.

    ``max(2, ceil(total / bands))`` per band (`microdepth.simulate.depths_in_bins`);
    the one depth of a single band of zero width.
    """
    edges = np.asarray(edges_um, np.float64)
    if edges[-1] <= edges[0]:
        return edges[:1].copy()
    per_band = max(2, math.ceil(total / (edges.size - 1)))
    return depths_in_bins(edges, per_band)


def against_bound(
    predicted: np.ndarray, true: np.ndarray, bound: DepthBound, edges_um: np.ndarray
) -> tuple[BandBound, ...]:
    """RMSE per depth band beside the bound over the band (`BandBound` rows).

    Parameters
    ----------
    predicted, true : (N,) array-like
        Depths, um.
    bound : DepthBound
        Computed on depths dense in every band (`bound_grid`).
    edges_um : (B + 1,) float
        Band edges, increasing, or two equal edges for a band of zero width.
        Frames outside the bands count in none.
    """
    p = np.asarray(predicted, np.float64).ravel()
    t = np.asarray(true, np.float64).ravel()
    edges = np.asarray(edges_um, np.float64)
    if edges[-1] > edges[0]:
        which, over = bin_depths(t, edges), edges
    else:  # one band of zero width: every frame and the bound's depths lie in it
        which, over = np.where(t == edges[0], 0, -1), np.array([edges[0] - 1.0, edges[0] + 1.0])
    per = bound_per_bin(bound, over)
    rows = []
    for b in range(edges.size - 1):
        err = p[which == b] - t[which == b]
        rmse = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
        full = float(per.input_full_um[b])
        rows.append(
            BandBound(
                lo_um=float(edges[b]),
                hi_um=float(edges[b + 1]),
                n=int(err.size),
                rmse_um=rmse,
                bound_known_um=float(per.input_known_um[b]),
                bound_full_um=full,
                ratio=rmse / full if full > 0 else float("nan"),
                full_res_known_um=float(per.known_um[b]),
                full_res_full_um=float(per.full_um[b]),
            )
        )
    return tuple(rows)


def input_bound(
    setup: SimulatedSetup,
    edges_um: np.ndarray,
    preprocessing: Preprocessing,
    *,
    total_depths: int = BOUND_DEPTHS,
    device: str = "cpu",
    progress: bool = False,
) -> DepthBound:
    """The bound of ``setup`` on `bound_grid` depths of bands ``edges_um``, for a model's input.

    At full resolution and at the network's input as ``preprocessing`` makes
    it: the ROI around the robot (the whole frame without preprocessing)
    area-resized to its ``image_size``.
    """
    return setup_bound(
        setup,
        bound_grid(np.asarray(edges_um, np.float64), total_depths),
        image_size=preprocessing.image_size,
        roi_size=preprocessing.roi_size,
        crop=preprocessing.enabled,
        device=device,
        progress=progress,
    )


def compare_to_bound(
    predicted: np.ndarray,
    true: np.ndarray,
    edges_um: np.ndarray,
    setup: SimulatedSetup,
    preprocessing: Preprocessing,
    *,
    total_depths: int = BOUND_DEPTHS,
    device: str = "cpu",
    progress: bool = False,
) -> BoundComparison:
    """The bound of ``setup`` for a model's input (`input_bound`), against its RMSE per band."""
    bound = input_bound(
        setup, edges_um, preprocessing, total_depths=total_depths, device=device, progress=progress
    )
    return BoundComparison(setup, bound, against_bound(predicted, true, bound, edges_um))


def draw_against_bound(
    ax: Axes, bound: DepthBound, series: Sequence[tuple[str, Sequence[BandBound]]]
) -> None:
    """Draw RMSE per band (one marker per band, its width as a bar) and the bound, log y.

    Parameters
    ----------
    ax : matplotlib Axes
    bound : DepthBound
        Drawn against depth at the network input, pose unknown (solid) and known (dotted).
    series : sequence of (label, rows)
        One estimator's `BandBound` rows each; bands without frames are left out.
    """
    s = bound.settings
    for values, style, what in ((bound.input_full_um, "-", "unknown"),
                                (bound.input_known_um, ":", "known")):  # fmt: skip
        finite = np.isfinite(values) & (values > 0)
        if np.any(finite):
            ax.plot(bound.depths_um[finite], values[finite], style, color="k", lw=1.2,
                    label=f"bound, {s.image_size} px input, pose {what}")  # fmt: skip
    shown = False
    for k, (label, rows) in enumerate(series):
        kept = [r for r in rows if r.n > 0 and np.isfinite(r.rmse_um) and r.rmse_um > 0]
        if not kept:
            continue
        if not shown:  # what RMSE / bound divides by: the bound's RMS over each band
            ends = np.array([(r.lo_um, r.hi_um, r.bound_full_um) for r in kept])
            ax.hlines(ends[:, 2], ends[:, 0], ends[:, 1], colors="0.5", lw=3, alpha=0.5,
                      label="bound over each band (RMS)")  # fmt: skip
            shown = True
        half = np.array([(r.hi_um - r.lo_um) / 2 for r in kept])
        # series side by side within a band, so that equal values do not hide each other
        shift = (k - (len(series) - 1) / 2) * 0.12 / max(len(series), 1)
        mid = np.array([(r.lo_um + r.hi_um) / 2 for r in kept]) + shift * 2 * half
        ax.errorbar(mid, [r.rmse_um for r in kept], xerr=half, fmt="o", ms=4, capsize=2,
                    color=f"C{k % 10}", label=f"{label} RMSE")  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("depth z (um)", fontsize=8)
    ax.set_ylabel("RMSE and Cramer-Rao bound on z (um)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6)


def plot_against_bound(
    comparison: BoundComparison, path: str | os.PathLike[str], *, name: str = "model"
) -> Path:
    """PNG of one estimator's RMSE per depth band and the bound against depth (log y).

    The title is the bound's label (what it was computed for) and the
    median ratio RMSE / bound over the bands with frames.
    """
    fig = Figure(figsize=(6.4, 4.6), dpi=120)
    ax = fig.subplots()
    draw_against_bound(ax, comparison.bound, [(name, comparison.bands)])
    ratios = [b.ratio for b in comparison.bands if b.n > 0 and math.isfinite(b.ratio)]
    median = format_ratio(float(np.median(ratios))) if ratios else ""
    head = f"{name}: RMSE / bound {median} (median over the bands)" if ratios else name
    ax.set_title("\n".join([head, *textwrap.wrap(comparison.label, 110)]), fontsize=6)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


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
    bound: BoundComparison | None = None
    #: The checkpoint's training depth range (lo, hi), um; None when it holds none.
    trained_range_um: tuple[float, float] | None = None
    #: The depths refined against a z-stack reference (None without one).
    refined: RefinedDepths | None = None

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
        Where plots and ``evaluation.json`` go; default ``<run>/eval``.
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
        (`compare_to_bound`; ``rmse_vs_bound.png`` with ``plots``).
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
        depth, spread, ok = refine_depths(index, indices, reference, pred, sigma, progress=progress)
        rows = None if comparison is None else against_bound(depth, true, comparison.bound,
                                                             band_edges(bands))  # fmt: skip
        refined = RefinedDepths(
            depth,
            spread,
            ok,
            regression_metrics(depth, true),
            depth_bands(depth, true, n_bands),
            rows,
        )
    out = Path(out_dir) if out_dir is not None else path.parent / "eval"
    plot_paths = plot_predictions(pred, true, out, title=meta.model.name) if plots else []
    if plots and comparison is not None:
        plot_paths.append(
            plot_against_bound(comparison, out / "rmse_vs_bound.png", name=meta.model.name)
        )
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
        plots=plot_paths,
        cost=cost_info,
        sigma=sigma,
        uncertainty=uncertainty_metrics(pred, sigma, true),
        sigma_source=_sigma_source(meta),
        bound=comparison,
        trained_range_um=meta.depth_range_um,
        refined=refined,
    )
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "evaluation.json", _json.dumps(result.to_dict(), indent=2) + "\n")
    return result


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
