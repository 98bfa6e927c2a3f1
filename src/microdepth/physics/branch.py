"""The physics branch: frames -> robot boxes -> grid cells -> focus features.

`extract_features` is the functional form (raw features, no normalisation);
`PhysicsBranch` is the `nn.Module` the fused models use, which adds log1p and
standardisation with training-set statistics held as buffers.
`features_for_files` runs the branch over frame files, keeping every good
result when some files are bad.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from microdepth._errors import FrameError, InputError
from microdepth.io import read_frame
from microdepth.physics.focus import (
    METRICS,
    NUM_METRICS,
    as_float_frames,
    check_frames,
    focus_features,
)
from microdepth.physics.grids import GridSpec, grid_partition, localise, parse_grid
from microdepth.physics.preprocess import OUT_SIZE, ROI_SIZE, preprocess_frame, to_uint8
from microdepth.physics.signed import SIGNED_METRICS, signed_features

__all__ = [
    "MEASURES",
    "STD_FLOOR",
    "FeatureTable",
    "PhysicsBranch",
    "extract_features",
    "feature_names",
    "features_for_files",
    "locate_robots",
    "measure_names",
]


#: Measure sets per cell: ``paper`` (the six focus measures, even in z; the
#: reproduction's default) and ``signed`` (those six, then the two odd in z of
#: `microdepth.physics.signed`).
MEASURES: dict[str, tuple[str, ...]] = {"paper": METRICS, "signed": METRICS + SIGNED_METRICS}


def measure_names(measures: str = "paper") -> tuple[str, ...]:
    """The per-cell measure names of a measure set (a key of `MEASURES`)."""
    if measures not in MEASURES:
        raise InputError(f"measures must be one of {', '.join(MEASURES)}, got {measures!r}")
    return MEASURES[measures]


def feature_names(grid: str | GridSpec = "adaptive", measures: str = "paper") -> list[str]:
    """Column names ``c{cell:02d}_{metric}`` in feature order (cell-major)."""
    spec = parse_grid(grid)
    names = measure_names(measures)
    return [f"c{cell:02d}_{metric}" for cell in range(spec.num_cells) for metric in names]


def locate_robots(
    frames: torch.Tensor, *, expand: float = 1.2
) -> tuple[torch.Tensor, torch.Tensor]:
    """Robot boxes of a batch of (B, H, W) frames: uint8, or float in [0, 1].

    Returns
    -------
    boxes : (B, 4) int64 (row0, col0, row1, col1)
    found : (B,) bool
    """
    arr = frames.detach().cpu()
    if arr.dtype == torch.uint8:
        u8 = arr.numpy()
    else:  # as one 2-D array, which to_uint8 converts in one OpenCV call
        flat = arr.to(torch.float32).reshape(-1, arr.shape[-1]).numpy()
        u8 = to_uint8(flat).reshape(arr.shape)
    boxes = np.empty((len(u8), 4), np.int64)
    found = np.empty(len(u8), bool)
    for i, frame in enumerate(u8):  # OpenCV contours work one image at a time
        loc = localise(frame, expand=expand)
        boxes[i] = loc.box
        found[i] = loc.found
    return torch.from_numpy(boxes), torch.from_numpy(found)


def extract_features(
    frames: np.ndarray | torch.Tensor,
    grid: str | GridSpec = "adaptive",
    *,
    boxes: np.ndarray | torch.Tensor | None = None,
    engine: str = "auto",
    measures: str = "paper",
) -> torch.Tensor:
    """Raw focus features of a batch of frames on a grid.

    Parameters
    ----------
    frames : (B, H, W) uint8 ndarray, or (B, 1, H, W) / (B, H, W) float tensor in [0, 1]
        Used as given: no crop, no denoising (see `microdepth.physics.preprocess`).
    grid : str
        ``"adaptive"`` (robot localised in each frame), ``"adaptive:FxC"`` or
        ``"uniform:N"``; ``"uniform:1"`` gives the six whole-frame measures.
    boxes : (B, 4), optional
        Robot boxes for the adaptive grid, if already known (skips localisation).
    engine : {"auto", "torch", "fused"}
        Implementation of the focus measures (see `microdepth.physics.focus.focus_features`).
    measures : {"paper", "signed"}
        The measure set (`MEASURES`): the six focus measures, or those and the
        two signed ones of `microdepth.physics.signed` (the robot boxes then also give
        the background level, for any grid).

    Returns
    -------
    (B, cells, M) float32 tensor on the frames' device, M = 6 (``paper``) or
    8 (``signed``), metrics in ``MEASURES[measures]`` order, cells in the
    grid's slot order, raw scale (no log, no standardisation).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> extract_features(rng.integers(0, 255, (2, 64, 64), dtype=np.uint8), "uniform:2").shape
    torch.Size([2, 4, 6])
    """
    spec = parse_grid(grid)
    signed = measure_names(measures) != METRICS
    raw = (
        torch.from_numpy(np.ascontiguousarray(frames)) if isinstance(frames, np.ndarray) else frames
    )
    x = check_frames(raw)  # (B, H, W), dtype kept: uint8 is never converted here
    b, h, w = x.shape
    if (spec.kind == "adaptive" or signed) and boxes is None:
        boxes, _ = locate_robots(x if x.dtype == torch.uint8 else as_float_frames(x))
    part = grid_partition(spec, (h, w), boxes, batch=b, device=x.device)
    paper = focus_features(raw, part, engine=engine)
    if not signed:
        return paper
    assert boxes is not None  # located above
    odd = signed_features(as_float_frames(x), part, torch.as_tensor(boxes))
    return torch.cat((paper, odd.to(paper.device)), dim=-1)


#: Smallest spread over the training set, in transformed (log1p) units, by which
#: `PhysicsBranch.fit_normalisation` divides a feature: a thousandth of a gray level
#: on a small feature, far above float32 rounding of the measures (about 1e-6 there)
#: and far below any spread that tells depths apart. Smaller spreads get 1.
STD_FLOOR = 1e-3


class PhysicsBranch(nn.Module):
    """Physics features as a network branch: (B, 1, H, W) frames -> (B, cells * M).

    The features are computed without gradient (they are inputs, like the
    image), transformed (log1p for the six focus measures, which span
    1e-3..1e6; the signed measures, dimensionless and of either sign, as they
    are) and standardised with ``feature_mean`` and ``feature_std``, buffers
    fitted on the training set (`fit_normalisation`) and saved with the model.

    Parameters
    ----------
    grid : str
        Any grid `parse_grid` accepts.
    measures : {"paper", "signed"}
        The measure set (`MEASURES`): M = 6 or 8 per cell.
    """

    def __init__(self, grid: str | GridSpec = "adaptive", measures: str = "paper") -> None:
        super().__init__()
        self.spec = parse_grid(grid)
        self.grid = self.spec.name
        self.measures = measures
        self.num_metrics = len(measure_names(measures))
        self.num_cells = self.spec.num_cells
        self.num_features = self.num_cells * self.num_metrics
        self.feature_mean: torch.Tensor
        self.feature_std: torch.Tensor
        self.register_buffer("feature_mean", torch.zeros(self.num_features))
        self.register_buffer("feature_std", torch.ones(self.num_features))

    @torch.no_grad()
    def raw_features(self, images: torch.Tensor, boxes: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 1, H, W) images in [0, 1] -> (B, cells, M) raw features."""
        return extract_features(images, self.spec, boxes=boxes, measures=self.measures)

    def transform(self, raw: torch.Tensor) -> torch.Tensor:
        """(B, cells, M) raw features -> (B, cells * M): log1p of the six, the rest as they are."""
        if self.num_metrics == NUM_METRICS:
            return torch.log1p(raw.reshape(raw.shape[0], -1).clamp(min=0.0))
        even = torch.log1p(raw[..., :NUM_METRICS].clamp(min=0.0))
        return torch.cat((even, raw[..., NUM_METRICS:]), dim=-1).reshape(raw.shape[0], -1)

    def normalise(self, raw: torch.Tensor) -> torch.Tensor:
        """(B, cells, M) raw features -> (B, cells * M) standardised features."""
        return (self.transform(raw) - self.feature_mean) / self.feature_std

    @torch.no_grad()
    def fit_normalisation(self, raw: torch.Tensor) -> None:
        """Set the standardisation buffers from (N, cells, M) raw training features."""
        if raw.ndim != 3 or raw.shape[1:] != (self.num_cells, self.num_metrics):
            raise InputError(
                f"raw: expected (N, {self.num_cells}, {self.num_metrics}) features, "
                f"got {tuple(raw.shape)}"
            )
        flat = self.transform(raw.to(torch.float64))
        mean = flat.mean(0)
        std = flat.std(0, unbiased=False)
        # Features that barely vary over the training set (a coarse cell always
        # covered by the robot; the Laplacian mean of a flat background, ~1e-5,
        # whose spread is float32 rounding of cancelling sums) carry no
        # information: divided by that spread, the rounding of each engine
        # (compiled kernel, torch, ONNX) would reach the depth. Keep them near zero.
        std = torch.where(std > STD_FLOOR, std, torch.ones_like(std))
        self.feature_mean.copy_(mean.to(self.feature_mean.dtype))
        self.feature_std.copy_(std.to(self.feature_std.dtype))

    def forward(self, images: torch.Tensor, boxes: torch.Tensor | None = None) -> torch.Tensor:
        return self.normalise(self.raw_features(images, boxes))

    def extra_repr(self) -> str:
        return f"grid={self.grid!r}, measures={self.measures!r}, num_features={self.num_features}"


