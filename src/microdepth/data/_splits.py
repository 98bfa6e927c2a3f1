"""Train/val/test splits of a dataset and the nested training fractions."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from microdepth._errors import ConfigError
from microdepth.io import DatasetIndex

#: Names of the three splits, in the order of `fractions`.
SPLIT_NAMES = ("train", "val", "test")
#: The OTMR protocol: 90 % train, 5 % validation, 5 % test.
OTMR_FRACTIONS = (0.9, 0.05, 0.05)
#: Training-set fractions of the paper's data-size study.
TRAINING_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.2)

_METHODS = ("random", "blocked")
_BLOCK_BY = ("auto", "scan", "order", "depth")
#: Default number of blocks when blocks are runs of frames or depth bands: each holds 5 %
#: of the frames (or of the depth range), so a 5 % validation or test split is one block.
_DEFAULT_N_BLOCKS = 20
#: The fewest frames a default block holds (fewer blocks on a small dataset).
MIN_BLOCK_FRAMES = 5


class BlockedSplitError(ConfigError):
    """A blocked split that cannot be made; ``problem`` says why, without the advice."""

    def __init__(self, problem: str, advice: str) -> None:
        self.problem = problem
        super().__init__(f"{problem}; {advice}")


def _default_blocks(n: int) -> int:
    """Blocks of a default blocked split of ``n`` frames: 20, fewer to keep 5 frames each."""
    return max(1, min(_DEFAULT_N_BLOCKS, n // MIN_BLOCK_FRAMES))


@dataclass(frozen=True, eq=False)
class Split:
    """Train, validation and test indices into a dataset of ``n`` frames.

    The three arrays are sorted, disjoint and together hold every index
    ``0..n-1`` exactly once.

    Attributes
    ----------
    train, val, test : (N_s,) int64 ndarray
        Frame indices of each split.
    method : {"random", "blocked"}
        How the split was made.
    seed : int
        Seed of the draw.
    fractions : tuple of 3 float
        Requested train, val, test fractions.
    params : dict
        Further settings of the draw (for ``blocked``: what the blocks are,
        their size, how many there were), recorded with a run.
    """

    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    method: str
    seed: int
    fractions: tuple[float, float, float]
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        parts = {}
        for name in SPLIT_NAMES:
            raw = np.asarray(getattr(self, name))
            if raw.size and not np.issubdtype(raw.dtype, np.integer):
                raise ConfigError(f"split '{name}' holds {raw.dtype} values; expected integers")
            arr = np.sort(raw.astype(np.int64).reshape(-1))
            arr.flags.writeable = False
            parts[name] = arr
            object.__setattr__(self, name, arr)
        everything = np.sort(np.concatenate(list(parts.values())))
        n = everything.size
        if n == 0:
            raise ConfigError("split holds no indices")
        if not np.array_equal(everything, np.arange(n)):
            dupes = np.unique(everything[1:][np.diff(everything) == 0])
            detail = (
                f"indices {dupes[:5].tolist()} sit in more than one split"
                if dupes.size
                else f"indices do not cover 0..{n - 1}"
            )
            raise ConfigError(f"not a valid split of {n} frames: {detail}")
        object.__setattr__(self, "fractions", tuple(float(f) for f in self.fractions))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "params", dict(self.params))

    @property
    def n(self) -> int:
        """Number of frames split."""
        return int(self.train.size + self.val.size + self.test.size)

    def sizes(self) -> dict[str, int]:
        """Number of frames in each split."""
        return {name: int(getattr(self, name).size) for name in SPLIT_NAMES}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready record of the split (method, seed, fractions, params, indices)."""
        return {
            "method": self.method,
            "seed": self.seed,
            "fractions": list(self.fractions),
            "n": self.n,
            "params": _json_ready(self.params),
            **{name: getattr(self, name).tolist() for name in SPLIT_NAMES},
        }

    @classmethod
    def from_dict(cls, record: Mapping[str, Any], *, n: int | None = None) -> Split:
        """Rebuild a split written by `to_dict`.

        Parameters
        ----------
        record : mapping
            As returned by `to_dict` (after a JSON round trip, say).
        n : int, optional
            Size of the dataset the split is meant for; a mismatch is an error.
        """
        missing = [k for k in ("method", "seed", "fractions", *SPLIT_NAMES) if k not in record]
        if missing:
            raise ConfigError(f"split record lacks {', '.join(missing)}")
        split = cls(
            train=np.asarray(record["train"], dtype=np.int64),
            val=np.asarray(record["val"], dtype=np.int64),
            test=np.asarray(record["test"], dtype=np.int64),
            method=str(record["method"]),
            seed=int(record["seed"]),
            fractions=tuple(record["fractions"]),
            params=dict(record.get("params", {})),
        )
        recorded_n = record.get("n")
        if recorded_n is not None and int(recorded_n) != split.n:
            raise ConfigError(f"split record says n={recorded_n} but holds {split.n} indices")
        if n is not None and split.n != n:
            raise ConfigError(
                f"split is for a dataset of {split.n} frames; this dataset has {n} frames"
            )
        return split


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


