"""`train`: the stages of `microdepth.train._stages` put together, for one model or an ensemble."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth._threads import set_threads
from microdepth.models import DeepEnsemble
from microdepth.train._config import TrainConfig
from microdepth.train._recipe import camera_noise
from microdepth.train._record import locked_run_folder
from microdepth.train._regime import Clock, Regime, make_regime, standardised_cache
from microdepth.train._stages import (
    Dist,
    Fit,
    RunData,
    RunResult,
    build_or_resume,
    calibrate_and_test,
    dataset_path,
    distribute,
    epoch_line,
    init_distributed,
    replace_earlier_run,
    run_device,
    run_record,
    save_epoch,
    saved_run,
    selection_metrics,
    setup_data,
    train_epoch,
    train_loader,
    validate,
)


def train(config: TrainConfig, *, clock: Clock = time.perf_counter) -> RunResult:
    """Train a model as ``config`` says; resume the run in ``config.out`` if there is one.

    The recipe's values fill the fields left at None (`TrainConfig.resolved`);
    a CPU run given neither epochs nor a time limit trains for the recipe's
    CPU budget and says so in one line. ``clock`` (seconds) measures a time
    budget (a test passes its own).

    With ``config.ensemble = K > 1``, K members are trained one after the
    other into ``<out>/member<k>`` (each resumable on its own) and written
    as one ensemble checkpoint ``<out>/model.safetensors``.

    The run draws its random numbers from a fork of torch's global RNG
    (`torch.random.fork_rng`) seeded with the run's seeds: the caller's RNG
    state is the same after the call, and the same seed gives the same run.
    ``config.data`` is recorded as an absolute path.

    Returns
    -------
    RunResult
        Paths, best epoch and validation MSE, history and test metrics
        (with sigma calibration and sign errors; see
        `microdepth.metrics.uncertainty_metrics`).

    Raises
    ------
    ConfigError
        Options out of range, or an existing run started with other settings
        (nothing in the run folder is changed then).
    InputError
        A dataset with fewer training frames than one batch, an unreadable
        one, or unreadable weights (no run folder is made for a run that
        cannot start).
    """
    if config.uses_default_budget():
        print(
            f"training for at most {config.resolved().time_limit_min:g} min (CPU default; "
            "--epochs or --time-limit to change)",
            file=sys.stderr,
        )
    cfg = config.resolved()
    cfg.validate()
    for line in config.ignored_options():
        print(line, file=sys.stderr)
    if cfg.threads is not None:
        set_threads(cfg.threads)
    if cfg.data is not None:
        cfg = dataclasses.replace(cfg, data=os.path.abspath(cfg.data))
    want_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    dist = init_distributed("cuda" if want_cuda else "cpu")
    devices = [dist.local_rank] if want_cuda else []
    lock = locked_run_folder(cfg.out) if dist.main else contextlib.nullcontext()
    try:
        with lock, torch.random.fork_rng(devices=devices):
            if cfg.ensemble > 1:
                return _train_ensemble(cfg, dist, clock)
            return _train_one(cfg, dist, clock)
    finally:
        if dist.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _train_one(cfg: TrainConfig, dist: Dist, clock: Clock) -> RunResult:
    if cfg.time_limit_min is not None and dist.world > 1:
        raise ConfigError("--time-limit trains in one process; leave it out under torchrun")
    if cfg.batch_size % dist.world:
        raise ConfigError(
            f"batch_size {cfg.batch_size} is the global batch and must divide evenly over "
            f"{dist.world} processes"
        )
    device = run_device(cfg, dist)
    progress = cfg.progress and dist.main
    saved = saved_run(cfg)
    data = setup_data(cfg, dist)
    fit = build_or_resume(cfg, data, saved, device=device, progress=progress)
    replace_earlier_run(cfg, dist)
    run_dir = Path(cfg.out)
    if saved is not None and dist.main:
        print(f"resuming {run_dir} after epoch {_progress(cfg, fit)}", file=sys.stderr)
    resumed_from = fit.start_epoch
    _epochs(cfg, data, fit, device=device, dist=dist, progress=progress, clock=clock)

    # Calibrate the sigma on the validation split and test the best model.
    dist.barrier()
    best_path = run_dir / ckpt.MODEL_FILE
    best_model, best_meta = ckpt.load_model(best_path)
    best_model.to(device)
    uncertainty, test_metrics, _ = calibrate_and_test(
        best_model, data, batch_size=cfg.batch_size, device=device
    )
    metrics = selection_metrics(fit)
    if dist.main:
        tensors, _ = ckpt.read_checkpoint(best_path)
        ckpt.write_checkpoint(best_path, tensors, best_meta.replace(uncertainty=uncertainty))
        record = run_record(cfg, data, device, dist, metrics=metrics, uncertainty=uncertainty,
                            test_metrics=test_metrics, finished=True)  # fmt: skip
        record.write(run_dir)
    dist.barrier()
    best_val = metrics.best_val_mse
    return RunResult(
        run_dir=run_dir,
        checkpoint=best_path,
        best_epoch=fit.best_epoch,
        best_val_mse=float("nan") if best_val is None else best_val,
        history=fit.history,
        test_metrics=test_metrics,
        resumed_from_epoch=resumed_from,
    )


def _progress(cfg: TrainConfig, fit: Fit) -> str:
    """``"3/20"``, or ``"3 (4.2 of 10 min used)"`` for a run with a time budget."""
    done = f"{fit.start_epoch}" + ("" if cfg.epochs is None else f"/{cfg.epochs}")
    if cfg.time_limit_min is None:
        return done
    return f"{done} ({fit.elapsed_s / 60:.3g} of {cfg.time_limit_min:g} min used)"


def _regime(
    cfg: TrainConfig, data: RunData, fit: Fit, steps_per_epoch: int, clock: Clock
) -> Regime:
    """The recipe's `Regime` of the run, restored to ``fit.start_epoch`` on a resume."""
    recipe = cfg.recipe_settings
    # A resumed optimizer holds the last scheduled rate; the schedule's base is the run's.
    for group in fit.optimizer.param_groups:
        group["lr"] = cfg.lr
    augment = None
    if recipe.augment is not None:
        augment = recipe.augment.config(*camera_noise(data.preprocessing))
    regime = make_regime(
        recipe,
        fit.model,
        fit.optimizer,
        data.train_depths,
        epochs=cfg.epochs,
        time_limit_min=cfg.time_limit_min,
        steps_per_epoch=steps_per_epoch,
        augment=augment,
        clock=clock,
    )
    done = fit.start_epoch * steps_per_epoch
    if regime.schedule is not None:
        regime.schedule.steps = done
    regime.load_ema(fit.saved_tensors, done)
    physics = getattr(fit.model, "physics", None)
    if fit.physics_raw is not None and physics is not None:
        regime.cache = standardised_cache(physics, fit.physics_raw)
        if recipe.physics_augmented:
            regime.physics, regime.boxes = physics, fit.physics_boxes
    return regime


