"""The one frame -> network image path, and torch datasets of labelled frames."""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from microdepth._errors import ConfigError, FieldError, FrameError, InputError
from microdepth.data._splits import Split, training_subset
from microdepth.io import DatasetIndex, to_gray
from microdepth.physics.preprocess import PreprocessResult, preprocess_frame

#: The preprocessing chain `prepare_frame` runs: ``chain(frame, *, roi_size, out_size, source)``.
PreprocessChain = Callable[..., PreprocessResult]


@dataclass(frozen=True)
class Preprocessing:
    """How frames become network images; a checkpoint stores it as ``preprocess``.

    Attributes
    ----------
    enabled : bool
        Run `microdepth.physics.preprocess.preprocess_frame` (denoise, locate the
        robot, crop a ``roi_size`` ROI around it, resize to ``image_size``).
        When False, frames are only resized (``cv2.INTER_AREA``) to
        ``image_size`` if they differ, aspect ratio not kept.
    roi_size : int
        Side of the region cropped around the robot, px of the frame.
    image_size : int
        Side S of the square network image, px.

    Raises
    ------
    FieldError
        A size that is not an integer of at least 8 pixels.
    """

    enabled: bool = True
    roi_size: int = 256
    image_size: int = 224

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool | np.bool_):
            raise FieldError("enabled", "true or false", self.enabled)
        object.__setattr__(self, "enabled", bool(self.enabled))
        for name in ("roi_size", "image_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 8:
                raise FieldError(name, "an integer >= 8 (pixels)", value)
            object.__setattr__(self, name, int(value))

    def to_dict(self) -> dict[str, bool | int]:
        """The JSON record: ``enabled``, ``roi_size``, ``image_size``."""
        return {"enabled": self.enabled, "roi_size": self.roi_size, "image_size": self.image_size}


class PreparedFrame(NamedTuple):
    """A frame made ready for the network (a named pair: ``image, roi = prepared``).

    Attributes
    ----------
    image : (S, S) float32 ndarray in [0, 1]
        The network image.
    roi : (row0, col0, row1, col1)
        The region of the frame the image shows (half-open, frame pixels; the
        whole frame without preprocessing).
    """

    image: np.ndarray
    roi: tuple[int, int, int, int]


def prepare_frame(
    frame: np.ndarray,
    preprocessing: Preprocessing,
    *,
    source: object = "frame",
    chain: PreprocessChain = preprocess_frame,
) -> PreparedFrame:
    """One frame -> its network image, as ``preprocessing`` says.

    Parameters
    ----------
    frame : (H, W) or (H, W, C) ndarray
        Any dtype `microdepth.io.to_gray` reads.
    preprocessing : Preprocessing
        The record of how the model's frames were prepared.
    source : str
        Names the frame in error messages (a file, a page).
    chain : callable
        The preprocessing chain (`microdepth.physics.preprocess.preprocess_frame`).

    Returns
    -------
    PreparedFrame
        ``image`` (S, S) float32 in [0, 1] and its ``roi`` in the frame.

    Raises
    ------
    FrameError
        Naming ``source``: not one frame, a chain that fails on it (a constant
        frame, say), or a prepared image with non-finite pixels.
    """
    arr = np.asarray(frame)
    if arr.ndim not in (2, 3):
        raise FrameError(source, f"expected one (H, W) or (H, W, C) frame, got shape {arr.shape}")
    size = preprocessing.image_size
    if preprocessing.enabled:
        try:
            result = chain(arr, roi_size=preprocessing.roi_size, out_size=size, source=source)
        except InputError as exc:
            problem = exc.problem if isinstance(exc, FrameError) else str(exc)
            raise FrameError(source, f"preprocessing failed: {problem}") from exc
        image: np.ndarray = np.asarray(result.image, np.float32)
        r0, c0, r1, c1 = (int(v) for v in result.roi)
    else:
        gray = to_gray(arr, source=source)
        r0, c0, r1, c1 = 0, 0, gray.shape[0], gray.shape[1]
        image = (
            gray
            if gray.shape == (size, size)
            else cv2.resize(gray, (size, size), interpolation=cv2.INTER_AREA)
        )
    if image.shape != (size, size):
        raise FrameError(source, f"prepared image has shape {image.shape}; expected {size}x{size}")
    if not np.all(np.isfinite(image)):
        raise FrameError(source, "prepared image holds NaN or Inf pixels")
    return PreparedFrame(np.clip(image, 0.0, 1.0).astype(np.float32, copy=False), (r0, c0, r1, c1))


class FrameDataset(Dataset[tuple[torch.Tensor, torch.Tensor]]):
    """Labelled frames as ``(image, depth_um)`` tensors for a DataLoader.

    Parameters
    ----------
    index : DatasetIndex
        Where the frames are and their labels.
    indices : (M,) array-like of int, optional
        Which frames of `index` this dataset serves (a split); all by default.
    preprocess, image_size, roi_size
        The `Preprocessing` record's ``enabled``, ``image_size`` and
        ``roi_size``: frames go through `prepare_frame` with it.
    cache : bool
        Keep each prepared (S, S) frame in memory after its first use, so
        epochs after the first skip reading and preprocessing (a few thousand
        224x224 float32 frames take a few hundred MB). With DataLoader
        workers each worker fills its own cache; call `preload` first to fill
        it once in the main process.
    transform : callable, optional
        Applied to the (1, S, S) image tensor on every access, after the
        cache (augmentation).
    chain : callable
        The preprocessing chain `prepare_frame` runs
        (`microdepth.physics.preprocess.preprocess_frame`).

    Returns (per item)
    ------------------
    image : (1, S, S) float32 tensor in [0, 1]
    depth_um : () float32 tensor

    Raises
    ------
    FrameError
        On access, naming the file (and TIFF page) of a frame that cannot be
        read or preprocessed.
    """

    def __init__(
        self,
        index: DatasetIndex,
        indices: Sequence[int] | np.ndarray | None = None,
        *,
        preprocess: bool = True,
        image_size: int = 224,
        roi_size: int = 256,
        cache: bool = False,
        transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
        chain: PreprocessChain = preprocess_frame,
    ) -> None:
        if not isinstance(index, DatasetIndex):
            raise ConfigError(f"index: expected a DatasetIndex, got {type(index).__name__}")
        self.preprocessing = Preprocessing(bool(preprocess), roi_size, image_size)
        n = len(index)
        idx = np.arange(n) if indices is None else np.asarray(indices).reshape(-1)
        if idx.size and not np.issubdtype(idx.dtype, np.integer):
            raise ConfigError(f"indices hold {idx.dtype} values; expected integers")
        idx = idx.astype(np.int64)
        bad = idx[(idx < 0) | (idx >= n)]
        if bad.size:
            raise ConfigError(
                f"indices {bad[:5].tolist()} out of range for a dataset of {n} frame(s)"
            )
        self.index = index
        self.indices = idx
        self.preprocess = self.preprocessing.enabled
        self.image_size = self.preprocessing.image_size
        self.roi_size = self.preprocessing.roi_size
        self.cache = bool(cache)
        self.transform = transform
        self.chain = chain
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return int(self.indices.size)

    @property
    def depth_um(self) -> np.ndarray:
        """(M,) float64 depth labels of the frames served, in order."""
        return self.index.depth_um[self.indices]

    def frame(self, k: int) -> np.ndarray:
        """Prepared (S, S) float32 image of item `k`, from the cache when there."""
        i = int(self.indices[self._check(k)])
        if i in self._cache:
            return self._cache[i]
        image = self._prepare(i)
        if self.cache:
            image.flags.writeable = False
            self._cache[i] = image
        return image

    def __getitem__(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        k = self._check(k)
        image = torch.from_numpy(np.array(self.frame(k), np.float32, copy=True))[None]
        if self.transform is not None:
            image = self.transform(image)
        depth = torch.tensor(float(self.index.depth_um[self.indices[k]]), dtype=torch.float32)
        return image, depth

    def preload(self, *, progress: bool = False) -> None:
        """Prepare every frame into the cache now (requires ``cache=True``)."""
        if not self.cache:
            raise ConfigError("preload needs cache=True")
        items = range(len(self))
        if progress:
            items = tqdm(items, desc="frames", unit="frame")
        for k in items:
            self.frame(k)

    def _check(self, k: int) -> int:
        k = operator.index(k)
        n = len(self)
        if not -n <= k < n:
            raise IndexError(f"item {k} out of range for a dataset of {n} item(s)")
        return k + n if k < 0 else k

    def _prepare(self, i: int) -> np.ndarray:
        name = self.index.frame_name(i)
        return prepare_frame(
            self.index.load(i), self.preprocessing, source=name, chain=self.chain
        ).image


def split_datasets(
    index: DatasetIndex,
    split: Split,
    *,
    train_fraction: float = 1.0,
    fraction_seed: int = 42,
    **dataset_options: Any,
) -> dict[str, FrameDataset]:
    """One `FrameDataset` per split, the training one cut to `train_fraction`.

    `dataset_options` go to every `FrameDataset` (``preprocess``,
    ``image_size``, ``cache``...). A `transform` is applied to the training
    set only.
    """
    if split.n != len(index):
        raise ConfigError(
            f"split is for a dataset of {split.n} frames; this dataset has {len(index)} frames"
        )
    transform = dataset_options.pop("transform", None)
    train = training_subset(split, train_fraction, seed=fraction_seed)
    return {
        "train": FrameDataset(index, train, transform=transform, **dataset_options),
        "val": FrameDataset(index, split.val, **dataset_options),
        "test": FrameDataset(index, split.test, **dataset_options),
    }


class _HoldsPreprocessing(Protocol):
    """A record that holds a `Preprocessing` (a checkpoint's metadata)."""

    @property
    def preprocessing(self) -> Preprocessing: ...


def frame_dataset(
    index: DatasetIndex, indices: Any, preprocessing: Preprocessing | _HoldsPreprocessing
) -> FrameDataset:
    """The cached `FrameDataset` of ``indices``, prepared as a `Preprocessing` record says.

    ``preprocessing`` is the record, or a checkpoint's metadata
    (`microdepth._checkpoint.CheckpointMeta`) holding it.
    """
    pre = preprocessing if isinstance(preprocessing, Preprocessing) else preprocessing.preprocessing
    return FrameDataset(
        index,
        np.asarray(indices, np.int64).reshape(-1),
        image_size=pre.image_size,
        preprocess=pre.enabled,
        roi_size=pre.roi_size,
        cache=True,
    )
