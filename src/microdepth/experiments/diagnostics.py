"""Diagnostics: what the physics branch can know about depth, and what the fused models use.

- `focus_study`: Spearman correlation of each focus measure (on the robot
  box and on the whole frame) with z and with |z| on each robot
  (``focus_correlation.csv``), and the measures against depth as a figure.
- `physics_probe`: a ridge regression from the 312 adaptive-grid features
  to z and to |z| (``physics_probe.csv``).
- `fusion_knockout`: the fused Table I models' test MSE with their physics
  features replaced by the training mean (``fusion_knockout.csv``).

Each CSV has the fields of its record (`microdepth.report.records`). `FOCUS`,
`PROBE` and `KNOCKOUT` are the three studies.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from microdepth import _checkpoint as ckpt
from microdepth.data import frame_dataset, split_indices
from microdepth.experiments.config import PAPER_SIZE, ReproduceConfig
from microdepth.experiments.datasets import prepared_frames
from microdepth.experiments.runner import RunRecord
from microdepth.experiments.study import Study, StudyContext
from microdepth.experiments.summary import write_records
from microdepth.io import DatasetIndex, read_dataset
from microdepth.metrics import regression_metrics
from microdepth.physics import extract_features, locate_robots
from microdepth.report import plot_focus_vs_depth
from microdepth.report import text as md
from microdepth.report.records import FocusCorrelation, KnockoutSummary, ProbeScore

__all__ = [
    "FOCUS",
    "KNOCKOUT",
    "PHYSICS_MEASURES",
    "PROBE",
    "PROBE_PENALTIES",
    "FocusStudy",
    "focus_figure",
    "focus_study",
    "fusion_knockout",
    "physics_probe",
    "ridge_fit",
]

#: The six focus measures, in the physics features' order.
PHYSICS_MEASURES = ("entropy", "log", "tenengrad", "brenner", "gray_variance", "max_gradient")
#: Ridge penalties tried by the physics-feature probe (on standardised features).
PROBE_PENALTIES = (0.1, 1.0, 10.0, 100.0, 1000.0)


# ----------------------------------------------------------------------------
# focus measures against depth
# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class FocusStudy:
    """The focus measures against depth on every robot.

    ``correlations``: one row per robot, region and measure; ``depth_um``:
    robot -> (N,) depths; ``curves``: measure -> robot -> (N,) values of the
    measure on the robot box, frame by frame.
    """

    correlations: list[FocusCorrelation]
    depth_um: dict[str, np.ndarray]
    curves: dict[str, dict[str, np.ndarray]]


def _spearman(values: np.ndarray, target: np.ndarray) -> float:
    """Spearman's rho, NaN for a constant measure."""
    return float(spearmanr(values, target).statistic) if values.std() > 0 else float("nan")


def focus_study(image_size: int, datasets: Mapping[str, Path]) -> FocusStudy:
    """Correlate each focus measure (robot box and whole frame) with z and |z| on each robot.

    Every frame of each robot, preprocessed to ``image_size``; the measures
    pooled on the robot's box (``adaptive:1x1``) and on the whole frame
    (``uniform:1``).
    """
    rows: list[FocusCorrelation] = []
    depths: dict[str, np.ndarray] = {}
    curves: dict[str, dict[str, np.ndarray]] = {m: {} for m in PHYSICS_MEASURES}
    for robot, path in datasets.items():
        index = read_dataset(path)
        images = prepared_frames(index, image_size)
        z = index.depth_um.astype(np.float64)
        depths[robot] = z
        boxes, found = locate_robots(images[:, 0])
        box = extract_features(images, "adaptive:1x1", boxes=boxes).numpy()[:, 0, :]
        whole = extract_features(images, "uniform:1").numpy()[:, 0, :]
        found_fraction = float(found.float().mean())
        for region, feats in (("robot box", box), ("whole frame", whole)):
            for k, m in enumerate(PHYSICS_MEASURES):
                v = feats[:, k].astype(np.float64)
                rows.append(
                    FocusCorrelation(
                        robot=robot,
                        region=region,
                        measure=m,
                        spearman_z=_spearman(v, z),
                        spearman_abs_z=_spearman(v, np.abs(z)),
                        found_fraction=found_fraction,
                    )
                )
                if region == "robot box":
                    curves[m][robot] = v
    return FocusStudy(rows, depths, curves)