@dataclass
class FeatureTable:
    """Result of `features_for_files`: good rows plus the files that failed."""

    files: list[Path] = field(default_factory=list)
    features: list[np.ndarray] = field(default_factory=list)  # each (cells, M)
    found: list[bool] = field(default_factory=list)
    failures: list[tuple[Path, str]] = field(default_factory=list)


def _load_for_features(
    path: Path, preprocess: bool, out_size: int, roi_size: int | None
) -> np.ndarray:
    frame = read_frame(path)
    if float(frame.max() - frame.min()) == 0.0:
        raise FrameError(
            path, f"image is constant (every pixel = {frame.flat[0]:.4g}); nothing to see"
        )
    if preprocess:
        return preprocess_frame(frame, roi_size=roi_size, out_size=out_size, source=path).image
    return frame


def features_for_files(
    paths: Iterable[str | os.PathLike[str]],
    grid: str | GridSpec = "adaptive",
    *,
    preprocess: bool = True,
    out_size: int = OUT_SIZE,
    roi_size: int | None = ROI_SIZE,
    batch_size: int = 64,
    progress: bool = False,
    measures: str = "paper",
) -> FeatureTable:
    """Physics features of frame files; a bad file is recorded, never fatal.

    Frames of equal size are batched together. With ``preprocess`` each frame
    goes through `microdepth.physics.preprocess.preprocess_frame` first (ROI and
    resize, so all frames end up ``out_size`` square); without it the frame
    is used as read. ``measures`` picks the measure set (`MEASURES`).
    """
    spec = parse_grid(grid)
    measure_names(measures)  # a bad name fails before any file is read
    table = FeatureTable()
    done: dict[int, tuple[Path, np.ndarray, bool]] = {}
    pending: list[tuple[int, Path, np.ndarray]] = []

    def flush() -> None:
        by_shape: dict[tuple[int, ...], list[tuple[int, Path, np.ndarray]]] = {}
        for item in pending:
            by_shape.setdefault(item[2].shape, []).append(item)
        for items in by_shape.values():
            x = torch.from_numpy(np.stack([a for _, _, a in items]))
            found = torch.ones(len(items), dtype=torch.bool)
            boxes = None
            if spec.kind == "adaptive" or measures != "paper":
                boxes, found = locate_robots(x)
            feats = extract_features(x, spec, boxes=boxes, measures=measures).numpy()
            for k, (i, p, _) in enumerate(items):
                done[i] = (p, feats[k], bool(found[k]))
        pending.clear()

    path_list: Sequence[Path] = [Path(p) for p in paths]
    for i, p in enumerate(tqdm(path_list, desc="features", unit="frame", disable=not progress)):
        try:
            pending.append((i, p, _load_for_features(p, preprocess, out_size, roi_size)))
        except FrameError as exc:
            table.failures.append((p, exc.problem))
        if len(pending) >= batch_size:
            flush()
    flush()
    for i in sorted(done):
        p, feats, found = done[i]
        table.files.append(p)
        table.features.append(feats)
        table.found.append(found)
    return table
