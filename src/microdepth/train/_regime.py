"""What a recipe does during the epochs: budget, schedule, EMA, target scale, augmentation.

`Regime` is the per-run state of a `microdepth.train._recipe.Recipe`; the
epochs of `microdepth.train._run.TrainingRun` call it around every optimizer step.
For the ``paper`` recipe every one of its steps is the identity, so that
recipe trains exactly as the project always did.

Physics features computed once
------------------------------
The physics branch's features depend on the frame only, not on the
weights. With the recipe's ``physics_cache``, the features of every
training frame are computed before the first epoch (`physics_cache`): of
the eight symmetries of the square (`microdepth.augment.dihedral`) when
the frames are augmented, of the frame itself otherwise. A training batch
then takes, per frame, the cached vector of the flip and quarter turn the
augmentation gave that frame. With the recipe's ``physics_augmented`` only
the robot boxes come from the cache (those of the frame's symmetry, moved by
its shift): the focus measures are pooled on the augmented image the CNN
sees, with its gain, offset, gamma and noise, as at test time the branch
measures the camera's frame (`Regime.batch`). Without it the features are
those of the recorded frame under the same flip and rotation.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from microdepth.augment import AugmentConfig, augment_batch, dihedral
from microdepth.physics import PhysicsBranch, locate_robots
from microdepth.schedule import LRSchedule, ModelEMA, StepBudget, TimeBudget
from microdepth.train._recipe import Recipe, fold_standardisation

Clock = Callable[[], float]


def target_scale(recipe: Recipe, depths: np.ndarray) -> tuple[float, float]:
    """``(mean, std)`` of the training depths (um) when the recipe standardises, else (0, 1)."""
    if not recipe.standardise:
        return 0.0, 1.0
    d = np.asarray(depths, np.float64)
    return float(d.mean()), max(float(d.std()), 1e-6)


class Indexed(Dataset[tuple[torch.Tensor, torch.Tensor, int]]):
    """A dataset's ``(image, depth)`` items with their position ``k`` added."""

    def __init__(self, dataset: Dataset[Any]) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, k: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        image, depth = self.dataset[k]
        return image, depth, k