def focus_figure(study: FocusStudy, path: Path) -> Path:
    """The measures on the robot box against depth (each robot standardised)."""
    return plot_focus_vs_depth(
        study.depth_um,
        study.curves,
        path,
        title="focus measures on the robot box vs depth (each robot standardised)",
    )


# ----------------------------------------------------------------------------
# the linear probe
# ----------------------------------------------------------------------------
def ridge_fit(
    x: np.ndarray, y: np.ndarray, x_val: np.ndarray, y_val: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """Ridge regression with the penalty (`PROBE_PENALTIES`) chosen on validation frames.

    Parameters
    ----------
    x, y : (N, F) features and (N,) targets to fit
    x_val, y_val : (M, F) and (M,) validation frames (M may be 0: the first penalty)

    Returns
    -------
    weights : (F,)
    intercept : float
    penalty : float
        The penalty with the lowest validation MSE.
    """
    best: tuple[float, np.ndarray, float, float] | None = None
    x_mean, y_mean = x.mean(0), float(y.mean())
    xc, yc = x - x_mean, y - y_mean
    gram, rhs = xc.T @ xc, xc.T @ yc
    for alpha in PROBE_PENALTIES:
        w = np.linalg.solve(gram + alpha * np.eye(len(gram)), rhs)
        b = y_mean - float(x_mean @ w)
        err = float(np.mean((x_val @ w + b - y_val) ** 2)) if len(y_val) else 0.0
        if best is None or err < best[0]:
            best = (err, w, b, alpha)
    assert best is not None
    return best[1], best[2], best[3]


def _probe_features(index: DatasetIndex, size: int) -> np.ndarray:
    """log1p of the raw adaptive-grid features of every frame, (N, 312) float64."""
    raw = extract_features(prepared_frames(index, size), "adaptive").numpy().astype(np.float64)
    return np.log1p(np.clip(raw.reshape(len(raw), -1), 0.0, None))


def physics_probe(cfg: ReproduceConfig, datasets: Mapping[str, Path]) -> list[ProbeScore]:
    """How much of z and of |z| a linear model reads from the physics features.

    For each robot, input side (``cfg.probe_sizes``; default the recipe's and
    the paper's 224 px) and split (seed 0, the same split the runs of
    seed 0 use): the 312 adaptive-grid features (log1p, standardised on the
    training frames, as in `microdepth.physics.PhysicsBranch`), a ridge
    regression fitted on the training frames with its penalty chosen on the
    validation frames, scored on the test frames. A focus measure is even in z
    (it peaks at focus), so a large gap between the |z| and the z scores means
    the features know the distance from focus but not the side.
    """
    sizes = dict.fromkeys(cfg.probe_sizes or (cfg.recipe.input_size, PAPER_SIZE))
    rows: list[ProbeScore] = []
    for robot, path in datasets.items():
        index = read_dataset(path)
        z = index.depth_um.astype(np.float64)
        for size in sizes:
            x = _probe_features(index, size)
            for split in cfg.splits:
                sp = split_indices(index, method=split, fractions=cfg.recipe.fractions, seed=0)
                tr, va, te = (np.asarray(a, np.int64) for a in (sp.train, sp.val, sp.test))
                mu, sd = x[tr].mean(0), x[tr].std(0)
                xs = (x - mu) / np.where(sd > 1e-6, sd, 1.0)
                for target, y in (("z", z), ("|z|", np.abs(z))):
                    w, b, alpha = ridge_fit(xs[tr], y[tr], xs[va], y[va])
                    m = regression_metrics(xs[te] @ w + b, y[te])
                    rows.append(
                        ProbeScore(
                            robot=robot,
                            image_size=size,
                            split=split,
                            target=target,
                            mse=float(m["mse"]),
                            r2=float(m["r2"]),
                            penalty=alpha,
                            n_train=len(tr),
                            n_test=len(te),
                        )
                    )
    return rows


# ----------------------------------------------------------------------------
# the fusion knockout
# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _KnockoutRun:
    """One fused run's test MSE (um^2) with and without its physics part, and the parts' sd."""

    mse: float
    mse_physics_off: float
    sd_deep_um: float
    sd_physics_um: float


def _knockout_run(run: RunRecord, folder: Path, index: DatasetIndex) -> _KnockoutRun:
    """Split one fused run's test predictions into its deep and physics parts."""
    model, meta = ckpt.load_model(folder)
    model.eval()
    ds = frame_dataset(index, run.predictions.index, meta)
    images = torch.stack([ds[k][0] for k in range(len(ds))])
    true = np.asarray([float(ds[k][1]) for k in range(len(ds))])
    with torch.no_grad():
        deep = model.backbone.forward_features(images)
        phys = model.physics(images)
        weight = model.head.weight[0]
        n_deep = deep.shape[1]
        part_deep = (deep @ weight[:n_deep]).numpy().astype(np.float64)
        part_phys = (phys @ weight[n_deep:]).numpy().astype(np.float64)
        bias = float(model.head.bias[0])
    return _KnockoutRun(
        mse=float(regression_metrics(part_deep + part_phys + bias, true)["mse"]),
        mse_physics_off=float(regression_metrics(part_deep + bias, true)["mse"]),
        sd_deep_um=float(part_deep.std()),
        sd_physics_um=float(part_phys.std()),
    )


def fusion_knockout(
    records: Sequence[RunRecord], out: Path, datasets: Mapping[str, Path]
) -> list[KnockoutSummary]:
    """What the fused models take from their physics features, on their test frames.

    The head is linear, ``depth = w_deep . deep + w_phys . phys + b``, and the
    physics features are standardised on the training frames, so setting them
    to 0 replaces them by their training mean. Per fused Table I run: the test
    MSE as trained and with the physics features at 0, and the spread over the
    test frames of each part's contribution to the prediction; averaged over
    the seeds of each (robot, split, method).
    """
    groups: dict[tuple[str, str, str], list[_KnockoutRun]] = {}
    indexes: dict[str, DatasetIndex] = {}
    for r in records:
        fused = r.method.startswith("physics-") and r.method != "physics-only"
        if not (fused and "table" in r.studies.split()):
            continue
        if r.robot not in indexes:
            indexes[r.robot] = read_dataset(datasets[r.robot])
        run = _knockout_run(r, out / "runs" / r.robot / r.run, indexes[r.robot])
        groups.setdefault((r.robot, r.split, r.method), []).append(run)
    return [
        KnockoutSummary(
            robot=robot,
            split=split,
            method=method,
            n_seeds=len(runs),
            mse=float(np.mean([x.mse for x in runs])),
            mse_physics_off=float(np.mean([x.mse_physics_off for x in runs])),
            sd_deep_um=float(np.mean([x.sd_deep_um for x in runs])),
            sd_physics_um=float(np.mean([x.sd_physics_um for x in runs])),
        )
        for (robot, split, method), runs in groups.items()
    ]


def _focus_figure(ctx: StudyContext, study: FocusStudy) -> dict[str, Path]:
    return {"focus_vs_depth": focus_figure(study, ctx.fig_dir / "focus_vs_depth.png")}


#: The focus measures against depth on every robot.
FOCUS = Study(
    "focus",
    rows=lambda ctx: focus_study(ctx.cfg.recipe.input_size, ctx.datasets),
    table=lambda ctx, study: {
        "focus_correlation": write_records(
            ctx.out / "focus_correlation.csv", study.correlations, FocusCorrelation
        )
    },
    figure=_focus_figure,
    section=lambda ctx, study: md.focus_section(study.correlations),
)

#: The linear probe of the physics features.
PROBE = Study(
    "probe",
    rows=lambda ctx: physics_probe(ctx.cfg, ctx.datasets),
    table=lambda ctx, rows: {
        "physics_probe": write_records(ctx.out / "physics_probe.csv", rows, ProbeScore)
    },
    section=lambda ctx, rows: md.probe_section(rows),
)

#: The fused Table I models with their physics features knocked out.
KNOCKOUT = Study(
    "knockout",
    rows=lambda ctx: fusion_knockout(ctx.runs, ctx.out, ctx.datasets),
    table=lambda ctx, rows: {
        "fusion_knockout": write_records(ctx.out / "fusion_knockout.csv", rows, KnockoutSummary)
    },
    section=lambda ctx, rows: md.knockout_section(rows),
)