def _epochs(
    cfg: TrainConfig,
    data: RunData,
    fit: Fit,
    *,
    device: torch.device,
    dist: Dist,
    progress: bool,
    clock: Clock,
) -> None:
    """The epochs after ``fit.start_epoch``: train, validate, save, each in turn.

    Until ``cfg.epochs`` are done or the time budget is spent (then the
    epoch under way ends early and is validated like the others).
    """
    net = distribute(fit.model, device, dist)
    indexed = fit.physics_raw is not None
    loader, sampler = train_loader(cfg, data, dist, indexed=indexed)
    regime = _regime(cfg, data, fit, len(loader), clock)
    val_ds = data.dataset(data.val_idx) if data.val_idx else None
    amp = cfg.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    record = run_record(cfg, data, device, dist)
    run_dir = Path(cfg.out)
    seed = cfg.seed if cfg.init_seed is None else cfg.init_seed
    budget = f" of {cfg.time_limit_min:g} min" if cfg.time_limit_min is not None else ""
    regime.start_budget(fit.elapsed_s)
    epoch = fit.start_epoch
    try:
        while (cfg.epochs is None or epoch < cfg.epochs) and not regime.spent():
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            regime.start_epoch(epoch, seed)
            total = "" if cfg.epochs is None else f"/{cfg.epochs}"
            trained = train_epoch(
                net, loader, fit, scaler, regime, device=device, amp=amp,
                desc=f"epoch {epoch + 1}{total}{budget}", progress=progress,
            )  # fmt: skip
            deployed = regime.deployed(fit.model)
            scores = validate(
                fit, val_ds, trained, batch_size=cfg.batch_size, device=device, amp=amp,
                model=deployed,
            )  # fmt: skip
            entry = {"epoch": epoch + 1, **trained, **scores}
            entry["seconds"] = time.perf_counter() - t0
            fit.history.append(entry)
            improved = entry[fit.selection] < fit.best_val
            if improved:
                fit.best_val, fit.best_epoch = entry[fit.selection], epoch + 1
            fit.elapsed_s = regime.elapsed()
            if dist.main:
                save_epoch(
                    fit, epoch + 1, improved, run_dir, record, deployed=deployed,
                    extra=regime.ema_tensors(),
                )  # fmt: skip
                if progress:
                    tqdm.write(epoch_line(epoch + 1, cfg.epochs, entry, improved), file=sys.stderr)
            dist.barrier()
            epoch += 1
    except KeyboardInterrupt:
        if dist.main:
            left = ""
            if cfg.time_limit_min is not None:
                left = f" with the {max(cfg.time_limit_min - fit.elapsed_s / 60, 0):.3g} min left"
            print(
                f"interrupted; epochs finished so far are kept in {run_dir / ckpt.LAST_FILE}. "
                f"Run the same command again to resume{left}",
                file=sys.stderr,
            )
        raise


