"""The epochs of a training run and the parts of its finish.

`train_epoch` (one pass over the training batches), `validate` (the
selection scores), `keep_best` (the best weights, held in memory),
`save_epoch` (the best and last checkpoints, ``run.json``), and for the
finish `calibrate_and_test` and `run_record`.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth.calibration import (
    MIN_CALIBRATION_FRAMES,
    Uncertainty,
    calibrated_sigma,
    fit_uncertainty,
    unfitted_uncertainty,
)
from microdepth.cost import versions
from microdepth.data import FrameDataset
from microdepth.inference import autocast, predict_distribution
from microdepth.metrics import gaussian_nll_um, held_out_metrics
from microdepth.train._losses import gaussian_loss
from microdepth.train._recipe import Recipe
from microdepth.train._record import TrainRecord
from microdepth.train._regime import Regime, nll_in_um, scaled_mse
from microdepth.train._setup import Dist, RunData
from microdepth.train._stages import Fit


def train_epoch(
    net: nn.Module,
    loader: DataLoader[Any],
    fit: Fit,
    scaler: torch.amp.GradScaler,
    regime: Regime,
    *,
    device: torch.device,
    amp: bool,
    desc: str,
    progress: bool,
) -> dict[str, float]:
    """One pass over the training batches: ``train_mse`` (and, for a Gaussian head,
    ``train_nll``, the mean of its training loss `microdepth.train.gaussian_loss`), um.

    ``regime`` augments the images, supplies cached physics features, sets
    the learning rate before and averages the weights after each step, and
    ends the pass early when a time budget is spent.
    """
    gaussian = fit.gaussian
    loss_fn = nn.MSELoss()
    net.train()
    total, total_mse, count = 0.0, 0.0, 0
    bar = tqdm(loader, desc=desc, disable=not progress, leave=False)
    for batch in bar:
        images, phys = regime.batch(batch[0], batch[2] if len(batch) > 2 else None)
        images = images.to(device, non_blocking=True)
        depth = regime.target(batch[1].to(device, dtype=torch.float32, non_blocking=True))
        extra = {} if phys is None else {"physics": phys.to(device)}
        regime.before_step()
        fit.optimizer.zero_grad(set_to_none=True)
        with autocast(device, amp):
            out = net(images, return_log_var=True, **extra) if gaussian else net(images, **extra)
        if gaussian:
            pred, log_var = out[0].float(), out[1].float()
            loss = gaussian_loss(pred, log_var, depth, fit.gaussian_loss)
        else:
            pred = out.float()
            loss = loss_fn(pred, depth)
        scaler.scale(loss).backward()
        scaler.step(fit.optimizer)
        scaler.update()
        regime.after_step(fit.model)
        total += float(loss.detach()) * len(depth)
        total_mse += scaled_mse(pred.detach(), depth, regime.std) * len(depth)
        count += len(depth)
        bar.set_postfix(loss=f"{total / count:.4g}")
        if regime.spent():
            break
    entry = {"train_mse": total_mse / max(count, 1)}
    if gaussian:
        entry["train_nll"] = total / max(count, 1)
        if regime.recipe.standardise:
            entry["train_nll"] = nll_in_um(entry["train_nll"], regime.std)
    if regime.schedule is not None:
        entry["lr_factor"] = regime.lr_factor()
    return entry


def validate(
    fit: Fit,
    val_ds: FrameDataset | None,
    trained: Mapping[str, float],
    *,
    batch_size: int,
    device: torch.device,
    amp: bool,
    model: nn.Module | None = None,
) -> dict[str, float]:
    """The selection scores of the epoch: ``val_mse`` (and ``val_nll``) on the validation
    split, or the training scores for a run without one. ``model``: the weights to score
    (default ``fit.model``)."""
    if val_ds is None:
        out = {"val_mse": trained["train_mse"]}
        if "train_nll" in trained:
            out["val_nll"] = trained["train_nll"]
        return out
    pv, sv, tv = predict_distribution(
        fit.model if model is None else model, val_ds, batch_size=batch_size, device=device,
        amp=amp,
    )  # fmt: skip
    out = {"val_mse": float(np.mean((pv - tv) ** 2))}
    if fit.gaussian:
        out["val_nll"] = gaussian_nll_um(pv, sv, tv)
    return out


def selection_metrics(fit: Fit) -> ckpt.RunMetrics:
    """The checkpoint's `microdepth._checkpoint.RunMetrics` of the run so far."""
    best = fit.history[fit.best_epoch - 1] if fit.best_epoch else {}
    return ckpt.RunMetrics(
        best_epoch=fit.best_epoch,
        best_val_mse=float(best["val_mse"]) if "val_mse" in best else None,
        selection=fit.selection,
        history=tuple(fit.history),
        best_val_nll=float(best["val_nll"]) if "val_nll" in best else None,
    )


@dataclass
class BestModel:
    """The best epoch's weights and checkpoint metadata, kept in memory by the run.

    ``tensors``: ``model.<name>`` copies, as `microdepth._checkpoint.model_tensors`
    keys them; ``meta``: the metadata of ``model.safetensors`` (its
    uncertainty not yet fitted).
    """

    tensors: dict[str, torch.Tensor]
    meta: ckpt.CheckpointMeta


