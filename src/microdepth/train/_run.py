"""`TrainingRun`: the owner of one training run, one method per stage.

A run holds its resolved `TrainConfig`, this process's place in a
distributed run (`Dist`) and device, the data (`RunData`), what the epochs
change (`Fit`) and the best epoch's weights, kept in memory (`BestModel`).
`TrainingRun.train` runs the stages in turn: `prepare_data`,
`build_or_resume`, `fit` and `finish`. An ensemble run trains its members,
each a run of its own on the ensemble's data, and then finishes as one model
with the same `finish`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth.data import FrameDataset, Preprocessing
from microdepth.models import DeepEnsemble, DepthRegressor
from microdepth.simulate import simulate_dataset
from microdepth.train._config import TrainConfig
from microdepth.train._epochs import (
    BestModel,
    calibrate_and_test,
    epoch_line,
    keep_best,
    run_record,
    save_epoch,
    selection_metrics,
    train_epoch,
    validate,
)
from microdepth.train._recipe import Recipe, camera_noise, make_optimizer
from microdepth.train._record import TrainRecord
from microdepth.train._regime import Clock, Regime, make_regime, standardised_cache
from microdepth.train._setup import (
    Dist,
    RunData,
    Saved,
    replace_earlier_run,
    run_device,
    saved_run,
    setup_data,
)
from microdepth.train._stages import (
    Fit,
    checkpoint_meta,
    distribute,
    make_model,
    prepare_physics,
    resume_fit,
    train_loader,
)


@dataclass
class RunResult:
    """What `microdepth.train.train` produced."""

    run_dir: Path
    checkpoint: Path
    best_epoch: int
    best_val_mse: float
    history: list[dict[str, float]] = field(default_factory=list)
    test_metrics: dict[str, Any] = field(default_factory=dict)
    resumed_from_epoch: int = 0
    members: list[RunResult] = field(default_factory=list)


@dataclass
class TrainingRun:
    """One training run into ``cfg.out``: a single model, or an ensemble of members.

    Made by `open`; ``seed`` is the config's `TrainConfig.member_seed`,
    ``config`` its `TrainConfig.to_dict` (as the checkpoints and
    ``run.json`` record it) and ``saved`` the last finished epoch to resume
    (`saved_run`). ``members``: the finished members of an ensemble run, with
    their best weights.
    """

    cfg: TrainConfig
    dist: Dist
    device: torch.device
    seed: int
    config: dict[str, Any]
    saved: Saved | None = None
    clock: Clock = time.perf_counter
    data: RunData | None = None
    fit_state: Fit | None = None
    best: BestModel | None = None
    members: list[tuple[RunResult, BestModel]] = field(default_factory=list)

    @classmethod
    def open(
        cls,
        cfg: TrainConfig,
        dist: Dist,
        clock: Clock = time.perf_counter,
        *,
        data: RunData | None = None,
    ) -> TrainingRun:
        """The run ``cfg`` (resolved) describes, with the run in ``cfg.out`` to resume.

        ``data``: the dataset set up already (an ensemble's members share it).

        Raises
        ------
        ConfigError
            A time budget under torchrun, a global batch that does not
            divide over the processes, or a run in ``cfg.out`` started with
            other settings (`saved_run`; nothing is changed then).
        """
        saved = None
        if cfg.ensemble == 1:
            if cfg.time_limit_min is not None and dist.world > 1:
                raise ConfigError("--time-limit trains in one process; leave it out under torchrun")
            if cfg.batch_size % dist.world:
                raise ConfigError(
                    f"batch_size {cfg.batch_size} is the global batch and must divide evenly "
                    f"over {dist.world} processes"
                )
            saved = saved_run(cfg)
        device = run_device(cfg.device, dist)
        return cls(cfg, dist, device, cfg.member_seed, cfg.to_dict(), saved, clock, data)

    @property
    def run_dir(self) -> Path:
        return Path(self.cfg.out)

    @property
    def recipe(self) -> Recipe:
        """The recipe the run follows (its fine-tuning form for a checkpoint start)."""
        return self.cfg.recipe_settings

    @property
    def progress(self) -> bool:
        """Whether this process shows progress (the main one, when asked)."""
        return self.cfg.progress and self.dist.main

    @property
    def amp(self) -> bool:
        """Mixed precision: asked for, on CUDA."""
        return self.cfg.amp and self.device.type == "cuda"

    def train(self) -> RunResult:
        """Run every stage; an ensemble trains its members first (`train_members`)."""
        if self.cfg.ensemble > 1:
            self.train_members()
            return self.finish()
        self.prepare_data()
        self.build_or_resume()
        # the run folder is made over only once the inputs (data, weights) were read
        replace_earlier_run(self.run_dir, self.dist, resume=self.cfg.resume)
        if self.saved is not None and self.dist.main:
            print(f"resuming {self.run_dir} after epoch {self._done()}", file=sys.stderr)
        self.fit()
        return self.finish()

    # ------------------------------------------------------------------ data
    def dataset_path(self) -> Path:
        """The dataset of the run: ``cfg.data``, or frames simulated into ``<out>/simulated``."""
        cfg = self.cfg
        if cfg.data is not None:
            return Path(cfg.data)
        target = self.run_dir / "simulated"
        if self.dist.main and not (target / "labels.txt").is_file():
            kwargs: dict[str, Any] = {"n": cfg.simulate_n, "seed": cfg.seed}
            if cfg.simulate_robot:
                kwargs["robot"] = cfg.simulate_robot
            simulate_dataset(target, **kwargs)
        self.dist.barrier()
        return target.absolute()

    def prepare_data(self) -> RunData:
        """The data stage (`setup_data`), once: the dataset, its split, how frames are prepared."""
        if self.data is None:
            cfg = self.cfg
            assert cfg.image_size is not None, "a resolved TrainConfig names its image size"
            self.data = setup_data(
                self.dataset_path(),
                Preprocessing(cfg.preprocess, cfg.roi_size, cfg.image_size),
                z_step_um=cfg.z_step_um,
                split=cfg.split,
                fractions=cfg.fractions,
                fraction=cfg.fraction,
                seed=cfg.seed,
                batch_size=cfg.batch_size,
            )
        return self.data

    # ----------------------------------------------------------------- build
    def build_or_resume(self) -> Fit:
        """The model and optimizer: the saved epoch's, or fresh ones with their physics
        statistics fitted on the training frames.

        The model is drawn from torch's global RNG, seeded here with
        ``seed`` (`microdepth.train.train` forks that RNG for the run). A
        resumed run also takes its best model so far from ``model.safetensors``.
        """
        cfg, data = self.cfg, self.prepare_data()
        torch.manual_seed(self.seed)
        model = make_model(cfg)
        meta = checkpoint_meta(
            model, data, config=self.config, z_step_um=cfg.z_step_um, weights=cfg.weights
        )
        model.to(self.device)
        assert cfg.lr is not None and cfg.weight_decay is not None
        optimizer = make_optimizer(model, self.recipe, lr=cfg.lr, weight_decay=cfg.weight_decay)
        fit = Fit(model, optimizer, meta, gaussian_loss=cfg.gaussian_loss)
        prepare_physics(
            fit, data, self.recipe, fresh=self.saved is None, batch_size=cfg.batch_size,
            device=self.device, progress=self.progress, warm=cfg.start_checkpoint() is not None,
        )  # fmt: skip
        if self.saved is not None:
            resume_fit(fit, self.saved, data, run_dir=self.run_dir)
            best_file = self.run_dir / ckpt.MODEL_FILE
            if best_file.is_file():
                self.best = BestModel(*ckpt.read_checkpoint(best_file))
        self.fit_state = fit
        return fit

    def _fit(self) -> Fit:
        assert self.fit_state is not None, "build_or_resume comes first"
        return self.fit_state

    def _done(self) -> str:
        """``"3/20"``, or ``"3 (4.2 of 10 min used)"`` for a run with a time budget."""
        cfg, fit = self.cfg, self._fit()
        done = f"{fit.start_epoch}" + ("" if cfg.epochs is None else f"/{cfg.epochs}")
        if cfg.time_limit_min is None:
            return done
        return f"{done} ({fit.elapsed_s / 60:.3g} of {cfg.time_limit_min:g} min used)"

    # ------------------------------------------------------------------- fit
    def fit(self) -> Fit:
        """The epochs after ``start_epoch``: train, validate, keep the best, save, in turn.

        Until ``cfg.epochs`` are done or the time budget is spent (then the
        epoch under way ends early and is validated like the others).
        """
        cfg, data, fit = self.cfg, self.prepare_data(), self._fit()
        net = distribute(fit.model, self.device, self.dist)
        loader, sampler = train_loader(
            data.dataset(data.train_idx), self.dist, batch_size=cfg.batch_size, seed=self.seed,
            num_workers=cfg.num_workers, indexed=fit.physics_raw is not None,
        )  # fmt: skip
        regime = self._regime(len(loader))
        val_ds = data.dataset(data.val_idx) if data.val_idx else None
        scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        record = self.record()
        regime.start_budget(fit.elapsed_s)
        epoch = fit.start_epoch
        try:
            while (cfg.epochs is None or epoch < cfg.epochs) and not regime.spent():
                sampler.set_epoch(epoch)
                self._epoch(epoch, net, loader, regime, scaler, val_ds, record)
                epoch += 1
        except KeyboardInterrupt:
            self._say_interrupted()
            raise
        return fit

    def _regime(self, steps_per_epoch: int) -> Regime:
        """The recipe's `Regime` of the run, restored to ``start_epoch`` on a resume."""
        cfg, data, fit, recipe = self.cfg, self.prepare_data(), self._fit(), self.recipe
        # A resumed optimizer holds the last scheduled rate; the schedule's base is the run's.
        for group in fit.optimizer.param_groups:
            group["lr"] = cfg.lr
        augment = None
        if recipe.augment is not None:
            augment = recipe.augment.config(*camera_noise(data.preprocessing))
        regime = make_regime(
            recipe, fit.model, fit.optimizer, data.train_depths, epochs=cfg.epochs,
            time_limit_min=cfg.time_limit_min, steps_per_epoch=steps_per_epoch,
            augment=augment, clock=self.clock,
        )  # fmt: skip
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

    def _epoch(
        self,
        epoch: int,
        net: nn.Module,
        loader: DataLoader[Any],
        regime: Regime,
        scaler: torch.amp.GradScaler,
        val_ds: FrameDataset | None,
        record: TrainRecord,
    ) -> None:
        """Epoch ``epoch`` (0-based): one pass, its validation, the best kept, the files."""
        cfg, fit = self.cfg, self._fit()
        t0 = time.perf_counter()
        regime.start_epoch(epoch, self.seed)
        total = "" if cfg.epochs is None else f"/{cfg.epochs}"
        budget = f" of {cfg.time_limit_min:g} min" if cfg.time_limit_min is not None else ""
        trained = train_epoch(
            net, loader, fit, scaler, regime, device=self.device, amp=self.amp,
            desc=f"epoch {epoch + 1}{total}{budget}", progress=self.progress,
        )  # fmt: skip
        deployed = regime.deployed(fit.model)
        scores = validate(
            fit, val_ds, trained, batch_size=cfg.batch_size, device=self.device, amp=self.amp,
            model=deployed,
        )  # fmt: skip
        entry = {"epoch": epoch + 1, **trained, **scores}
        entry["seconds"] = time.perf_counter() - t0
        fit.history.append(entry)
        improved = entry[fit.selection] < fit.best_val
        if improved:
            fit.best_val, fit.best_epoch = entry[fit.selection], epoch + 1
            self.best = keep_best(fit, epoch + 1, deployed)
        fit.elapsed_s = regime.elapsed()
        if self.dist.main:
            save_epoch(
                fit, epoch + 1, self.best if improved else None, self.run_dir, record,
                extra=regime.ema_tensors(),
            )  # fmt: skip
            if self.progress:
                tqdm.write(epoch_line(epoch + 1, cfg.epochs, entry, improved), file=sys.stderr)
        self.dist.barrier()

    def _say_interrupted(self) -> None:
        if not self.dist.main:
            return
        cfg, fit = self.cfg, self._fit()
        left = ""
        if cfg.time_limit_min is not None:
            left = f" with the {max(cfg.time_limit_min - fit.elapsed_s / 60, 0):.3g} min left"
        print(
            f"interrupted; epochs finished so far are kept in {self.run_dir / ckpt.LAST_FILE}. "
            f"Run the same command again to resume{left}",
            file=sys.stderr,
        )

    def record(self, **extra: Any) -> TrainRecord:
        """The run's `TrainRecord` (`run_record`) with ``extra`` fields."""
        return run_record(
            self.config, self.recipe, self.prepare_data(), self.device, self.dist, **extra
        )

    # -------------------------------------------------------------- ensemble
    def train_members(self) -> None:
        """Train the ensemble's members into ``<out>/member<k>`` on the ensemble's data.

        Member ``k`` is a run of its own (resumable on its own) with seed
        ``seed + k``; its result and best weights are kept in ``members``.
        """
        cfg, data = self.cfg, self.prepare_data()
        for k in range(cfg.ensemble):
            member = dataclasses.replace(
                cfg,
                out=str(self.run_dir / f"member{k}"),
                data=str(data.path),
                ensemble=1,
                init_seed=self.seed + k,
            )
            if cfg.progress and self.dist.main:
                print(f"ensemble member {k + 1}/{cfg.ensemble}: {member.out}", file=sys.stderr)
            run = TrainingRun.open(member, self.dist, self.clock, data=data)
            result = run.train()
            self.members.append((result, run.best_model()))

    # ---------------------------------------------------------------- finish
    def best_model(self) -> BestModel:
        """The best epoch's weights; read from ``model.safetensors`` only when no
        epoch of this run has been kept (it then says why it cannot be read)."""
        if self.best is None:
            self.best = BestModel(*ckpt.read_checkpoint(self.run_dir / ckpt.MODEL_FILE))
        return self.best

    def _final_model(self) -> DepthRegressor:
        """The model to calibrate and test: the best one, or the members' as a `DeepEnsemble`."""
        if not self.members:
            best = self.best_model()
            return ckpt.rebuild_model(best.tensors, best.meta.model, source=self.run_dir)
        return DeepEnsemble(
            [ckpt.rebuild_model(b.tensors, b.meta.model, source=r.run_dir) for r, b in self.members]
        )

    def _final_metrics(self, held_mse: float) -> ckpt.RunMetrics:
        """The run's metrics: the best epoch's, or the ensemble's on the held-out frames."""
        if not self.members:
            return selection_metrics(self._fit())
        first, best = self.members[0]
        return ckpt.RunMetrics(
            best_epoch=first.best_epoch,
            best_val_mse=held_mse if self.prepare_data().val_idx else None,
            selection=best.meta.metrics.selection if best.meta.metrics else "val_mse",
            members=tuple(
                ckpt.EnsembleMember(str(r.run_dir), self.seed + k, r.best_epoch, r.best_val_mse)
                for k, (r, _) in enumerate(self.members)
            ),
        )

    def _final_checkpoint(
        self, model: DepthRegressor, metrics: ckpt.RunMetrics
    ) -> tuple[dict[str, torch.Tensor], ckpt.CheckpointMeta]:
        """Tensors and metadata of the final ``model.safetensors`` (uncertainty not yet set)."""
        if not self.members:
            best = self.best_model()
            return best.tensors, best.meta
        first = self.members[0][1].meta
        meta = first.replace(
            model=ckpt.ModelSpec.of(model), metrics=metrics, epoch=None, config=self.config
        )
        return ckpt.model_tensors(model), meta

    def finish(self) -> RunResult:
        """Calibrate the sigma on the validation split, test the best model (an ensemble's
        members together) and write its checkpoint and the finished ``run.json``."""
        cfg, data, dist = self.cfg, self.prepare_data(), self.dist
        dist.barrier()
        model = self._final_model().to(self.device)
        uncertainty, test_metrics, held_mse = calibrate_and_test(
            model, data, batch_size=cfg.batch_size, device=self.device
        )
        metrics = self._final_metrics(held_mse)
        tensors, meta = self._final_checkpoint(model, metrics)
        best_path = self.run_dir / ckpt.MODEL_FILE
        if dist.main:
            ckpt.write_checkpoint(best_path, tensors, meta.replace(uncertainty=uncertainty))
            ensemble = {"ensemble": cfg.ensemble} if self.members else {}
            self.record(metrics=metrics, uncertainty=uncertainty, test_metrics=test_metrics,
                        finished=True, **ensemble).write(self.run_dir)  # fmt: skip
        dist.barrier()
        if self.members:
            results = [r for r, _ in self.members]
            return RunResult(
                self.run_dir, best_path, results[0].best_epoch,
                held_mse if data.val_idx else float("nan"), [], test_metrics,
                min(r.resumed_from_epoch for r in results), members=results,
            )  # fmt: skip
        fit, best_val = self._fit(), metrics.best_val_mse
        return RunResult(
            self.run_dir, best_path, fit.best_epoch,
            float("nan") if best_val is None else best_val, fit.history, test_metrics,
            fit.start_epoch,
        )  # fmt: skip