# --------------------------------------------------------------------------- splits


def split_indices(
    index_or_n: DatasetIndex | int,
    *,
    method: str = "random",
    fractions: Sequence[float] = OTMR_FRACTIONS,
    seed: int = 42,
    block_by: str = "auto",
    block_size: int | None = None,
    band_um: float | None = None,
    groups: Sequence[Any] | np.ndarray | None = None,
) -> Split:
    """Split a dataset into train, validation and test indices.

    Parameters
    ----------
    index_or_n : DatasetIndex or int
        The dataset, or just its number of frames (then ``blocked`` can only
        block by recording order or by explicit `groups`).
    method : {"random", "blocked"}
        ``random``: a seeded permutation cut by `fractions` (the OTMR
        protocol with the defaults). ``blocked``: blocks of frames (see
        `block_ids`) shuffled with the seed and handed out whole.
    fractions : 3 floats
        Train, val, test fractions; non-negative, summing to 1, train > 0.
    seed : int
        Seed of the permutation or of the block shuffle.
    block_by, block_size, band_um, groups
        What a block is, for ``blocked``; see `block_ids`.

    Returns
    -------
    Split

    Notes
    -----
    ``random`` cuts at the largest-remainder sizes of ``fractions * n``, and
    gives every split with a positive fraction at least one frame when
    ``n >= 3``. ``blocked`` hands the shuffled blocks out one at a time, each
    to the split that is furthest below its target size relative to that
    target, so every split with a positive fraction gets a block before any
    gets a second and the sizes come close to the fractions when blocks are
    small.

    Examples
    --------
    >>> s = split_indices(1000)
    >>> s.sizes()
    {'train': 900, 'val': 50, 'test': 50}
    """
    n = _dataset_size(index_or_n)
    fracs = _check_fractions(fractions)
    seed = _check_seed(seed)
    if method not in _METHODS:
        raise ConfigError(f"method={method!r}: expected one of {', '.join(_METHODS)}")
    if method == "random":
        if (
            block_by != "auto"
            or block_size is not None
            or band_um is not None
            or groups is not None
        ):
            raise ConfigError(
                "block_by, block_size, band_um and groups apply only to method='blocked'"
            )
        sizes = _split_sizes(n, fracs)
        perm = np.random.default_rng(seed).permutation(n)
        cuts = np.cumsum(sizes)[:-1]
        train, val, test = np.split(perm, cuts)
        return Split(train, val, test, method="random", seed=seed, fractions=fracs)

    blocks, params = _blocks(index_or_n, n, block_by, block_size, band_um, groups)
    n_blocks = int(blocks.max()) + 1
    n_active = sum(f > 0 for f in fracs)
    if n_blocks < n_active:
        raise BlockedSplitError(
            f"a blocked split into {n_active} non-empty parts needs at least {n_active} blocks; "
            f"blocking by {params['block_by']} gives {n_blocks}",
            "use a smaller block_size or band_um, or method='random'",
        )
    block_sizes = np.bincount(blocks, minlength=n_blocks)
    targets = np.asarray(fracs) * n
    owner = _assign_blocks(block_sizes, targets, np.random.default_rng(seed))
    split_of = owner[blocks]
    train, val, test = (np.flatnonzero(split_of == s) for s in range(3))
    params["n_blocks"] = n_blocks
    return Split(train, val, test, method="blocked", seed=seed, fractions=fracs, params=params)


