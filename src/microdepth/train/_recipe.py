"""Training recipes: the optimisation settings of a run, one frozen record per recipe.

``paper``
    The paper's training, as the project always trained: Adam, a constant
    learning rate of 1e-3, no weight decay, no augmentation, depths in um as
    targets, the raw weights validated and saved, a fixed number of epochs
    (20), physics-resnet50 at 224 px.
``accurate``
    AdamW (lr 2e-3, weight decay 0.05, none on norms and biases), a linear
    warm-up over the first 5 % of the budget then half a cosine to 0
    (`microdepth.schedule`), targets standardised with the training depths'
    mean and standard deviation (the saved head is rescaled, so the model
    predicts um), an exponential moving average of the weights (decay 0.998;
    the average is validated and saved) and depth-preserving augmentation
    (`microdepth.augment`: flips and quarter turns, shifts up to 4 px, gain
    0.9-1.1, offset 0.03, gamma 0.9-1.1, and camera noise whose level and
    neighbour correlation are measured on the six shipped real frames,
    `camera_noise`); fused models measure their physics features on the
    augmented images (``physics_augmented``) and join them through their own
    small MLP behind a gate that starts at 0 (``fusion="gated"``). On a CPU it
    trains resnet-small at 96 px for at most 10 minutes; on CUDA resnet50 at
    224 px for 20 epochs. Its default models are plain backbones
    (docs/accuracy.md); ``--model physics-...`` selects a fused one.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import torch
from torch import nn

from microdepth.augment import AugmentConfig, estimate_camera_noise
from microdepth.data import Preprocessing, prepare_frame
from microdepth.io import read_frame
from microdepth.samples import real_frame_paths

__all__ = ["RECIPES", "Augmentation", "Recipe", "camera_noise", "make_optimizer"]


@dataclass(frozen=True)
class Augmentation:
    """The augmentation of a recipe; the camera noise comes from `camera_noise`.

    Attributes
    ----------
    shift_px : int
        Largest integer shift, px of the network image.
    gain, gamma : (float, float)
        Ranges of the gain and the tone-curve exponent.
    offset : float
        Largest offset, full-scale units.
    noise_p : float
        Share of frames that get camera noise.
    """

    shift_px: int = 4
    gain: tuple[float, float] = (0.9, 1.1)
    offset: float = 0.03
    gamma: tuple[float, float] = (0.9, 1.1)
    noise_p: float = 0.5

    def config(self, noise_std: float, noise_corr: float) -> AugmentConfig:
        """The `AugmentConfig`: flips, quarter turns, these ranges, noise up to ``noise_std``."""
        return AugmentConfig(
            flips=True,
            rot90=True,
            shift_px=self.shift_px,
            gain=self.gain,
            offset=self.offset,
            gamma=self.gamma,
            noise_std=(0.0, noise_std),
            noise_corr=noise_corr,
            noise_p=self.noise_p,
        )


@dataclass(frozen=True)
class Recipe:
    """How a run optimises: every value a recipe sets, in one place.

    Attributes
    ----------
    name : str
    optimizer : {"adam", "adamw"}
    lr, weight_decay : float
        Defaults of `TrainConfig.lr` and ``weight_decay``.
    decay_norms_and_biases : bool
        Whether weight decay also applies to one-dimensional parameters.
    warmup_cosine : bool
        Linear warm-up over ``warmup`` of the budget, then a cosine to 0;
        False: a constant learning rate.
    warmup : float
    standardise : bool
        Train on ``(z - mean) / std`` of the training depths.
    ema_decay : float or None
        Decay of the weights' moving average (`microdepth.schedule.ModelEMA`).
    augment : Augmentation or None
    physics_cache : bool
        Compute the physics features of the training frames once, before
        the first epoch (`microdepth.train._physics_cache`).
    physics_augmented : bool
        With ``physics_cache``: measure the physics features of each
        training batch on the augmented images the CNN sees (only the
        robot boxes are cached), not on the recorded frames.
    fusion : str
        Default of `TrainConfig.fusion`: how a fused model joins its physics
        features to the backbone's (`microdepth.models.FUSIONS`).
    model, image_size, epochs
        Defaults on CUDA.
    cpu_model, cpu_image_size : str, int
        Defaults on a CPU.
    cpu_time_limit_min : float or None
        Budget on a CPU when neither epochs nor a time limit is given.
    finetune_lr, finetune_warmup, finetune_frozen : float
        A run that starts from a microdepth checkpoint (``--weights
        pretrained`` or a checkpoint file) fine-tunes: its learning rate is
        ``finetune_lr`` times ``lr``, its warm-up ``finetune_warmup`` of the
        budget, and the backbone stays frozen (only the head learns) for the
        first ``finetune_frozen`` of the budget (`finetuned`).
    frozen : float
        Share of the budget with the backbone frozen (0 unless `finetuned`).
    """

    name: str
    optimizer: str
    lr: float
    weight_decay: float
    decay_norms_and_biases: bool
    warmup_cosine: bool
    warmup: float
    standardise: bool
    ema_decay: float | None
    augment: Augmentation | None
    physics_cache: bool
    physics_augmented: bool
    fusion: str
    model: str
    image_size: int
    epochs: int
    cpu_model: str
    cpu_image_size: int
    cpu_time_limit_min: float | None
    finetune_lr: float = 0.25
    finetune_warmup: float = 0.1
    finetune_frozen: float = 0.1
    frozen: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """The JSON record ``run.json`` keeps."""
        return asdict(self)

    def finetuned(self) -> Recipe:
        """This recipe as a fine-tune of a trained start (see ``finetune_*``).

        A recipe without a warm-up schedule (``paper``) keeps its constant
        learning rate, scaled, and never freezes.
        """
        frozen = self.finetune_frozen if self.warmup_cosine else 0.0
        warmup = self.finetune_warmup if self.warmup_cosine else self.warmup
        return replace(self, lr=self.lr * self.finetune_lr, warmup=warmup, frozen=frozen)


RECIPES: dict[str, Recipe] = {
    "paper": Recipe(
        name="paper",
        optimizer="adam",
        lr=1e-3,
        weight_decay=0.0,
        decay_norms_and_biases=True,
        warmup_cosine=False,
        warmup=0.0,
        standardise=False,
        ema_decay=None,
        augment=None,
        physics_cache=False,
        physics_augmented=False,
        fusion="concat",
        model="physics-resnet50",
        image_size=224,
        epochs=20,
        cpu_model="physics-resnet50",
        cpu_image_size=224,
        cpu_time_limit_min=None,
    ),
    "accurate": Recipe(
        name="accurate",
        optimizer="adamw",
        lr=2e-3,
        weight_decay=0.05,
        decay_norms_and_biases=False,
        warmup_cosine=True,
        warmup=0.05,
        standardise=True,
        ema_decay=0.998,
        augment=Augmentation(),
        physics_cache=True,
        physics_augmented=True,
        fusion="gated",
        model="resnet50",
        image_size=224,
        epochs=20,
        cpu_model="resnet-small",
        cpu_image_size=96,
        cpu_time_limit_min=10.0,
    ),
}


@functools.lru_cache(maxsize=8)
def camera_noise(preprocessing: Preprocessing) -> tuple[float, float]:
    """Noise standard deviation (full scale) and neighbour correlation of real frames.

    The six shipped real frames (`microdepth.samples`) prepared as the run
    prepares its frames (so the preprocessing's denoising and resizing are
    in the figure), measured by `microdepth.augment.estimate_camera_noise`.
    Computed once per preprocessing.
    """
    images = [prepare_frame(read_frame(p), preprocessing).image for p in real_frame_paths()]
    return estimate_camera_noise(images)


def make_optimizer(
    model: nn.Module, recipe: Recipe, *, lr: float, weight_decay: float
) -> torch.optim.Optimizer:
    """The recipe's optimizer over ``model``'s parameters.

    Adam over all parameters, or AdamW with two groups: weight decay on
    the weights of two or more dimensions and on a gated fusion's gate
    (``fuse_gate``, decayed towards the plain backbone), none on norms and
    biases (one-dimensional) unless ``decay_norms_and_biases``.
    """
    if recipe.optimizer == "adam":
        return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    params = [p for _, p in named]
    if recipe.decay_norms_and_biases:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    decay = [p for n, p in named if p.ndim > 1 or n.endswith("fuse_gate")]
    plain = [p for n, p in named if p.ndim <= 1 and not n.endswith("fuse_gate")]
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": weight_decay}, {"params": plain, "weight_decay": 0.0}],
        lr=lr,
    )


def _linear_head(model: nn.Module) -> nn.Linear:
    head = getattr(model, "head", None)
    if not isinstance(head, nn.Linear):
        raise TypeError(f"standardised training needs an nn.Linear head, got {type(head)}")
    return head


@torch.no_grad()
def unfold_standardisation(model: nn.Module, mean: float, std: float) -> None:
    """Undo `fold_standardisation`: a head that predicts um then predicts ``(z - mean) / std``.

    A fine-tune starts from a saved model, whose head predicts um; training
    targets are standardised, so the head is rescaled to them first. In place.
    """
    head = _linear_head(model)
    head.weight[0].div_(std)
    if head.bias is not None:
        head.bias[0].sub_(mean).div_(std)
        if head.out_features > 1:
            head.bias[1].sub_(2.0 * math.log(std))


@torch.no_grad()
def fold_standardisation(model: nn.Module, mean: float, std: float) -> None:
    """Rescale a head trained on ``(z - mean) / std`` so that it predicts z in um.

    The head is the model's final ``nn.Linear``: output 0 (the depth) gets
    ``w std`` and ``b std + mean``; a Gaussian head's log-variance (output
    1) gets ``+ 2 log std``. In place.
    """
    head = _linear_head(model)
    head.weight[0].mul_(std)
    if head.bias is not None:
        head.bias[0].mul_(std).add_(mean)
        if head.out_features > 1:
            head.bias[1].add_(2.0 * math.log(std))
