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
import platform
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from microdepth import __version__
from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.models import DepthRegressor, create_model, resolve_model_name

__all__ = ["RunResult", "TrainConfig", "load_config", "train"]

RUN_FILE = "run.json"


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
    device, amp
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``; mixed
        precision on CUDA.
    """

    out: str = "runs/train"
    data: str | None = None
    model: str = "physics-resnet50"
    grid: str = "adaptive"
    weights: str = "none"
    epochs: int = 20
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    image_size: int = 224
    preprocess: bool = True
    roi_size: int = 256
    split: str = "random"
    fractions: tuple[float, float, float] = (0.9, 0.05, 0.05)
    fraction: float = 1.0
    seed: int = 42
    device: str = "auto"
    amp: bool = False
    num_workers: int = 0
    simulate_robot: str | None = None
    simulate_n: int = 256
    resume: bool = True
    progress: bool = True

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


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML config file into a dict of `TrainConfig` options (``-`` or ``_`` keys)."""
    import yaml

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
    import torch.distributed as dist

    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
        owns = True
    return _Dist(
        rank=dist.get_rank(),
        world=dist.get_world_size(),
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
        from microdepth.simulate import simulate_dataset

        kwargs: dict[str, Any] = {"n": cfg.simulate_n, "seed": cfg.seed}
        if cfg.simulate_robot:
            kwargs["robot"] = cfg.simulate_robot
        simulate_dataset(target, **kwargs)
    dist.barrier()
    return target


def _indices(values: Any) -> list[int]:
    return [int(i) for i in np.asarray(values).ravel()]


def frame_dataset(index: Any, indices: Any, meta: dict[str, Any]) -> Any:
    """The `microdepth.data.FrameDataset` of ``indices`` prepared as a checkpoint says."""
    from microdepth.data import FrameDataset

    pre = meta["preprocess"]
    return FrameDataset(
        index,
        _indices(indices),
        image_size=int(pre["image_size"]),
        preprocess=bool(pre["enabled"]),
        roi_size=int(pre["roi_size"]),
        cache=True,
    )


def predict_arrays(
    model: nn.Module,
    dataset: Any,
    *,
    batch_size: int,
    device: torch.device,
    amp: bool = False,
    progress: bool = False,
    desc: str = "predict",
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``model`` over a dataset of ``(image, depth_um)`` pairs.

    Returns
    -------
    predicted, true : (N,) float64 ndarrays, in dataset order.
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    preds: list[np.ndarray] = []
    trues: list[np.ndarray] = []
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for images, depth in tqdm(loader, desc=desc, disable=not progress, leave=False):
            with _autocast(device, amp):
                out = model(images.to(device))
            preds.append(out.float().cpu().numpy())
            trues.append(np.asarray(depth, dtype=np.float64))
    model.train(was_training)
    if not preds:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(preds).astype(np.float64), np.concatenate(trues)


@contextmanager
def _autocast(device: torch.device, enabled: bool) -> Iterator[None]:
    if enabled and device.type == "cuda":
        with torch.autocast(device_type="cuda", dtype=torch.float16):
            yield
    else:
        yield


# ----------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    import torchvision

    out = {
        "microdepth": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "numpy": np.__version__,
    }
    if torch.cuda.is_available():
        out["cuda"] = str(torch.version.cuda)
    return out


def _model_meta(model: DepthRegressor, cfg: TrainConfig) -> dict[str, Any]:
    return {
        "model": {"name": model.model_name, "kwargs": model.model_kwargs},
        "grid": getattr(model, "grid", None),
        "preprocess": {
            "enabled": cfg.preprocess,
            "roi_size": cfg.roi_size,
            "image_size": cfg.image_size,
        },
        "weights_init": getattr(model, "weights_source", cfg.weights),
        "versions": _versions(),
    }


# Options whose change makes an existing run a different experiment.
_RESUME_KEYS = (
    "data",
    "model",
    "grid",
    "image_size",
    "preprocess",
    "roi_size",
    "split",
    "fractions",
    "fraction",
    "seed",
    "batch_size",
    "simulate_robot",
    "simulate_n",
)


def _check_resumable(last: Path, saved: dict[str, Any], cfg: TrainConfig) -> None:
    now = cfg.to_dict()
    diff = [k for k in _RESUME_KEYS if saved.get(k) != now.get(k)]
    if diff:
        pairs = ", ".join(f"{k}: {saved.get(k)!r} -> {now.get(k)!r}" for k in diff)
        raise ConfigError(
            f"{last}: the run in {cfg.out} was started with other settings ({pairs}); "
            "use another --out, or delete the folder to start over"
        )


def _write_json(path: Path, record: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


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
    return create_model(name, **kwargs)


def _fit_physics(
    model: DepthRegressor, dataset: Any, *, batch_size: int, device: torch.device, progress: bool
) -> None:
    """Fit the physics branch's log1p standardisation on the training frames."""
    physics = getattr(model, "physics", None)
    if physics is None:
        return
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    raws = []
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    with torch.no_grad():
        for images, _ in tqdm(loader, desc="physics statistics", disable=not progress, leave=False):
            raws.append(physics.raw_features(images.to(device)).float().cpu())
    physics.fit_normalisation(torch.cat(raws))


def train(config: TrainConfig) -> RunResult:
    """Train a model as ``config`` says; resume the run in ``config.out`` if there is one.

    Returns
    -------
    RunResult
        Paths, best epoch and validation MSE, history and test metrics.

    Raises
    ------
    ConfigError
        Options out of range, or an existing run started with other settings.
    InputError
        A dataset with fewer training frames than one batch, or an unreadable one.
    """
    from torch.utils.data import DataLoader, DistributedSampler
    from tqdm import tqdm

    from microdepth.data import split_indices, training_subset
    from microdepth.evaluate import regression_metrics
    from microdepth.io import read_dataset

    cfg = config
    cfg.validate()
    want_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    dist = _init_distributed("cuda" if want_cuda else "cpu")
    device = _device(cfg, dist)
    if cfg.batch_size % dist.world:
        raise ConfigError(
            f"batch_size {cfg.batch_size} is the global batch and must divide evenly over "
            f"{dist.world} processes"
        )
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    progress = cfg.progress and dist.main

    data_path = _dataset_path(cfg, dist)
    index = read_dataset(data_path)
    split = split_indices(index, method=cfg.split, fractions=cfg.fractions, seed=cfg.seed)
    train_idx = _indices(training_subset(split, cfg.fraction, seed=cfg.seed))
    val_idx, test_idx = _indices(split.val), _indices(split.test)
    if len(train_idx) < cfg.batch_size:
        raise InputError(
            f"{data_path}: {len(train_idx)} training frame(s) after the split "
            f"(of {len(index.depth_um)} in all), fewer than one batch of {cfg.batch_size}; "
            "add frames or lower --batch-size"
        )

    torch.manual_seed(cfg.seed)
    model = _make_model(cfg)
    meta = {**_model_meta(model, cfg), "data": str(data_path), "split": split.to_dict()}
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
        # Start the output at the mean training depth rather than 0 um, so the
        # first epochs are not spent learning the offset.
        head = model.head
        if isinstance(head, nn.Linear) and head.bias is not None:
            with torch.no_grad():
                head.bias.fill_(float(np.mean(index.depth_um[train_idx])))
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
        train_ds, num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=cfg.seed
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
    record = {
        "config": cfg.to_dict(),
        "data": str(data_path),
        "n_frames": len(index.depth_um),
        "split": split.to_dict(),
        "n_train": len(train_idx),
        "n_val": len(val_idx),
        "n_test": len(test_idx),
        "device": str(device),
        "world_size": dist.world,
        "versions": _versions(),
        "threads": torch.get_num_threads(),
    }

    try:
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            net.train()
            total, count = 0.0, 0
            bar = tqdm(
                loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", disable=not progress, leave=False
            )
            for images, depth in bar:
                images = images.to(device, non_blocking=True)
                depth = depth.to(device, dtype=torch.float32, non_blocking=True)
                optimizer.zero_grad(set_to_none=True)
                with _autocast(device, use_amp):
                    pred = net(images)
                loss = loss_fn(pred.float(), depth)
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
                total += float(loss.detach()) * len(depth)
                count += len(depth)
                bar.set_postfix(loss=f"{total / count:.4g}")
            train_mse = total / max(count, 1)
            if val_ds is not None:
                pv, tv = predict_arrays(
                    model, val_ds, batch_size=cfg.batch_size, device=device, amp=use_amp
                )
                val_mse = float(np.mean((pv - tv) ** 2))
            else:  # no validation split: select on the training loss
                val_mse = train_mse
            entry = {
                "epoch": epoch + 1,
                "train_mse": train_mse,
                "val_mse": val_mse,
                "seconds": time.perf_counter() - t0,
            }
            history.append(entry)
            improved = val_mse < best_val
            if improved:
                best_val, best_epoch = val_mse, epoch + 1
            if dist.main:
                metrics = {"best_epoch": best_epoch, "best_val_mse": best_val, "history": history}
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
                    tqdm.write(
                        f"epoch {epoch + 1}/{cfg.epochs}: train MSE {train_mse:.4g}, "
                        f"val MSE {val_mse:.4g}{' (best)' if improved else ''}",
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

    # The test split, on the best model.
    dist.barrier()
    best_model, _ = ckpt.load_model(best_path)
    best_model.to(device)
    test_metrics: dict[str, Any] = {}
    if test_idx:
        pt, tt = predict_arrays(
            best_model,
            frame_dataset(index, test_idx, meta),
            batch_size=cfg.batch_size,
            device=device,
        )
        test_metrics = regression_metrics(pt, tt)
    if dist.main:
        _write_json(
            run_dir / RUN_FILE,
            {
                **record,
                "best_epoch": best_epoch,
                "best_val_mse": best_val,
                "history": history,
                "test_metrics": test_metrics,
                "finished": True,
            },
        )
    if dist.owns_group:
        torch.distributed.destroy_process_group()
    return RunResult(
        run_dir=run_dir,
        checkpoint=best_path,
        best_epoch=best_epoch,
        best_val_mse=best_val,
        history=history,
        test_metrics=test_metrics,
        resumed_from_epoch=resumed_from,
    )