def block_ids(
    index_or_n: DatasetIndex | int,
    *,
    block_by: str = "auto",
    block_size: int | None = None,
    band_um: float | None = None,
    groups: Sequence[Any] | np.ndarray | None = None,
) -> np.ndarray:
    """The block each frame belongs to in a ``blocked`` split.

    Parameters
    ----------
    index_or_n : DatasetIndex or int
        The dataset or its number of frames.
    block_by : {"auto", "scan", "order", "depth"}
        ``scan``: one block per scan id. ``order``: runs of `block_size`
        consecutive frames in recording order. ``depth``: bands of depth
        `band_um` wide, contiguous in depth. ``auto``: ``scan`` when the
        dataset holds several scans, else ``depth`` (``order`` for a frame
        count without an index, or with a `block_size`).
    block_size : int, optional
        Frames per run for ``order``; default ``ceil(n / B)`` with ``B =
        min(20, n // 5)`` blocks: each 5 % of the frames and at least
        `MIN_BLOCK_FRAMES` (5) frames long.
    band_um : float, optional
        Band width for ``depth``; default the depth range / ``B``: each band
        5 % of the range (fewer, wider bands below 100 frames).
    groups : (N,) array-like, optional
        Explicit block labels (any hashable values), overriding `block_by`.

    Returns
    -------
    (N,) int64 ndarray
        Block ids ``0..n_blocks-1``, numbered by first appearance.
    """
    n = _dataset_size(index_or_n)
    return _blocks(index_or_n, n, block_by, block_size, band_um, groups)[0]


def _blocks(
    index_or_n: DatasetIndex | int,
    n: int,
    block_by: str,
    block_size: int | None,
    band_um: float | None,
    groups: Sequence[Any] | np.ndarray | None,
) -> tuple[np.ndarray, dict[str, Any]]:
    index = index_or_n if isinstance(index_or_n, DatasetIndex) else None
    if block_by not in _BLOCK_BY:
        raise ConfigError(f"block_by={block_by!r}: expected one of {', '.join(_BLOCK_BY)}")
    if groups is not None:
        if block_by != "auto" or block_size is not None or band_um is not None:
            raise ConfigError("give either groups or block_by/block_size/band_um, not both")
        labels = np.asarray(groups)
        if labels.shape != (n,):
            raise ConfigError(f"groups has shape {labels.shape}; expected ({n},), one per frame")
        return _first_appearance_ids(labels), {"block_by": "groups"}
    if block_by == "auto":
        several_scans = index is not None and len(np.unique(index.scan)) > 1
        if several_scans:
            block_by = "scan"
        elif block_size is not None or index is None:
            block_by = "order"  # a block size gives runs of frames
        else:
            block_by = "depth"
    if block_by != "order" and block_size is not None:
        raise ConfigError(f"block_size applies to block_by='order', not {block_by!r}")
    if block_by != "depth" and band_um is not None:
        raise ConfigError(f"band_um applies to block_by='depth', not {block_by!r}")
    if block_by in ("scan", "depth") and index is None:
        raise ConfigError(
            f"block_by={block_by!r} needs a DatasetIndex (scan ids, depths), not a frame count"
        )
    if block_by == "scan":
        assert index is not None
        return _first_appearance_ids(index.scan), {"block_by": "scan"}
    if block_by == "order":
        size = math.ceil(n / _default_blocks(n)) if block_size is None else block_size
        if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 1:
            raise ConfigError(f"block_size={block_size!r}: expected an integer >= 1 (frames)")
        return np.arange(n, dtype=np.int64) // int(size), {
            "block_by": "order",
            "block_size": int(size),
        }
    assert index is not None
    depth = index.depth_um
    lo, hi = float(depth.min()), float(depth.max())
    width = (hi - lo) / _default_blocks(n) if band_um is None else float(band_um)
    if band_um is not None and not (math.isfinite(width) and width > 0):
        raise ConfigError(f"band_um={band_um!r}: expected a positive width in um")
    if width <= 0:  # every frame at one depth: one band
        bands = np.zeros(n, np.int64)
    else:
        bands = np.floor((depth - lo) / width).astype(np.int64)
        bands = np.minimum(bands, max(math.ceil((hi - lo) / width) - 1, 0))
    return _first_appearance_ids(bands), {"block_by": "depth", "band_um": width}


