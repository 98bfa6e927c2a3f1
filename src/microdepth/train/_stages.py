"""The stages of a training run, each a function of its own.

`setup_data` (the dataset, its split, the prepared frames), `build_or_resume`
(a fresh model with its physics statistics, or the last finished epoch of
the run in the folder), `distribute` (DDP), `train_epoch`, `validate`,
`save_epoch` (the best and last checkpoints, ``run.json``) and the parts of
`finalise` (`calibrate_and_test`, `run_record`, `write_run`), which the
single-model and ensemble runs share.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.augment import DIHEDRAL_VARIANTS
from microdepth.calibration import (
    MIN_CALIBRATION_FRAMES,
    Uncertainty,
    calibrated_sigma,
    fit_uncertainty,
    unfitted_uncertainty,
)
from microdepth.cost import versions
from microdepth.data import (
    MIN_BLOCK_FRAMES,
    BlockedSplitError,
    FrameDataset,
    Preprocessing,
    Split,
    dataset_fingerprint,
    frame_dataset,
    split_indices,
    training_subset,
)
from microdepth.inference import autocast, predict_distribution
from microdepth.io import DatasetIndex, read_dataset, to_gray
from microdepth.metrics import gaussian_nll_um, held_out_metrics
from microdepth.models import DepthRegressor, create_model, resolve_model_name
from microdepth.physics.quality import assess_frame
from microdepth.simulate import simulate_dataset
from microdepth.train._config import TrainConfig
from microdepth.train._losses import gaussian_loss
from microdepth.train._recipe import make_optimizer, unfold_standardisation
from microdepth.train._record import (
    RUN_FILE,
    TrainRecord,
    changed_settings,
    other_settings_error,
    reusable,
)
from microdepth.train._regime import (
    Indexed,
    Regime,
    nll_in_um,
    physics_cache,
    scaled_mse,
    target_scale,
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


# ----------------------------------------------------------------------------
# processes and devices
# ----------------------------------------------------------------------------
@dataclass
class Dist:
    """This process's place in a distributed run (one process: rank 0 of 1)."""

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


def init_distributed(device_kind: str) -> Dist:
    """Join the process group torchrun describes (``WORLD_SIZE``), if any."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    owns = False
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
        owns = True
    return Dist(
        rank=torch.distributed.get_rank(),
        world=torch.distributed.get_world_size(),
        local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        owns_group=owns,
    )


def run_device(cfg: TrainConfig, dist: Dist) -> torch.device:
    """The device this process trains on."""
    kind = cfg.device
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        torch.cuda.set_device(dist.local_rank)
        return torch.device("cuda", dist.local_rank)
    return torch.device("cpu")


# ----------------------------------------------------------------------------
# resume
# ----------------------------------------------------------------------------
def saved_run(cfg: TrainConfig) -> tuple[dict[str, torch.Tensor], ckpt.CheckpointMeta] | None:
    """The last finished epoch of the run in ``cfg.out`` to resume, or None to start anew.

    Read before anything is written, so a refused resume changes nothing.

    Raises
    ------
    ConfigError
        The run there was started with settings of another identity
        (`TrainConfig.identity`).
    """
    last = Path(cfg.out) / ckpt.LAST_FILE
    if not cfg.resume or not last.is_file():
        return None
    tensors, saved = ckpt.read_checkpoint(last)
    if saved.resume is None or saved.epoch is None:
        raise ckpt.CheckpointError(last, "holds no training state to resume from")
    # run.json says which run this is; a folder without one, the checkpoint's own config
    if reusable(cfg.out, cfg) is None:
        changes = changed_settings(saved.config or {}, cfg)
        if changes:
            raise other_settings_error(last, cfg.out, changes)
    return tensors, saved


def replace_earlier_run(cfg: TrainConfig, dist: Dist) -> None:
    """Remove an earlier run's files from ``cfg.out`` when ``cfg.resume`` is off, and say so."""
    run_dir = Path(cfg.out)
    files = [run_dir / name for name in (ckpt.LAST_FILE, ckpt.MODEL_FILE, RUN_FILE)]
    found = [p for p in files if p.is_file()]
    if cfg.resume or not found:
        return
    if dist.main:
        print(
            f"starting a new run in {run_dir} (resume off): the earlier run's "
            f"{', '.join(p.name for p in found)} are replaced",
            file=sys.stderr,
        )
        for p in found:
            p.unlink()
    dist.barrier()


