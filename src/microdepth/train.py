"""Training: fit a depth regressor on a dataset, with checkpoints, resume and DDP.

`train` takes a `TrainConfig` and returns a `RunResult`; the command line only
builds the config. The recipe defaults are the paper's: Adam, learning rate
1e-3, 20 epochs, MSE loss, batch 16, and the model of the epoch with the
lowest validation MSE is kept.

A run folder holds

``model.safetensors``
    the best model so far (self-contained: architecture, grid, physics
    statistics, preprocessing, metrics; see `microdepth._checkpoint`);
``last.safetensors``
    the last finished epoch with the optimizer state, for resuming;
``run.json``
    the final config, the split, seed, library versions, device, per-epoch
    history and the test-split metrics of the best model.

Uncertainty: ``head="gaussian"`` trains a mean and a log-variance with the
Gaussian negative log-likelihood and keeps the epoch of lowest validation
NLL; ``ensemble=K`` trains K members (initialisation and shuffling seeds
``seed``, ``seed + 1``, ...; one split) into ``member<k>/`` and writes them
as one checkpoint. After training the sigma is calibrated on the validation
split (`fit_uncertainty`) and the record stored in the checkpoint, together
with the training depth range, so a prediction can be refused outside it.

Every file is written atomically (a temporary file, then ``os.replace``), so
an interruption (Ctrl-C, a kill, a lost node) at any moment leaves the last
finished epoch intact; running the same command again resumes after it.

Distributed data parallel: launch with ``torchrun --nproc-per-node N
-m microdepth train ...``. ``batch_size`` is the *global* batch, split
evenly over the processes, and the shuffling is identical to a one-process
run, so N processes take the same optimisation steps as one (BatchNorm
statistics aside: they are per process unless CUDA SyncBatchNorm is used,
which this module switches on for multi-GPU runs).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed
import yaml
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.calibration import calibrated_sigma, fit_uncertainty
from microdepth.cost import versions
from microdepth.data import Split, frame_dataset, split_indices, training_subset
from microdepth.inference import autocast, predict_distribution
from microdepth.io import atomic_write_text, read_dataset, to_gray
from microdepth.metrics import gaussian_nll_um, held_out_metrics
from microdepth.models import (
    HEADS,
    DeepEnsemble,
    DepthRegressor,
    create_model,
    model_spec,
    resolve_model_name,
)
from microdepth.quality import assess_frame
from microdepth.simulate import simulate_dataset

__all__ = [
    "RunResult",
    "TrainConfig",
    "gaussian_nll",
    "load_config",
    "robot_span_px",
    "train",
]

RUN_FILE = "run.json"
#: Field metadata marking a `TrainConfig` setting that changes what the epochs compute.
_SAME_RUN = {"same_run": True}


@dataclass
class TrainConfig:
    """Everything that defines a training run.

    Attributes
    ----------
    out : str
        Run folder (created; an existing run there is resumed when ``resume``).
    data : str or None
        Dataset path for `microdepth.io.read_dataset`; None simulates
        ``simulate_n`` frames of ``simulate_robot`` into ``<out>/simulated``.
    z_step_um : float or None
        z step of a TIFF z-stack whose metadata gives none (`read_dataset`).
    model, grid, weights
        `create_model` name; physics grid (``"adaptive"`` or ``"uniform:N"``,
        used by physics models only); ``"none"``, ``"imagenet"`` (local
        torch cache only) or a weights file.
    epochs, batch_size, lr, weight_decay
        Adam with a constant learning rate; ``batch_size`` is global.
    image_size, preprocess, roi_size
        Network input side; whether frames go through
        `microdepth.preprocess.preprocess_frame` (ROI crop around the robot).
    split, fractions, fraction, seed
        ``"random"`` or ``"blocked"`` split with train/val/test fractions;
        the share of the training split used (data-size study); one seed for
        split, initialisation and shuffling.
    head, ensemble, init_seed
        Output head (``"point"``: MSE; ``"gaussian"``: mean and log-variance,
        Gaussian NLL); number of ensemble members (1: a single model);
        seed of initialisation and shuffling when it should differ from
        ``seed`` (ensemble members; the split always follows ``seed``).
    device, amp
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``; mixed
        precision on CUDA.
    """

    out: str = "runs/train"
    data: str | None = field(default=None, metadata=_SAME_RUN)
    z_step_um: float | None = field(default=None, metadata=_SAME_RUN)
    model: str = field(default="physics-resnet50", metadata=_SAME_RUN)
    grid: str = field(default="adaptive", metadata=_SAME_RUN)
    weights: str = field(default="none", metadata=_SAME_RUN)
    epochs: int = 20
    batch_size: int = field(default=16, metadata=_SAME_RUN)
    lr: float = field(default=1e-3, metadata=_SAME_RUN)
    weight_decay: float = field(default=0.0, metadata=_SAME_RUN)
    image_size: int = field(default=224, metadata=_SAME_RUN)
    preprocess: bool = field(default=True, metadata=_SAME_RUN)
    roi_size: int = field(default=256, metadata=_SAME_RUN)
    split: str = field(default="random", metadata=_SAME_RUN)
    fractions: tuple[float, float, float] = field(default=(0.9, 0.05, 0.05), metadata=_SAME_RUN)
    fraction: float = field(default=1.0, metadata=_SAME_RUN)
    seed: int = field(default=42, metadata=_SAME_RUN)
    head: str = field(default="point", metadata=_SAME_RUN)
    ensemble: int = field(default=1, metadata=_SAME_RUN)
    init_seed: int | None = field(default=None, metadata=_SAME_RUN)
    device: str = "auto"
    amp: bool = field(default=False, metadata=_SAME_RUN)
    num_workers: int = 0
    simulate_robot: str | None = field(default=None, metadata=_SAME_RUN)
    simulate_n: int = field(default=256, metadata=_SAME_RUN)
    resume: bool = True
    progress: bool = True

    def identity(self) -> dict[str, Any]:
        """The settings that change what the epochs compute, JSON-ready.

        A run may be resumed only with the same identity (`IDENTITY_FIELDS`):
        the fields marked ``same_run`` in their metadata. ``data`` is the
        absolute path. Fields a run can change between epochs (``out``,
        ``epochs``, ``device``, ``num_workers``, ``resume``, ``progress``)
        are not part of it.
        """
        values = self.to_dict()
        ident = {name: values[name] for name in IDENTITY_FIELDS}
        if ident["data"] is not None:
            ident["data"] = os.path.realpath(ident["data"])
        return ident

    def validate(self) -> None:
        """Raise `ConfigError` naming the first option outside its range."""
        resolve_model_name(self.model)
        checks = [
            (self.epochs >= 1, "epochs", "at least 1", self.epochs),
            (self.batch_size >= 1, "batch_size", "at least 1", self.batch_size),
            (self.lr > 0 and math.isfinite(self.lr), "lr", "a positive number", self.lr),
            (self.weight_decay >= 0, "weight_decay", "0 or more", self.weight_decay),
            (self.image_size >= 16, "image_size", "at least 16", self.image_size),
            (self.roi_size >= 16, "roi_size", "at least 16", self.roi_size),
            (self.split in ("random", "blocked"), "split", "'random' or 'blocked'", self.split),
            (0 < self.fraction <= 1, "fraction", "in (0, 1]", self.fraction),
            (self.device in ("auto", "cpu", "cuda"), "device", "auto, cpu or cuda", self.device),
            (self.simulate_n >= 2, "simulate_n", "at least 2", self.simulate_n),
            (self.num_workers >= 0, "num_workers", "0 or more", self.num_workers),
            (self.head in HEADS, "head", " or ".join(HEADS), self.head),
            (self.ensemble >= 1, "ensemble", "at least 1 member", self.ensemble),
        ]
        for ok, name, expected, got in checks:
            if not ok:
                raise ConfigError(f"{name} must be {expected}, got {got!r}")
        fr = tuple(float(f) for f in self.fractions)
        if len(fr) != 3 or min(fr) < 0 or fr[0] <= 0 or abs(sum(fr) - 1) > 1e-6:
            raise ConfigError(
                f"fractions must be three shares (train, val, test) summing to 1, got {fr}"
            )
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device 'cuda' requested but CUDA is not available here")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["fractions"] = list(self.fractions)
        return d

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: object = "config") -> TrainConfig:
        """Build from a mapping (a parsed YAML file, say); unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(values) - names)
        if bad:
            raise ConfigError(f"{source}: unknown option(s) {bad}; valid: {sorted(names)}")
        values = dict(values)
        if "fractions" in values:
            values["fractions"] = tuple(values["fractions"])
        return cls(**values)