def _first_appearance_ids(labels: np.ndarray) -> np.ndarray:
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(first.size, np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    return rank[inverse.reshape(-1)]


def _assign_blocks(
    block_sizes: np.ndarray, targets: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Split id (0 train, 1 val, 2 test) of each block, greedy on relative deficit."""
    owner = np.full(block_sizes.size, -1, np.int64)
    counts = np.zeros(3)
    active = [s for s in range(3) if targets[s] > 0]
    for b in rng.permutation(block_sizes.size):
        # ties go to the smallest target, so val and test get a block before
        # train takes a second one
        s = max(active, key=lambda s: ((targets[s] - counts[s]) / targets[s], -targets[s], -s))
        owner[b] = s
        counts[s] += block_sizes[b]
    return owner


def _split_sizes(n: int, fractions: tuple[float, float, float]) -> np.ndarray:
    raw = np.asarray(fractions) * n
    sizes = np.floor(raw).astype(np.int64)
    order = np.argsort(-(raw - sizes), kind="stable")
    sizes[order[: n - int(sizes.sum())]] += 1
    positive = [s for s in range(3) if fractions[s] > 0]
    if n >= len(positive):
        for s in positive:
            if sizes[s] == 0:
                sizes[int(np.argmax(sizes))] -= 1
                sizes[s] = 1
    return sizes


def _dataset_size(index_or_n: DatasetIndex | int) -> int:
    if isinstance(index_or_n, DatasetIndex):
        n = len(index_or_n)
    elif isinstance(index_or_n, bool) or not isinstance(index_or_n, int | np.integer):
        raise ConfigError(
            f"index_or_n: expected a DatasetIndex or a frame count, got {type(index_or_n).__name__}"
        )
    else:
        n = int(index_or_n)
    if n < 1:
        raise ConfigError(f"cannot split a dataset of {n} frames")
    return n


def _check_fractions(fractions: Sequence[float]) -> tuple[float, float, float]:
    try:
        fracs = tuple(float(f) for f in fractions)
    except (TypeError, ValueError):
        raise ConfigError(
            f"fractions={fractions!r}: expected three numbers (train, val, test)"
        ) from None
    if len(fracs) != 3 or not all(math.isfinite(f) and f >= 0 for f in fracs):
        raise ConfigError(
            f"fractions={fractions!r}: expected three non-negative numbers (train, val, test)"
        )
    if abs(sum(fracs) - 1.0) > 1e-6 or fracs[0] <= 0:
        raise ConfigError(
            f"fractions={fractions!r}: must sum to 1 with a positive train fraction, "
            "e.g. (0.9, 0.05, 0.05)"
        )
    return fracs[0], fracs[1], fracs[2]


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"seed={seed!r}: expected an integer >= 0")
    return int(seed)


# --------------------------------------------------------------------------- fractions


def training_subset(
    split: Split | Sequence[int] | np.ndarray, fraction: float, *, seed: int = 42
) -> np.ndarray:
    """A fraction of the training indices, for the data-size study.

    Subsets drawn with one seed are nested: the 20 % subset lies inside the
    40 % one, which lies inside the 60 % one, and so on, because each is a
    prefix of the same seeded permutation of the (sorted) training indices.
    Validation and test indices are never touched.

    Parameters
    ----------
    split : Split or (N_train,) array-like of int
        The split (its ``train`` part is used) or the training indices.
    fraction : float
        In (0, 1]; the subset holds ``round(fraction * N_train)`` indices, at
        least one.
    seed : int
        Seed of the permutation.

    Returns
    -------
    (M,) int64 ndarray
        Sorted training indices.

    Examples
    --------
    >>> s = split_indices(100)
    >>> small, large = training_subset(s, 0.2), training_subset(s, 0.4)
    >>> bool(np.isin(small, large).all()), small.size, large.size
    (True, 18, 36)
    """
    train = np.sort(np.asarray(split.train if isinstance(split, Split) else split, np.int64))
    try:
        frac = float(fraction)
    except (TypeError, ValueError):
        raise ConfigError(f"fraction={fraction!r}: expected a number in (0, 1]") from None
    if not 0.0 < frac <= 1.0:
        raise ConfigError(f"fraction={fraction!r}: expected a number in (0, 1]")
    if train.size == 0:
        raise ConfigError("training split is empty; nothing to draw a fraction from")
    seed = _check_seed(seed)
    k = max(1, min(train.size, math.floor(frac * train.size + 0.5)))
    order = np.random.default_rng(seed).permutation(train.size)
    return np.sort(train[order[:k]])