# ----------------------------------------------------------------------------
# data set-up
# ----------------------------------------------------------------------------
def _indices(values: Any) -> list[int]:
    return [int(i) for i in np.asarray(values).ravel()]


@dataclass
class RunData:
    """The data set-up stage: the dataset, its split and how its frames are prepared."""

    path: Path
    index: DatasetIndex
    split: Split
    train_idx: list[int]
    val_idx: list[int]
    test_idx: list[int]
    preprocessing: Preprocessing
    #: `microdepth.data.dataset_fingerprint` of ``index``.
    fingerprint: str = ""
    _datasets: dict[tuple[int, ...], FrameDataset] = field(default_factory=dict, repr=False)

    @property
    def train_depths(self) -> np.ndarray:
        """(N_train,) float64 depths of the training frames, um."""
        return np.asarray(self.index.depth_um, np.float64)[self.train_idx]

    def dataset(self, indices: Sequence[int]) -> FrameDataset:
        """The dataset of ``indices``, prepared as the checkpoint will say; one per set of
        frames, so each frame is prepared once (the datasets cache)."""
        key = tuple(indices)
        if key not in self._datasets:
            self._datasets[key] = frame_dataset(self.index, indices, self.preprocessing)
        return self._datasets[key]

    def held_out(self) -> tuple[list[int], str]:
        """The frames the sigma is calibrated on: the validation split, else the training one."""
        return (self.val_idx, "val") if self.val_idx else (self.train_idx, "train")


def dataset_path(cfg: TrainConfig, dist: Dist) -> Path:
    """The dataset of the run: ``cfg.data``, or frames simulated into ``<out>/simulated``."""
    if cfg.data is not None:
        return Path(cfg.data)
    target = Path(cfg.out) / "simulated"
    if dist.main and not (target / "labels.txt").is_file():
        kwargs: dict[str, Any] = {"n": cfg.simulate_n, "seed": cfg.seed}
        if cfg.simulate_robot:
            kwargs["robot"] = cfg.simulate_robot
        simulate_dataset(target, **kwargs)
    dist.barrier()
    return target.absolute()


def setup_data(cfg: TrainConfig, dist: Dist) -> RunData:
    """Read the dataset, split it and check there is a batch of labels that vary to train on.

    Raises
    ------
    InputError
        Fewer training frames than one batch, or training labels that are
        all the same depth (a model would learn one constant).
    ConfigError
        A blocked split that this dataset cannot make (too few blocks).
    """
    path = dataset_path(cfg, dist)
    index = read_dataset(path, z_step_um=cfg.z_step_um)
    try:
        split = split_indices(index, method=cfg.split, fractions=cfg.fractions, seed=cfg.seed)
    except BlockedSplitError as exc:
        raise ConfigError(
            f"{path}: {exc.problem} (whole z-scans, or depth bands of at least "
            f"{MIN_BLOCK_FRAMES} frames in one scan); use --split random, or a dataset with "
            "more z-scans or frames"
        ) from None
    train_idx = _indices(training_subset(split, cfg.fraction, seed=cfg.seed))
    if len(train_idx) < cfg.batch_size:
        raise InputError(
            f"{path}: {len(train_idx)} training frame(s) after the split "
            f"(of {len(index.depth_um)} in all), fewer than one batch of {cfg.batch_size}; "
            "add frames or lower --batch-size"
        )
    depths = np.asarray(index.depth_um, np.float64)[train_idx]
    spread = float(depths.max() - depths.min())
    if not spread > 1e-9 * max(1.0, float(np.abs(depths).max())):
        raise InputError(
            f"{labels_file(index)}: the {len(train_idx)} training labels have no spread "
            f"(all {depths[0]:g} um, range {spread:g} um); a depth model needs frames at "
            "several depths"
        )
    preprocessing = Preprocessing(cfg.preprocess, cfg.roi_size, cfg.input_size)
    return RunData(
        path, index, split, train_idx, _indices(split.val), _indices(split.test), preprocessing,
        dataset_fingerprint(index),
    )  # fmt: skip