def keep_best(fit: Fit, epoch: int, deployed: nn.Module) -> BestModel:
    """A copy of the weights of ``deployed`` as the best model of ``epoch`` (1-based).

    ``deployed``: ``fit.model``, or the model the recipe deploys (the EMA
    with its head in um for the ``accurate`` recipe); copied, so training on
    does not change it.
    """
    metrics = selection_metrics(fit)
    unfitted = unfitted_uncertainty(own_sigma=fit.gaussian, best_val_mse=metrics.best_val_mse)
    tensors = {k: v.detach().clone() for k, v in ckpt.model_tensors(deployed).items()}
    return BestModel(tensors, fit.meta.replace(metrics=metrics, epoch=epoch, uncertainty=unfitted))


def save_epoch(
    fit: Fit,
    epoch: int,
    best: BestModel | None,
    run_dir: Path,
    record: TrainRecord,
    *,
    extra: Mapping[str, torch.Tensor] | None = None,
) -> None:
    """Write the best checkpoint (``best``, when this epoch improved), the last one and
    ``run.json``.

    ``extra``: tensors the last checkpoint keeps beside the model and optimizer.
    """
    if best is not None:
        ckpt.write_checkpoint(run_dir / ckpt.MODEL_FILE, best.tensors, best.meta)
    opt_tensors, opt_meta = ckpt.optimizer_tensors(fit.optimizer)
    state = ckpt.ResumeState(
        opt_meta, tuple(fit.history), fit.best_epoch, fit.best_val, fit.elapsed_s
    )
    ckpt.write_checkpoint(
        run_dir / ckpt.LAST_FILE,
        {**ckpt.model_tensors(fit.model), **opt_tensors, **(extra or {})},
        fit.meta.replace(epoch=epoch, resume=state),
    )
    record.replace(metrics=selection_metrics(fit), finished=False).write(run_dir)


def epoch_line(epoch: int, epochs: int | None, entry: Mapping[str, float], improved: bool) -> str:
    """The progress line of a finished epoch (``epochs`` None: a time budget)."""
    extra = f", val NLL {entry['val_nll']:.4g}" if "val_nll" in entry else ""
    total = "" if epochs is None else f"/{epochs}"
    return (
        f"epoch {epoch}{total}: train MSE {entry['train_mse']:.4g}, "
        f"val MSE {entry['val_mse']:.4g}{extra}{' (best)' if improved else ''}"
    )


# ----------------------------------------------------------------------------
# the finish
# ----------------------------------------------------------------------------
def calibrate_and_test(
    model: nn.Module, data: RunData, *, batch_size: int, device: torch.device
) -> tuple[Uncertainty, dict[str, Any], float]:
    """Fit the sigma on the held-out frames and measure the test split with it.

    Returns
    -------
    uncertainty : Uncertainty
    test_metrics : dict
        `microdepth.metrics.held_out_metrics` of the test split (empty without one).
    held_mse : float
        MSE on the frames the sigma was fitted on, um^2.
    """
    held_idx, held_name = data.held_out()
    pv, sv, tv = predict_distribution(
        model, data.dataset(held_idx), batch_size=batch_size, device=device
    )
    uncertainty = fit_uncertainty(model, pv, sv, tv, split=held_name)
    if len(held_idx) < MIN_CALIBRATION_FRAMES:
        what = "scale" if uncertainty.kind == "model" else "RMSE"
        kept = "the model's own sigma is kept unscaled" if what == "scale" else "it is kept"
        print(
            f"warning: only {len(held_idx)} {held_name} frame(s) for the sigma (at least "
            f"{MIN_CALIBRATION_FRAMES} are needed to fit its {what}); {kept}, but treat it as "
            "rough",
            file=sys.stderr,
        )
    test_metrics: dict[str, Any] = {}
    if data.test_idx:
        pt, st, tt = predict_distribution(
            model, data.dataset(data.test_idx), batch_size=batch_size, device=device
        )
        test_metrics = held_out_metrics(pt, calibrated_sigma(st, uncertainty), tt)
    return uncertainty, test_metrics, float(np.mean((pv - tv) ** 2))


def run_record(
    config: Mapping[str, Any],
    recipe: Recipe,
    data: RunData,
    device: torch.device,
    dist: Dist,
    **extra: Any,
) -> TrainRecord:
    """The `TrainRecord` fields every run has (unfinished, no metrics yet), and ``extra``.

    ``config``: `microdepth.train.TrainConfig.to_dict` of the run.
    """
    return TrainRecord(
        config=dict(config),
        recipe=recipe.to_dict(),
        data=str(data.path),
        data_fingerprint=data.fingerprint,
        n_frames=len(data.index.depth_um),
        split=data.split,
        n_train=len(data.train_idx),
        n_val=len(data.val_idx),
        n_test=len(data.test_idx),
        depth_range_um=(float(data.train_depths.min()), float(data.train_depths.max())),
        device=str(device),
        world_size=dist.world,
        threads=torch.get_num_threads(),
        versions=versions(),
        **extra,
    )
