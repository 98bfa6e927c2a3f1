"""Models built from others: the physics fusion and physics-only regressors, deep ensembles."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from microdepth._errors import ConfigError
from microdepth.models._base import DepthRegressor
from microdepth.physics import PhysicsBranch, locate_robots

#: How `PhysicsFusionRegressor` joins the physics features to the backbone's.
FUSIONS = ("concat", "mlp", "gated")


class PhysicsFusionRegressor(DepthRegressor):
    """The paper's model: physics features joined to the backbone's before the final linear layer.

    ``forward_features(images) = cat(backbone.forward_features(images),
    fuse(physics(images)))``; the head is a new ``nn.Linear`` over that
    concatenation. The backbone's own head is dropped. With ``fusion="concat"``
    (the paper's) ``fuse`` is the identity, width ``backbone.num_features +
    physics.num_features`` (2048 + 312 for ``physics-resnet50`` on the
    adaptive grid); with ``"mlp"`` the physics features get layers of their
    own, ``LayerNorm -> Linear -> GELU -> Linear`` to ``fusion_width``, width
    ``backbone.num_features + fusion_width``; ``"gated"`` is ``"mlp"`` times a
    scalar gate ``fuse_gate`` that starts at 0, so that the fused model's
    output is at first a function of the backbone's features alone and
    the physics term grows only where that lowers the loss (the recipes put
    weight decay on the gate, pulling it back to 0).

    Parameters
    ----------
    backbone : DepthRegressor
        Any model of this module except another fusion model.
    grid : str
        ``"adaptive"`` or ``"uniform:N"``, passed to `PhysicsBranch`.
    measures : {"paper", "signed"}
        The physics branch's measure set (`microdepth.physics.MEASURES`).
    fusion : {"concat", "mlp", "gated"}
        See above (`FUSIONS`).
    fusion_width : int
        Output width of the ``mlp`` fusion (and of its hidden layer).
    """

    def __init__(
        self,
        backbone: DepthRegressor,
        grid: str = "adaptive",
        *,
        measures: str = "paper",
        fusion: str = "concat",
        fusion_width: int = 64,
    ) -> None:
        if fusion not in FUSIONS:
            raise ConfigError(f"fusion must be one of {', '.join(FUSIONS)}, got {fusion!r}")
        super().__init__(backbone.image_size)
        backbone.head = nn.Identity()  # unused: the fused head replaces it
        self.backbone = backbone
        self.physics = PhysicsBranch(grid=grid, measures=measures)
        self.grid = grid
        self.fusion = fusion
        n_phys = int(self.physics.num_features)
        self.fuse: nn.Module = nn.Identity()
        self.fuse_gate: nn.Parameter | None = None
        if fusion == "gated":
            self.fuse_gate = nn.Parameter(torch.zeros(1))
        if fusion in ("mlp", "gated"):
            width = int(fusion_width)
            self.fuse = nn.Sequential(
                nn.LayerNorm(n_phys), nn.Linear(n_phys, width), nn.GELU(), nn.Linear(width, width)
            )
            n_phys = width
        self.num_features = backbone.num_features + n_phys
        self.head = nn.Linear(self.num_features, 1)

    uses_boxes = True

    def join(self, deep: torch.Tensor, phys: torch.Tensor) -> torch.Tensor:
        """(B, D) backbone and (B, P) normalised physics features -> (B, num_features)."""
        fused: torch.Tensor = self.fuse(phys.to(deep.dtype))
        if self.fuse_gate is not None:
            fused = fused * self.fuse_gate
        return torch.cat([deep, fused], dim=1)

    def forward_features(
        self,
        images: torch.Tensor,
        boxes: torch.Tensor | None = None,
        *,
        physics: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(B, D + F)`` features; ``physics`` ``(B, F)``: the branch's output, if known.

        Precomputed physics features (standardised, as `PhysicsBranch`
        returns them) skip the branch: training feeds those of its cache.
        """
        if physics is None:
            # The physics branch first: one thread, like the localisation before
            # it, so that work beside them (`microdepth.predict`'s frame check on
            # a second thread) is done before the backbone takes every core.
            # Focus measures reach ~1e6 (Tenengrad in 8-bit units): keep them out of fp16.
            with torch.autocast(device_type=images.device.type, enabled=False):
                physics = self.physics(images.float(), boxes)
        deep = self.backbone.forward_features(images)
        return self.join(deep, physics)

    def forward(
        self,
        images: torch.Tensor,
        boxes: torch.Tensor | None = None,
        *,
        return_log_var: bool = False,
        physics: torch.Tensor | None = None,
    ) -> Any:
        """As `DepthRegressor.forward`; ``physics`` ``(B, F)``: precomputed branch output."""
        if physics is None:
            return super().forward(images, boxes, return_log_var=return_log_var)
        self.check_input(images)
        feats = self.forward_features(images, boxes, physics=physics)
        return self.forward_head_dist(feats) if return_log_var else self.forward_head(feats)


class PhysicsOnlyRegressor(DepthRegressor):
    """Physics features alone through a small MLP (``312 -> 256 -> 64 -> 1`` by default)."""

    def __init__(
        self,
        image_size: int = 224,
        grid: str = "adaptive",
        hidden: tuple[int, ...] = (256, 64),
        measures: str = "paper",
    ) -> None:
        super().__init__(image_size)
        self.physics = PhysicsBranch(grid=grid, measures=measures)
        self.grid = grid
        layers: list[nn.Module] = []
        width = int(self.physics.num_features)
        for h in hidden:
            layers += [nn.Linear(width, int(h)), nn.ReLU(inplace=True)]
            width = int(h)
        self.mlp = nn.Sequential(*layers)
        self.num_features = width
        self.head = nn.Linear(width, 1)

    uses_boxes = True

    def forward_features(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> torch.Tensor:
        with torch.autocast(device_type=images.device.type, enabled=False):
            phys = self.physics(images.float(), boxes)
        out: torch.Tensor = self.mlp(phys)
        return out


class DeepEnsemble(DepthRegressor):
    """K independently trained models of one architecture, read as one estimator.

    `forward` returns the mean of the members' depths; `predict_with_sigma`
    also returns ``sigma = sqrt(mean_k var_k + mean_k (mu_k - mu)^2)``: the
    members' own variances (0 for point heads) plus the spread of their
    depths (population variance over the K members). For physics members the
    robot is located once and the boxes are shared.

    Parameters
    ----------
    members : sequence of DepthRegressor
        At least two, all built with the same `create_model` name and kwargs.
    """

    def __init__(self, members: Sequence[DepthRegressor]) -> None:
        members = list(members)
        if len(members) < 2:
            raise ConfigError(f"an ensemble needs at least 2 members, got {len(members)}")
        first = members[0]
        for k, m in enumerate(members[1:], start=1):
            if (m.model_name, m.model_kwargs) != (first.model_name, first.model_kwargs):
                raise ConfigError(
                    f"ensemble member {k} is {m.model_name} {m.model_kwargs}, member 0 is "
                    f"{first.model_name} {first.model_kwargs}; members must share one architecture"
                )
        super().__init__(first.image_size)
        self.members = nn.ModuleList(members)
        self.num_features = first.num_features
        self.head = nn.Identity()
        self.head_type = first.head_type
        self.uses_boxes = first.uses_boxes
        self.model_name = first.model_name
        self.model_kwargs = dict(first.model_kwargs)

    @property
    def size(self) -> int:
        """Number of members K."""
        return len(self.members)

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        raise ConfigError("an ensemble has no single feature vector; use its members")

    def _boxes(self, images: torch.Tensor, boxes: torch.Tensor | None) -> torch.Tensor | None:
        if boxes is not None or not self.uses_boxes:
            return boxes
        located, _ = locate_robots(images[:, 0])
        return located.to(images.device)

    def member_outputs(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's depth and variance, ``(K, B)`` each (variance 0 for point heads)."""
        self.check_input(images)
        boxes = self._boxes(images, boxes)
        means, variances = [], []
        for m in self.members:
            member: DepthRegressor = m  # type: ignore[assignment]
            mean, sigma = member.predict_with_sigma(images, boxes)
            means.append(mean)
            variances.append(torch.nan_to_num(sigma * sigma, nan=0.0))
        return torch.stack(means), torch.stack(variances)

    def forward(
        self,
        images: torch.Tensor,
        boxes: torch.Tensor | None = None,
        *,
        return_log_var: bool = False,
    ) -> Any:
        if return_log_var:
            mean, sigma = self.predict_with_sigma(images, boxes)
            return mean, 2.0 * torch.log(sigma)
        self.check_input(images)
        boxes = self._boxes(images, boxes)
        return torch.stack([m(images, boxes) for m in self.members]).mean(0)

    def predict_with_sigma(
        self, images: torch.Tensor, boxes: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        means, variances = self.member_outputs(images, boxes)
        mean = means.mean(0)
        var = variances.mean(0) + ((means - mean) ** 2).mean(0)
        return mean, torch.sqrt(var)