#: `TrainConfig` fields that must match for a run to be resumed (see `TrainConfig.identity`).
IDENTITY_FIELDS = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("same_run")
)


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML config file into a dict of `TrainConfig` options (``-`` or ``_`` keys)."""
    p = Path(path)
    try:
        values = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"{p}: expected a mapping of option: value, got {type(values).__name__}")
    return {str(k).replace("-", "_"): v for k, v in values.items()}


@dataclass
class RunResult:
    """What `train` produced."""

    run_dir: Path
    checkpoint: Path
    best_epoch: int
    best_val_mse: float
    history: list[dict[str, float]] = field(default_factory=list)
    test_metrics: dict[str, Any] = field(default_factory=dict)
    resumed_from_epoch: int = 0
    members: list[RunResult] = field(default_factory=list)


# ----------------------------------------------------------------------------
# distributed helpers
# ----------------------------------------------------------------------------
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    owns_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def _init_distributed(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    owns = False
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
        owns = True
    return _Dist(
        rank=torch.distributed.get_rank(),
        world=torch.distributed.get_world_size(),
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        owns_group=owns,
    )


def _device(cfg: TrainConfig, dist: _Dist) -> torch.device:
    kind = cfg.device
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        torch.cuda.set_device(dist.local_rank)
        return torch.device("cuda", dist.local_rank)
    return torch.device("cpu")


# ----------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------
def _dataset_path(cfg: TrainConfig, dist: _Dist) -> Path:
    if cfg.data is not None:
        return Path(cfg.data)
    target = Path(cfg.out) / "simulated"
    if dist.main and not (target / "labels.txt").is_file():
        kwargs: dict[str, Any] = {"n": cfg.simulate_n, "seed": cfg.seed}
        if cfg.simulate_robot:
            kwargs["robot"] = cfg.simulate_robot
        simulate_dataset(target, **kwargs)
    dist.barrier()
    return target


def _indices(values: Any) -> list[int]:
    return [int(i) for i in np.asarray(values).ravel()]


def gaussian_nll(mean: torch.Tensor, log_var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood, ``0.5 (log_var + (y - mu)^2 / exp(log_var))``.

    The constant ``0.5 log(2 pi)`` is left out (it moves no gradient).
    """
    return 0.5 * torch.mean(log_var + (target - mean) ** 2 * torch.exp(-log_var))