def labels_file(index: DatasetIndex) -> Path:
    """The file the labels of ``index`` were read from (the folder's ``.txt`` when one)."""
    if index.source.is_dir():
        texts = sorted(index.source.glob("*.txt"))
        if len(texts) == 1:
            return texts[0]
    return index.source


def robot_span_px(index: Any, indices: Sequence[int], *, max_frames: int = 200) -> float | None:
    """The most room one robot takes in a dataset's raw frames, frame pixels.

    The 99th percentile of `microdepth.physics.quality.FrameQuality.span_px` over up
    to ``max_frames`` frames spread evenly over ``indices``, plus 10 %. The
    checkpoint keeps it so that a robot seen as separate spots at some depth
    is not refused as ``multiple`` (`microdepth.physics.quality.assess_frame`).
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


# ----------------------------------------------------------------------------
# build or resume
# ----------------------------------------------------------------------------
@dataclass
class Fit:
    """What the epochs change: the model, its optimizer, the history and the best epoch."""

    model: DepthRegressor
    optimizer: torch.optim.Optimizer
    meta: ckpt.CheckpointMeta
    history: list[dict[str, float]] = field(default_factory=list)
    start_epoch: int = 0
    best_epoch: int = 0
    best_val: float = math.inf
    #: The loss of a Gaussian head (`microdepth.train.GAUSSIAN_LOSSES`).
    gaussian_loss: str = "detached"
    saved_tensors: dict[str, torch.Tensor] = field(default_factory=dict, repr=False)
    physics_raw: torch.Tensor | None = None
    #: Seconds of a time budget used by the finished epochs (resumed runs start there).
    elapsed_s: float = 0.0
    #: Robot boxes of the cached frames per symmetry, ``(N, V, 4)`` (`physics_cache`).
    physics_boxes: torch.Tensor | None = None

    @property
    def gaussian(self) -> bool:
        return self.model.head_type == "gaussian"

    @property
    def selection(self) -> str:
        """The score the best epoch is chosen on."""
        return "val_nll" if self.gaussian else "val_mse"


def make_model(cfg: TrainConfig) -> DepthRegressor:
    """A fresh model as ``cfg`` names it (initialised from torch's global RNG)."""
    assert cfg.model is not None, "a resolved TrainConfig names its model"
    kwargs: dict[str, Any] = {"image_size": cfg.image_size}
    name = resolve_model_name(cfg.model)
    if name.startswith("physics"):
        kwargs["grid"] = cfg.grid
        if cfg.measures != "paper":
            kwargs["measures"] = cfg.measures
        if cfg.fusion != "concat" and name != "physics-only":
            kwargs["fusion"] = cfg.fusion
    if cfg.head != "point":
        kwargs["head"] = cfg.head
    start = cfg.start_checkpoint()
    if start is None:
        if cfg.weights.lower() != "none":
            kwargs["weights"] = cfg.weights
        return create_model(name, **kwargs)
    model = create_model(name, **kwargs)
    _load_checkpoint_weights(model, start)
    return model


def _load_checkpoint_weights(model: DepthRegressor, path: Path) -> None:
    """Start ``model`` from the weights of a microdepth checkpoint of the same architecture.

    Raises
    ------
    ConfigError
        An ensemble checkpoint, or one of another architecture (named).
    """
    tensors, meta = ckpt.read_checkpoint(path)
    if meta.model.ensemble > 1:
        raise ConfigError(
            f"{path}: holds an ensemble of {meta.model.ensemble} models; start from one "
            "member's model.safetensors (member<k>/ in the run folder)"
        )
    own = ckpt.ModelSpec.of(model)
    if meta.model.name != own.name:
        raise ConfigError(
            f"{path}: holds a {meta.model.name} model, not {own.name}; use --model "
            f"{meta.model.name} to start from it"
        )
    try:
        ckpt.load_model_state(model, tensors, source=path)
    except ckpt.CheckpointError as exc:
        raise ConfigError(
            f"{path}: its {meta.model.name} weights ({meta.model.kwargs}) do not fit this run's "
            f"model ({own.kwargs}): {exc.problem.split(': ', 1)[-1]}"
        ) from None
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    setattr(model, "weights_source", f"{path} (microdepth checkpoint, sha256 {digest})")  # noqa: B010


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


def _start_at_the_mean(model: DepthRegressor, depths: np.ndarray) -> None:
    # Start the output at the mean training depth rather than 0 um (and a
    # Gaussian head's variance at the depths' variance), so the first
    # epochs are not spent learning the offset.
    head = model.head
    if isinstance(head, nn.Linear) and head.bias is not None:
        with torch.no_grad():
            head.bias[0] = float(np.mean(depths))
            if model.head_type == "gaussian":
                head.bias[1] = math.log(max(float(np.var(depths)), 1e-6))


def _start(
    cfg: TrainConfig,
    fit: Fit,
    train_ds: FrameDataset,
    depths: np.ndarray,
    *,
    device: torch.device,
    progress: bool,
) -> None:
    """Ready a new run's model: physics statistics fitted, output started at the mean depth.

    A fine-tune (a checkpoint start) keeps its start's physics statistics and
    output, rescaled to standardised targets (`unfold_standardisation`).
    """
    model, recipe = fit.model, cfg.recipe_settings
    mean, std = target_scale(recipe, depths)
    if cfg.start_checkpoint() is not None:
        if recipe.standardise:
            unfold_standardisation(model, mean, std)
        return
    physics = getattr(model, "physics", None)
    if fit.physics_raw is not None and physics is not None:
        physics.fit_normalisation(fit.physics_raw[:, 0])
    else:
        _fit_physics(model, train_ds, batch_size=cfg.batch_size, device=device, progress=progress)
    _start_at_the_mean(model, (depths - mean) / std if recipe.standardise else depths)


def build_or_resume(
    cfg: TrainConfig,
    data: RunData,
    saved: tuple[dict[str, torch.Tensor], ckpt.CheckpointMeta] | None,
    *,
    device: torch.device,
    progress: bool,
) -> Fit:
    """The model and optimizer: the ``saved`` epoch's, or fresh ones with their physics
    statistics fitted on the training frames.

    The model is drawn from torch's global RNG, seeded here with the run's
    initialisation seed (`microdepth.train.train` forks that RNG for the run).
    """
    torch.manual_seed(cfg.seed if cfg.init_seed is None else cfg.init_seed)
    model = make_model(cfg)
    depths = data.train_depths
    meta = ckpt.CheckpointMeta(
        model=ckpt.ModelSpec.of(model),
        preprocessing=data.preprocessing,
        uncertainty=unfitted_uncertainty(own_sigma=cfg.head == "gaussian", best_val_mse=None),
        grid=getattr(model, "grid", None),
        depth_range_um=(float(depths.min()), float(depths.max())),
        robot_span_px=robot_span_px(data.index, data.train_idx),
        data=str(data.path),
        z_step_um=cfg.z_step_um,
        split=data.split,
        data_fingerprint=data.fingerprint,
        weights_init=getattr(model, "weights_source", cfg.weights),
        versions=versions(),
        config=cfg.to_dict(),
    )
    model.to(device)
    recipe = cfg.recipe_settings
    assert cfg.lr is not None and cfg.weight_decay is not None
    optimizer = make_optimizer(model, recipe, lr=cfg.lr, weight_decay=cfg.weight_decay)
    fit = Fit(model, optimizer, meta, gaussian_loss=cfg.gaussian_loss)
    physics = getattr(model, "physics", None)
    train_ds = data.dataset(data.train_idx)
    if recipe.physics_cache and physics is not None:
        fit.physics_raw, fit.physics_boxes = physics_cache(
            physics,
            train_ds,
            variants=1 if recipe.augment is None else DIHEDRAL_VARIANTS,
            batch_size=cfg.batch_size,
            device=device,
            progress=progress,
        )
    if saved is None:
        _start(cfg, fit, train_ds, depths, device=device, progress=progress)
        return fit
    tensors, last = saved
    assert last.resume is not None and last.epoch is not None
    source = Path(cfg.out) / ckpt.LAST_FILE
    if last.data_fingerprint not in (None, data.fingerprint):
        raise ConfigError(
            f"{data.path}: the dataset changed since the run in {cfg.out} was started "
            f"(fingerprint {last.data_fingerprint}, now {data.fingerprint}); use --no-resume "
            "to start it over on these frames, or another --out"
        )
    ckpt.load_model_state(model, tensors, source=source)
    ckpt.load_optimizer_state(optimizer, tensors, last.resume.optimizer, source=source)
    fit.history = [dict(h) for h in last.resume.history]
    fit.start_epoch, fit.best_epoch = last.epoch, last.resume.best_epoch
    fit.best_val = last.resume.best_val
    fit.elapsed_s = last.resume.elapsed_s
    fit.saved_tensors = tensors
    return fit


def distribute(model: nn.Module, device: torch.device, dist: Dist) -> nn.Module:
    """The module the epochs run: ``model`` itself, or its DDP wrapper on several processes."""
    if dist.world <= 1:
        return model
    net = nn.SyncBatchNorm.convert_sync_batchnorm(model) if device.type == "cuda" else model
    return nn.parallel.DistributedDataParallel(
        net, device_ids=[device.index] if device.type == "cuda" else None
    )


def train_loader(
    cfg: TrainConfig, data: RunData, dist: Dist, *, indexed: bool = False
) -> tuple[DataLoader[Any], DistributedSampler[Any]]:
    """The shuffled training batches of this process, and their sampler.

    With ``indexed`` a batch also holds each frame's position in the
    training split (`Indexed`).
    """
    train_ds: Any = data.dataset(data.train_idx)
    if indexed:
        train_ds = Indexed(train_ds)
    # A one-process run uses the same sampler (one replica) so that N processes
    # see, batch for batch, the frames one process would.
    init_seed = cfg.seed if cfg.init_seed is None else cfg.init_seed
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
    return loader, sampler


# ----------------------------------------------------------------------------
# one epoch, validation, saving
# ----------------------------------------------------------------------------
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


def save_epoch(
    fit: Fit,
    epoch: int,
    improved: bool,
    run_dir: Path,
    record: TrainRecord,
    *,
    deployed: nn.Module | None = None,
    extra: Mapping[str, torch.Tensor] | None = None,
) -> ckpt.RunMetrics:
    """Write the best checkpoint (when ``improved``), the last one and ``run.json``.

    ``deployed``: the weights of the best checkpoint (default ``fit.model``;
    the EMA with its head in um for the ``accurate`` recipe); ``extra``:
    tensors the last checkpoint keeps beside the model and optimizer.
    """
    metrics = selection_metrics(fit)
    if improved:
        unfitted = unfitted_uncertainty(own_sigma=fit.gaussian, best_val_mse=metrics.best_val_mse)
        ckpt.write_checkpoint(
            run_dir / ckpt.MODEL_FILE,
            ckpt.model_tensors(fit.model if deployed is None else deployed),
            fit.meta.replace(metrics=metrics, epoch=epoch, uncertainty=unfitted),
        )
    opt_tensors, opt_meta = ckpt.optimizer_tensors(fit.optimizer)
    state = ckpt.ResumeState(
        opt_meta, tuple(fit.history), fit.best_epoch, fit.best_val, fit.elapsed_s
    )
    ckpt.write_checkpoint(
        run_dir / ckpt.LAST_FILE,
        {**ckpt.model_tensors(fit.model), **opt_tensors, **(extra or {})},
        fit.meta.replace(epoch=epoch, resume=state),
    )
    record.replace(metrics=metrics, finished=False).write(run_dir)
    return metrics


def epoch_line(epoch: int, epochs: int | None, entry: Mapping[str, float], improved: bool) -> str:
    """The progress line of a finished epoch (``epochs`` None: a time budget)."""
    extra = f", val NLL {entry['val_nll']:.4g}" if "val_nll" in entry else ""
    total = "" if epochs is None else f"/{epochs}"
    return (
        f"epoch {epoch}{total}: train MSE {entry['train_mse']:.4g}, "
        f"val MSE {entry['val_mse']:.4g}{extra}{' (best)' if improved else ''}"
    )


# ----------------------------------------------------------------------------
# finalise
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
    cfg: TrainConfig, data: RunData, device: torch.device, dist: Dist, **extra: Any
) -> TrainRecord:
    """The `TrainRecord` fields every run has (unfinished, no metrics yet), and ``extra``."""
    return TrainRecord(
        config=cfg.to_dict(),
        recipe=cfg.recipe_settings.to_dict(),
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