@torch.no_grad()
def physics_cache(
    physics: PhysicsBranch,
    dataset: Dataset[Any],
    *,
    variants: int,
    batch_size: int,
    device: torch.device,
    progress: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw physics features ``(N, variants, cells, M)`` of every frame of ``dataset``, and
    the robot boxes ``(N, variants, 4)`` int64 they were pooled on.

    Variant ``v`` is `microdepth.augment.dihedral` ``v`` of the frame
    (``variants`` is 1 or 8), in dataset order, located by
    `microdepth.physics.locate_robots` and computed by the branch's
    `microdepth.physics.PhysicsBranch.raw_features`.
    """
    raws, boxes = [], []
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    for images, *_ in tqdm(
        loader, desc="physics features", disable=not progress, leave=False, unit="batch"
    ):
        images = images.to(device)
        feats, where = [], []
        for v in range(variants):
            turned = dihedral(images, v)
            located, _ = locate_robots(turned[:, 0])
            feats.append(physics.raw_features(turned, located.to(device)).float().cpu())
            where.append(located)
        raws.append(torch.stack(feats, 1))
        boxes.append(torch.stack(where, 1))
    return torch.cat(raws), torch.cat(boxes)


@dataclass
class Regime:
    """The recipe's work around each optimizer step of one run.

    Attributes
    ----------
    recipe : Recipe
    mean, std : float
        Target scale (`target_scale`): the network is trained on
        ``(z - mean) / std``.
    schedule : LRSchedule or None
        None: the optimizer's learning rate stays as it is.
    budget : StepBudget or TimeBudget or None
        The budget the schedule follows; a `TimeBudget` also ends the run.
    ema : ModelEMA or None
    augment : AugmentConfig or None
    generator : torch.Generator
        Draws of the augmentation.
    cache : (N, V, F) tensor or None
        Standardised physics features of the training frames per variant.
    physics : PhysicsBranch or None
        Set (with ``boxes``): the features are measured on the augmented
        images, in `batch`, rather than read from ``cache``.
    boxes : (N, V, 4) int64 tensor or None
        Robot boxes of the training frames per variant (`physics_cache`).
    """

    recipe: Recipe
    mean: float = 0.0
    std: float = 1.0
    schedule: LRSchedule | None = None
    budget: StepBudget | TimeBudget | None = None
    ema: ModelEMA | None = None
    augment: AugmentConfig | None = None
    generator: torch.Generator = field(default_factory=torch.Generator)
    cache: torch.Tensor | None = None
    physics: PhysicsBranch | None = None
    boxes: torch.Tensor | None = None
    frozen: list[nn.Parameter] = field(default_factory=list)

    def start_budget(self, elapsed_s: float = 0.0) -> None:
        """Start a time budget's clock now (set-up before the epochs does not count), with
        ``elapsed_s`` seconds of it already used (a resumed run)."""
        if isinstance(self.budget, TimeBudget):
            self.budget.start(elapsed_s)

    def elapsed(self) -> float:
        """Seconds of a time budget used so far (0 without one)."""
        return self.budget.elapsed() if isinstance(self.budget, TimeBudget) else 0.0

    def start_epoch(self, epoch: int, seed: int) -> None:
        """Seed the augmentation's draws of ``epoch`` (a resumed run draws the same)."""
        self.generator.manual_seed(seed * 100_003 + epoch)

    def batch(
        self, images: torch.Tensor, index: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The images the network sees and their physics features (None: computed in forward)."""
        variant = torch.zeros(len(images), dtype=torch.int64)
        shifts = torch.zeros((len(images), 2), dtype=torch.int64)
        if self.augment is not None:
            images, variant, shifts = augment_batch(
                images, self.generator, self.augment, return_geometry=True
            )
        if self.cache is None or index is None:
            return images, None
        if self.cache.shape[1] == 1:
            variant = torch.zeros_like(variant)
        if self.physics is not None and self.boxes is not None:
            return images, self.measured(images, self.boxes[index, variant.cpu()], shifts)
        return images, self.cache[index, variant.cpu()]

    @torch.no_grad()
    def measured(
        self, images: torch.Tensor, boxes: torch.Tensor, shifts: torch.Tensor
    ) -> torch.Tensor:
        """Standardised ``(B, F)`` features of the augmented ``(B, 1, S, S)`` images.

        ``boxes`` ``(B, 4)``: the robot boxes of the frames' symmetries,
        moved here by ``shifts`` ``(B, 2)`` (rows, cols) and clipped to the frame.
        """
        assert self.physics is not None
        side = images.shape[-1]
        moved = (boxes + shifts.cpu().repeat(1, 2)).clamp(0, side)
        return self.physics(images, moved.to(images.device))

    def target(self, depth: torch.Tensor) -> torch.Tensor:
        """Depths in um -> the training targets."""
        if not self.recipe.standardise:
            return depth
        return (depth - self.mean) / self.std

    def before_step(self) -> None:
        """Set the next step's learning rate; thaw a frozen backbone once its share is spent."""
        if self.schedule is None:
            return
        if self.frozen and self.schedule.budget.progress(self.schedule.steps) >= self.recipe.frozen:
            for p in self.frozen:
                p.requires_grad_(True)
            self.frozen = []
        self.schedule.step()

    def after_step(self, model: nn.Module) -> None:
        if self.ema is not None:
            self.ema.update(model)

    def spent(self) -> bool:
        """Whether a time budget is used up (a step budget ends with its epochs)."""
        return isinstance(self.budget, TimeBudget) and self.budget.done(0)

    def lr_factor(self) -> float:
        return 1.0 if self.schedule is None else self.schedule.factor

    def deployed(self, model: nn.Module) -> nn.Module:
        """The model to validate and save: predicts um (the EMA weights, when averaged).

        ``model`` itself for a recipe without EMA or standardisation; a copy
        otherwise, with the head rescaled (`fold_standardisation`).
        """
        if self.ema is None and not self.recipe.standardise:
            return model
        out = copy.deepcopy(self.ema.module if self.ema is not None else model).eval()
        if self.recipe.standardise:
            fold_standardisation(out, self.mean, self.std)
        return out

    def ema_tensors(self) -> dict[str, torch.Tensor]:
        """The EMA weights keyed ``ema.<name>``, for the resume checkpoint."""
        if self.ema is None:
            return {}
        return {f"ema.{k}": v for k, v in self.ema.module.state_dict().items()}

    def load_ema(self, tensors: dict[str, torch.Tensor], updates: int) -> None:
        """Restore the EMA from ``ema.`` tensors of a resume checkpoint (if any)."""
        state = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
        if self.ema is not None and state:
            self.ema.module.load_state_dict(state)
            self.ema.updates = updates


def make_regime(
    recipe: Recipe,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    depths: np.ndarray,
    *,
    epochs: int | None,
    time_limit_min: float | None,
    steps_per_epoch: int,
    augment: AugmentConfig | None,
    clock: Clock = time.perf_counter,
) -> Regime:
    """The `Regime` of a run: its budget (time when ``time_limit_min``, else steps)."""
    mean, std = target_scale(recipe, depths)
    budget: StepBudget | TimeBudget | None = None
    if time_limit_min is not None:
        budget = TimeBudget(60.0 * time_limit_min, clock=clock)
    elif recipe.warmup_cosine:
        assert epochs is not None
        budget = StepBudget(max(1, epochs * steps_per_epoch))
    schedule = None
    if recipe.warmup_cosine and budget is not None:
        schedule = LRSchedule(optimizer, budget, warmup=recipe.warmup, start=0.01)
    ema = ModelEMA(model, recipe.ema_decay) if recipe.ema_decay is not None else None
    regime = Regime(recipe, mean, std, schedule, budget, ema, augment)
    if recipe.frozen > 0 and schedule is not None:
        regime.frozen = backbone_parameters(model)
        for p in regime.frozen:
            p.requires_grad_(False)
    return regime


def backbone_parameters(model: nn.Module) -> list[nn.Parameter]:
    """The trainable parameters of ``model`` outside its output head (``head.*``)."""
    return [p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("head.")]


def standardised_cache(physics: PhysicsBranch, raw: torch.Tensor) -> torch.Tensor:
    """``(N, V, cells, 6)`` raw features -> ``(N, V, F)`` as the branch feeds them."""
    n, v = raw.shape[:2]
    return physics.normalise(raw.reshape(n * v, *raw.shape[2:])).reshape(n, v, -1)


def scaled_mse(pred: torch.Tensor, target: torch.Tensor, std: float) -> float:
    """MSE in um^2 of predictions and targets in standardised units."""
    return float(torch.mean((pred - target) ** 2)) * std * std


def nll_in_um(nll: float, std: float) -> float:
    """A mean Gaussian NLL of standardised targets, in um (adds ``log std``)."""
    return nll + math.log(std)