# ----------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------


def _model_meta(model: DepthRegressor, cfg: TrainConfig) -> dict[str, Any]:
    return {
        "model": model_spec(model),
        "grid": getattr(model, "grid", None),
        "preprocess": {
            "enabled": cfg.preprocess,
            "roi_size": cfg.roi_size,
            "image_size": cfg.image_size,
        },
        "weights_init": getattr(model, "weights_source", cfg.weights),
        "versions": versions(),
    }


def _check_resumable(last: Path, saved: dict[str, Any], cfg: TrainConfig) -> None:
    """Refuse to resume the run saved in ``last`` with settings of another identity."""
    # Runs written before an option existed ran with its default.
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    before = TrainConfig.from_dict({k: v for k, v in saved.items() if k in known}).identity()
    now = cfg.identity()
    diff = [k for k in IDENTITY_FIELDS if before[k] != now[k]]
    if diff:
        pairs = ", ".join(f"{k}: {before[k]!r} -> {now[k]!r}" for k in diff)
        raise ConfigError(
            f"{last}: the run in {cfg.out} was started with other settings ({pairs}); "
            "use another --out, --no-resume to start it over, or the same settings"
        )


def _write_json(path: Path, record: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")


# ----------------------------------------------------------------------------
# the run
# ----------------------------------------------------------------------------
def _make_model(cfg: TrainConfig) -> DepthRegressor:
    kwargs: dict[str, Any] = {"image_size": cfg.image_size}
    name = resolve_model_name(cfg.model)
    if name.startswith("physics"):
        kwargs["grid"] = cfg.grid
    if cfg.weights.lower() != "none":
        kwargs["weights"] = cfg.weights
    if cfg.head != "point":
        kwargs["head"] = cfg.head
    return create_model(name, **kwargs)


def _fit_physics(
    model: DepthRegressor, dataset: Any, *, batch_size: int, device: torch.device, progress: bool
) -> None:
    """Fit the physics branch's log1p standardisation on the training frames."""
    physics = getattr(model, "physics", None)
    if physics is None:
        return
    raws = []
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    with torch.no_grad():
        for images, _ in tqdm(loader, desc="physics statistics", disable=not progress, leave=False):
            raws.append(physics.raw_features(images.to(device)).float().cpu())
    physics.fit_normalisation(torch.cat(raws))


def robot_span_px(index: Any, indices: Sequence[int], *, max_frames: int = 200) -> float | None:
    """The most room one robot takes in a dataset's raw frames, frame pixels.

    The 99th percentile of `microdepth.quality.FrameQuality.span_px` over up
    to ``max_frames`` frames spread evenly over ``indices``, plus 10 %. The
    checkpoint keeps it so that a robot seen as separate spots at some depth
    is not refused as ``multiple`` (`microdepth.quality.assess_frame`).
    None when no frame shows a robot.
    """
    idx = np.asarray(indices, np.int64)
    if idx.size > max_frames:
        idx = idx[np.linspace(0, idx.size - 1, max_frames).round().astype(np.int64)]
    spans = []
    for i in idx:
        span = assess_frame(to_gray(index.load(int(i)))).span_px
        if span is not None:
            spans.append(span)
    if not spans:
        return None
    return float(1.1 * np.percentile(spans, 99))


def train(config: TrainConfig) -> RunResult:
    """Train a model as ``config`` says; resume the run in ``config.out`` if there is one.

    With ``config.ensemble = K > 1``, K members are trained one after the
    other into ``<out>/member<k>`` (each resumable on its own) and written
    as one ensemble checkpoint ``<out>/model.safetensors``.

    Returns
    -------
    RunResult
        Paths, best epoch and validation MSE, history and test metrics
        (with sigma calibration and sign errors; see
        `microdepth.evaluate.uncertainty_metrics`).

    Raises
    ------
    ConfigError
        Options out of range, or an existing run started with other settings.
    InputError
        A dataset with fewer training frames than one batch, or an unreadable one.
    """
    cfg = config
    cfg.validate()
    want_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    dist = _init_distributed("cuda" if want_cuda else "cpu")
    try:
        if cfg.ensemble > 1:
            return _train_ensemble(cfg, dist)
        return _train_one(cfg, dist)
    finally:
        if dist.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _train_one(cfg: TrainConfig, dist: _Dist) -> RunResult:
    device = _device(cfg, dist)
    if cfg.batch_size % dist.world:
        raise ConfigError(
            f"batch_size {cfg.batch_size} is the global batch and must divide evenly over "
            f"{dist.world} processes"
        )
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    progress = cfg.progress and dist.main
    gaussian = cfg.head == "gaussian"
    init_seed = cfg.seed if cfg.init_seed is None else cfg.init_seed

    data_path = _dataset_path(cfg, dist)
    index = read_dataset(data_path, z_step_um=cfg.z_step_um)
    split = split_indices(index, method=cfg.split, fractions=cfg.fractions, seed=cfg.seed)
    train_idx = _indices(training_subset(split, cfg.fraction, seed=cfg.seed))
    val_idx, test_idx = _indices(split.val), _indices(split.test)
    if len(train_idx) < cfg.batch_size:
        raise InputError(
            f"{data_path}: {len(train_idx)} training frame(s) after the split "
            f"(of {len(index.depth_um)} in all), fewer than one batch of {cfg.batch_size}; "
            "add frames or lower --batch-size"
        )
    train_depths = np.asarray(index.depth_um, np.float64)[train_idx]

    torch.manual_seed(init_seed)
    model = _make_model(cfg)
    meta = {
        **_model_meta(model, cfg),
        "data": str(data_path),
        "z_step_um": cfg.z_step_um,
        "split": split.to_dict(),
        "depth_range_um": [float(train_depths.min()), float(train_depths.max())],
        "robot_span_px": robot_span_px(index, train_idx),
    }
    train_ds = frame_dataset(index, train_idx, meta)
    val_ds = frame_dataset(index, val_idx, meta) if val_idx else None
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    history: list[dict[str, float]] = []
    start_epoch, best_epoch, best_val = 0, 0, math.inf
    last_path, best_path = run_dir / ckpt.LAST_FILE, run_dir / ckpt.MODEL_FILE
    if cfg.resume and last_path.is_file():
        tensors, saved = ckpt.read_checkpoint(last_path)
        _check_resumable(last_path, saved["config"], cfg)
        ckpt.load_model_state(model, tensors, source=last_path)
        ckpt.load_optimizer_state(optimizer, tensors, saved["optimizer"], source=last_path)
        history = list(saved["history"])
        start_epoch, best_epoch, best_val = saved["epoch"], saved["best_epoch"], saved["best_val"]
        if dist.main:
            print(f"resuming {run_dir} after epoch {start_epoch}/{cfg.epochs}", file=sys.stderr)
    else:
        _fit_physics(model, train_ds, batch_size=cfg.batch_size, device=device, progress=progress)
        # Start the output at the mean training depth rather than 0 um (and a
        # Gaussian head's variance at the depths' variance), so the first
        # epochs are not spent learning the offset.
        head = model.head
        if isinstance(head, nn.Linear) and head.bias is not None:
            with torch.no_grad():
                head.bias[0] = float(np.mean(train_depths))
                if gaussian:
                    head.bias[1] = math.log(max(float(np.var(train_depths)), 1e-6))
    resumed_from = start_epoch

    net: nn.Module = model
    if dist.world > 1:
        if device.type == "cuda":
            net = nn.SyncBatchNorm.convert_sync_batchnorm(model)
        net = nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None
        )
    # A one-process run uses the same sampler (one replica) so that N processes
    # see, batch for batch, the frames one process would.
    sampler: DistributedSampler[Any] = DistributedSampler(
        train_ds, num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=init_seed
    )
    loader = DataLoader(
        train_ds,
        batch_size=cfg.batch_size // dist.world,
        sampler=sampler,
        num_workers=cfg.num_workers,
        drop_last=False,
    )
    use_amp = cfg.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    loss_fn = nn.MSELoss()
    selection = "val_nll" if gaussian else "val_mse"
    record = {
        "config": cfg.to_dict(),
        "data": str(data_path),
        "n_frames": len(index.depth_um),
        "split": split.to_dict(),
        "n_train": len(train_idx),
        "n_val": len(val_idx),
        "n_test": len(test_idx),
        "depth_range_um": meta["depth_range_um"],
        "selection": selection,
        "device": str(device),
        "world_size": dist.world,
        "versions": versions(),
        "threads": torch.get_num_threads(),
    }

    try:
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            net.train()
            total, total_mse, count = 0.0, 0.0, 0
            bar = tqdm(
                loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress, leave=False
            )
            for images, depth in bar:
                images = images.to(device, non_blocking=True)
                depth = depth.to(device, dtype=torch.float32, non_blocking=True)
                optimizer.zero_grad(set_to_none=True)
                with autocast(device, use_amp):
                    out = net(images, return_log_var=True) if gaussian else net(images)
                if gaussian:
                    pred, log_var = out[0].float(), out[1].float()
                    loss = gaussian_nll(pred, log_var, depth)
                else:
                    pred = out.float()
                    loss = loss_fn(pred, depth)
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
                total += float(loss.detach()) * len(depth)
                total_mse += float(torch.mean((pred.detach() - depth) ** 2)) * len(depth)
                count += len(depth)
                bar.set_postfix(loss=f"{total / count:.4g}")
            train_mse = total_mse / max(count, 1)
            entry = {"epoch": epoch + 1, "train_mse": train_mse}
            if gaussian:
                entry["train_nll"] = total / max(count, 1)
            if val_ds is not None:
                pv, sv, tv = predict_distribution(
                    model, val_ds, batch_size=cfg.batch_size, device=device, amp=use_amp
                )
                entry["val_mse"] = float(np.mean((pv - tv) ** 2))
                if gaussian:
                    entry["val_nll"] = gaussian_nll_um(pv, sv, tv)
            else:  # no validation split: select on the training loss
                entry["val_mse"] = train_mse
                if gaussian:
                    entry["val_nll"] = entry["train_nll"]
            entry["seconds"] = time.perf_counter() - t0
            history.append(entry)
            score = entry[selection]
            improved = score < best_val
            if improved:
                best_val, best_epoch = score, epoch + 1
            if dist.main:
                metrics = _selection_metrics(history, best_epoch, selection)
                if improved:
                    ckpt.write_checkpoint(
                        best_path,
                        ckpt.model_tensors(model),
                        {**meta, "metrics": metrics, "epoch": epoch + 1, "config": cfg.to_dict()},
                    )
                opt_tensors, opt_meta = ckpt.optimizer_tensors(optimizer)
                ckpt.write_checkpoint(
                    last_path,
                    {**ckpt.model_tensors(model), **opt_tensors},
                    {
                        **meta,
                        "config": cfg.to_dict(),
                        "optimizer": opt_meta,
                        "history": history,
                        "epoch": epoch + 1,
                        "best_epoch": best_epoch,
                        "best_val": best_val,
                    },
                )
                _write_json(run_dir / RUN_FILE, {**record, **metrics, "finished": False})
                if progress:
                    extra = f", val NLL {entry['val_nll']:.4g}" if gaussian else ""
                    tqdm.write(
                        f"epoch {epoch + 1}/{cfg.epochs}: train MSE {train_mse:.4g}, "
                        f"val MSE {entry['val_mse']:.4g}{extra}{' (best)' if improved else ''}",
                        file=sys.stderr,
                    )
            dist.barrier()
    except KeyboardInterrupt:
        if dist.main:
            print(
                f"interrupted; epochs finished so far are kept in {last_path}. Run the same "
                "command again to resume",
                file=sys.stderr,
            )
        raise

    # Calibrate the sigma on the validation split and test the best model.
    dist.barrier()
    best_model, best_meta = ckpt.load_model(best_path)
    best_model.to(device)
    held_idx, held_name = (val_idx, "val") if val_idx else (train_idx, "train")
    pv, sv, tv = predict_distribution(
        best_model,
        frame_dataset(index, held_idx, meta),
        batch_size=cfg.batch_size,
        device=device,
    )
    uncertainty = fit_uncertainty(best_model, pv, sv, tv, split=held_name)
    best_meta = {**best_meta, "uncertainty": uncertainty}
    test_metrics: dict[str, Any] = {}
    if test_idx:
        pt, st, tt = predict_distribution(
            best_model,
            frame_dataset(index, test_idx, meta),
            batch_size=cfg.batch_size,
            device=device,
        )
        test_metrics = held_out_metrics(pt, calibrated_sigma(st, best_meta), tt)
    metrics = _selection_metrics(history, best_epoch, selection)
    if dist.main:
        tensors, _ = ckpt.read_checkpoint(best_path)
        ckpt.write_checkpoint(best_path, tensors, best_meta)
        _write_json(
            run_dir / RUN_FILE,
            {
                **record,
                **metrics,
                "uncertainty": uncertainty,
                "test_metrics": test_metrics,
                "finished": True,
            },
        )
    dist.barrier()
    return RunResult(
        run_dir=run_dir,
        checkpoint=best_path,
        best_epoch=best_epoch,
        best_val_mse=float(metrics["best_val_mse"]),
        history=history,
        test_metrics=test_metrics,
        resumed_from_epoch=resumed_from,
    )