def _train_ensemble(cfg: TrainConfig, dist: Dist, clock: Clock) -> RunResult:
    """K members with seeds ``s, s + 1, ...`` on one split, written as one checkpoint."""
    run_dir = Path(cfg.out)
    path = dataset_path(cfg, dist)
    base_seed = cfg.seed if cfg.init_seed is None else cfg.init_seed
    results: list[RunResult] = []
    for k in range(cfg.ensemble):
        member = dataclasses.replace(
            cfg,
            out=str(run_dir / f"member{k}"),
            data=str(path),
            ensemble=1,
            init_seed=base_seed + k,
        )
        if cfg.progress and dist.main:
            print(f"ensemble member {k + 1}/{cfg.ensemble}: {member.out}", file=sys.stderr)
        results.append(_train_one(member, dist, clock))

    device = run_device(cfg, dist)
    loaded = [ckpt.load_model(r.checkpoint) for r in results]
    ensemble = DeepEnsemble([m for m, _ in loaded]).to(device)
    first_meta = loaded[0][1]
    data = setup_data(dataclasses.replace(cfg, data=str(path)), dist)
    uncertainty, test_metrics, held_mse = calibrate_and_test(
        ensemble, data, batch_size=cfg.batch_size, device=device
    )
    members = tuple(
        ckpt.EnsembleMember(str(r.run_dir), base_seed + k, r.best_epoch, r.best_val_mse)
        for k, r in enumerate(results)
    )
    metrics = ckpt.RunMetrics(
        best_epoch=results[0].best_epoch,
        best_val_mse=held_mse if data.val_idx else None,
        selection=first_meta.metrics.selection if first_meta.metrics else "val_mse",
        members=members,
    )
    meta = first_meta.replace(
        model=ckpt.ModelSpec.of(ensemble),
        uncertainty=uncertainty,
        metrics=metrics,
        epoch=None,
        config=cfg.to_dict(),
    )
    best_path = run_dir / ckpt.MODEL_FILE
    if dist.main:
        ckpt.write_checkpoint(best_path, ckpt.model_tensors(ensemble), meta)
        record = run_record(
            cfg, data, device, dist, ensemble=cfg.ensemble, metrics=metrics,
            uncertainty=uncertainty, test_metrics=test_metrics, finished=True,
        )  # fmt: skip
        record.write(run_dir)
    dist.barrier()
    return RunResult(
        run_dir=run_dir,
        checkpoint=best_path,
        best_epoch=results[0].best_epoch,
        best_val_mse=held_mse if data.val_idx else float(np.nan),
        history=[],
        test_metrics=test_metrics,
        resumed_from_epoch=min(r.resumed_from_epoch for r in results),
        members=results,
    )
