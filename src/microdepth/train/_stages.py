"""Building or resuming the model of a training run.

`make_model` (a fresh model as the config names it), `checkpoint_meta` (what
its checkpoints say about it), `prepare_physics` (the physics branch's
statistics, or its cached features) and `resume_fit` (the last finished
epoch of the run in the folder) make the `Fit` the epochs change;
`distribute` (DDP) and `train_loader` give the batches.
`microdepth.train._run.TrainingRun.build_or_resume` puts them together.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth.augment import DIHEDRAL_VARIANTS
from microdepth.calibration import unfitted_uncertainty
from microdepth.cost import versions
from microdepth.data import FrameDataset
from microdepth.models import DepthRegressor, create_model, resolve_model_name
from microdepth.train._config import TrainConfig
from microdepth.train._recipe import Recipe, unfold_standardisation
from microdepth.train._regime import Indexed, physics_cache, target_scale
from microdepth.train._setup import Dist, RunData, Saved, robot_span_px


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


def checkpoint_meta(
    model: DepthRegressor,
    data: RunData,
    *,
    config: Mapping[str, Any],
    z_step_um: float | None,
    weights: str,
) -> ckpt.CheckpointMeta:
    """The metadata the checkpoints of a fresh ``model`` trained on ``data`` carry.

    ``config``: the run's `microdepth.train.TrainConfig.to_dict`; ``weights``:
    the weights the run starts from, as given (the model's own
    ``weights_source`` when it has one). The uncertainty is not fitted yet.
    """
    depths = data.train_depths
    return ckpt.CheckpointMeta(
        model=ckpt.ModelSpec.of(model),
        preprocessing=data.preprocessing,
        uncertainty=unfitted_uncertainty(
            own_sigma=model.head_type == "gaussian", best_val_mse=None
        ),
        grid=getattr(model, "grid", None),
        depth_range_um=(float(depths.min()), float(depths.max())),
        robot_span_px=robot_span_px(data.index, data.train_idx),
        data=str(data.path),
        z_step_um=z_step_um,
        split=data.split,
        data_fingerprint=data.fingerprint,
        weights_init=getattr(model, "weights_source", weights),
        versions=versions(),
        config=dict(config),
    )


def prepare_physics(
    fit: Fit,
    data: RunData,
    recipe: Recipe,
    *,
    fresh: bool,
    batch_size: int,
    device: torch.device,
    progress: bool,
    warm: bool = False,
) -> None:
    """The physics branch's features of the training frames of ``data``, when the recipe caches them
    (`physics_cache`, into ``fit``); for a ``fresh`` model also its log1p
    standardisation fitted on them, and the output started at the mean
    training depth (`_start_at_the_mean`). A ``warm`` fresh model (started
    from a checkpoint: a fine-tune) keeps its start's statistics and output,
    rescaled to standardised targets (`unfold_standardisation`)."""
    model = fit.model
    physics = getattr(model, "physics", None)
    train_ds = data.dataset(data.train_idx)
    if recipe.physics_cache and physics is not None:
        fit.physics_raw, fit.physics_boxes = physics_cache(
            physics,
            train_ds,
            variants=1 if recipe.augment is None else DIHEDRAL_VARIANTS,
            batch_size=batch_size,
            device=device,
            progress=progress,
        )
    if not fresh:
        return
    depths = data.train_depths
    mean, std = target_scale(recipe, depths)
    if warm:
        if recipe.standardise:
            unfold_standardisation(model, mean, std)
        return
    if fit.physics_raw is not None:
        physics.fit_normalisation(fit.physics_raw[:, 0])  # type: ignore[union-attr]
    else:
        _fit_physics(model, train_ds, batch_size=batch_size, device=device, progress=progress)
    _start_at_the_mean(model, (depths - mean) / std if recipe.standardise else depths)


def resume_fit(fit: Fit, saved: Saved, data: RunData, *, run_dir: Path) -> None:
    """Load the last finished epoch ``saved`` of the run in ``run_dir`` into ``fit``.

    Raises
    ------
    ConfigError
        The dataset changed since the run was started (its fingerprint).
    """
    tensors, last = saved
    assert last.resume is not None and last.epoch is not None
    source = run_dir / ckpt.LAST_FILE
    if last.data_fingerprint not in (None, data.fingerprint):
        raise ConfigError(
            f"{data.path}: the dataset changed since the run in {run_dir} was started "
            f"(fingerprint {last.data_fingerprint}, now {data.fingerprint}); use --no-resume "
            "to start it over on these frames, or another --out"
        )
    ckpt.load_model_state(fit.model, tensors, source=source)
    ckpt.load_optimizer_state(fit.optimizer, tensors, last.resume.optimizer, source=source)
    fit.history = [dict(h) for h in last.resume.history]
    fit.start_epoch, fit.best_epoch = last.epoch, last.resume.best_epoch
    fit.best_val = last.resume.best_val
    fit.elapsed_s = last.resume.elapsed_s
    fit.saved_tensors = tensors


def distribute(model: nn.Module, device: torch.device, dist: Dist) -> nn.Module:
    """The module the epochs run: ``model`` itself, or its DDP wrapper on several processes."""
    if dist.world <= 1:
        return model
    net = nn.SyncBatchNorm.convert_sync_batchnorm(model) if device.type == "cuda" else model
    return nn.parallel.DistributedDataParallel(
        net, device_ids=[device.index] if device.type == "cuda" else None
    )


def train_loader(
    dataset: FrameDataset,
    dist: Dist,
    *,
    batch_size: int,
    seed: int,
    num_workers: int,
    indexed: bool = False,
) -> tuple[DataLoader[Any], DistributedSampler[Any]]:
    """The shuffled training batches of this process (``batch_size`` is the global
    batch), and their sampler, shuffled by ``seed``.

    With ``indexed`` a batch also holds each frame's position in the
    training split (`Indexed`).
    """
    train_ds: Any = Indexed(dataset) if indexed else dataset
    # A one-process run uses the same sampler (one replica) so that N processes
    # see, batch for batch, the frames one process would.
    sampler: DistributedSampler[Any] = DistributedSampler(
        train_ds, num_replicas=dist.world, rank=dist.rank, shuffle=True, seed=seed
    )
    loader = DataLoader(
        train_ds,
        batch_size=batch_size // dist.world,
        sampler=sampler,
        num_workers=num_workers,
        drop_last=False,
    )
    return loader, sampler