def _selection_metrics(
    history: list[dict[str, float]], best_epoch: int, selection: str
) -> dict[str, Any]:
    best = history[best_epoch - 1] if best_epoch else {}
    out: dict[str, Any] = {
        "best_epoch": best_epoch,
        "best_val_mse": float(best.get("val_mse", math.inf)),
        "selection": selection,
        "history": history,
    }
    if "val_nll" in best:
        out["best_val_nll"] = float(best["val_nll"])
    return out


def _train_ensemble(cfg: TrainConfig, dist: _Dist) -> RunResult:
    """K members with seeds ``s, s + 1, ...`` on one split, written as one checkpoint."""
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    data_path = _dataset_path(cfg, dist)
    base_seed = cfg.seed if cfg.init_seed is None else cfg.init_seed
    results: list[RunResult] = []
    for k in range(cfg.ensemble):
        member = dataclasses.replace(
            cfg,
            out=str(run_dir / f"member{k}"),
            data=str(data_path),
            ensemble=1,
            init_seed=base_seed + k,
        )
        if cfg.progress and dist.main:
            print(f"ensemble member {k + 1}/{cfg.ensemble}: {member.out}", file=sys.stderr)
        results.append(_train_one(member, dist))

    device = _device(cfg, dist)
    loaded = [ckpt.load_model(r.checkpoint) for r in results]
    ensemble = DeepEnsemble([m for m, _ in loaded]).to(device)
    first_meta = loaded[0][1]
    index = read_dataset(data_path, z_step_um=cfg.z_step_um)
    split = Split.from_dict(first_meta["split"], n=len(index))
    val_idx, test_idx = _indices(split.val), _indices(split.test)
    held_idx, held_name = (val_idx, "val") if val_idx else (_indices(split.train), "train")
    pv, sv, tv = predict_distribution(
        ensemble,
        frame_dataset(index, held_idx, first_meta),
        batch_size=cfg.batch_size,
        device=device,
    )
    uncertainty = fit_uncertainty(ensemble, pv, sv, tv, split=held_name)
    members_info = [
        {
            "run_dir": str(r.run_dir),
            "init_seed": base_seed + k,
            "best_epoch": r.best_epoch,
            "best_val_mse": r.best_val_mse,
        }
        for k, r in enumerate(results)
    ]
    metrics = {
        "best_val_mse": float(np.mean((pv - tv) ** 2)) if held_name == "val" else math.nan,
        "best_epoch": results[0].best_epoch,
        "selection": (first_meta.get("metrics") or {}).get("selection", "val_mse"),
        "members": members_info,
    }
    meta = {
        **{k: v for k, v in first_meta.items() if k not in ("metrics", "epoch")},
        "model": model_spec(ensemble),
        "uncertainty": uncertainty,
        "metrics": metrics,
        "config": cfg.to_dict(),
    }
    test_metrics: dict[str, Any] = {}
    if test_idx:
        pt, st, tt = predict_distribution(
            ensemble,
            frame_dataset(index, test_idx, first_meta),
            batch_size=cfg.batch_size,
            device=device,
        )
        test_metrics = held_out_metrics(pt, calibrated_sigma(st, meta), tt)
    best_path = run_dir / ckpt.MODEL_FILE
    if dist.main:
        ckpt.write_checkpoint(best_path, ckpt.model_tensors(ensemble), meta)
        _write_json(
            run_dir / RUN_FILE,
            {
                "config": cfg.to_dict(),
                "data": str(data_path),
                "n_frames": len(index),
                "split": split.to_dict(),
                "n_train": len(_indices(split.train)),
                "n_val": len(val_idx),
                "n_test": len(test_idx),
                "depth_range_um": first_meta.get("depth_range_um"),
                "ensemble": cfg.ensemble,
                "members": members_info,
                "best_val_mse": metrics["best_val_mse"],
                "uncertainty": uncertainty,
                "test_metrics": test_metrics,
                "versions": versions(),
                "device": str(device),
                "world_size": dist.world,
                "finished": True,
            },
        )
    dist.barrier()
    return RunResult(
        run_dir=run_dir,
        checkpoint=best_path,
        best_epoch=results[0].best_epoch,
        best_val_mse=float(metrics["best_val_mse"]),
        history=[],
        test_metrics=test_metrics,
        resumed_from_epoch=min(r.resumed_from_epoch for r in results),
        members=results,
    )
