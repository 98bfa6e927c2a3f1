"""Tests for microdepth.data: splits, training fractions and the frame dataset."""

from __future__ import annotations

import itertools
import json
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from microdepth._errors import ConfigError, FrameError
from microdepth.data import (
    MIN_BLOCK_FRAMES,
    TRAINING_FRACTIONS,
    FrameDataset,
    Preprocessing,
    Split,
    block_ids,
    prepare_frame,
    split_datasets,
    split_indices,
    training_subset,
)
from microdepth.io import DatasetIndex, read_dataset, read_frame
from microdepth.physics.preprocess import preprocess_frame
from microdepth.samples import real_frame_paths


def make_index(depth_um: np.ndarray, scan: np.ndarray | None = None) -> DatasetIndex:
    n = len(depth_um)
    return DatasetIndex(
        paths=tuple(Path(f"f{i:05d}.png") for i in range(n)),
        page=np.full(n, -1),
        depth_um=depth_um,
        scan=np.zeros(n, np.int64) if scan is None else scan,
    )


def assert_partition(split: Split, n: int) -> None:
    parts = [split.train, split.val, split.test]
    everything = np.concatenate(parts)
    assert everything.size == n
    np.testing.assert_array_equal(np.sort(everything), np.arange(n))
    for part in parts:
        assert part.dtype == np.int64
        np.testing.assert_array_equal(part, np.sort(part))


def split_of_each(split: Split, n: int) -> np.ndarray:
    owner = np.full(n, -1)
    for s, part in enumerate((split.train, split.val, split.test)):
        owner[part] = s
    return owner


# --------------------------------------------------------------------------- random


class TestRandomSplit:
    def test_otmr_protocol_sizes_and_permutation(self) -> None:
        split = split_indices(1000)
        assert_partition(split, 1000)
        assert split.sizes() == {"train": 900, "val": 50, "test": 50}
        assert (split.method, split.seed, split.fractions) == ("random", 42, (0.9, 0.05, 0.05))
        perm = np.random.default_rng(42).permutation(1000)
        np.testing.assert_array_equal(split.train, np.sort(perm[:900]))
        np.testing.assert_array_equal(split.val, np.sort(perm[900:950]))
        np.testing.assert_array_equal(split.test, np.sort(perm[950:]))

    def test_seeded_and_deterministic(self) -> None:
        a, b = split_indices(200, seed=7), split_indices(200, seed=7)
        np.testing.assert_array_equal(a.test, b.test)
        assert not np.array_equal(a.test, split_indices(200, seed=8).test)

    def test_accepts_an_index(self) -> None:
        split = split_indices(make_index(np.linspace(-8, 8, 40)))
        assert split.sizes() == {"train": 36, "val": 2, "test": 2}

    def test_small_datasets_keep_every_split_non_empty(self) -> None:
        split = split_indices(5)
        assert_partition(split, 5)
        assert split.sizes() == {"train": 3, "val": 1, "test": 1}
        assert split_indices(1).sizes() == {"train": 1, "val": 0, "test": 0}

    def test_largest_remainder_sizes(self) -> None:
        assert split_indices(101, fractions=(0.7, 0.2, 0.1)).sizes() == {
            "train": 71,
            "val": 20,
            "test": 10,
        }
        assert split_indices(10, fractions=(0.8, 0.2, 0.0)).sizes() == {
            "train": 8,
            "val": 2,
            "test": 0,
        }

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"fractions": (0.9, 0.05)}, "three non-negative"),
            ({"fractions": (0.9, 0.2, 0.05)}, "must sum to 1"),
            ({"fractions": (0.0, 0.5, 0.5)}, "positive train"),
            ({"fractions": (1.1, -0.05, -0.05)}, "non-negative"),
            ({"method": "kfold"}, "expected one of random, blocked"),
            ({"seed": -1}, "seed=-1"),
            ({"block_size": 5}, "only to method='blocked'"),
        ],
    )
    def test_bad_options(self, kwargs: dict[str, object], match: str) -> None:
        with pytest.raises(ConfigError, match=match):
            split_indices(100, **kwargs)  # type: ignore[arg-type]

    def test_bad_sizes(self) -> None:
        with pytest.raises(ConfigError, match="0 frames"):
            split_indices(0)
        with pytest.raises(ConfigError, match="DatasetIndex or a frame count"):
            split_indices("100")  # type: ignore[arg-type]


class TestSplitRecord:
    def test_json_round_trip(self) -> None:
        split = split_indices(make_index(np.arange(60.0)), method="blocked", block_size=4)
        record = json.loads(json.dumps(split.to_dict()))
        assert record["method"] == "blocked" and record["seed"] == 42
        assert record["fractions"] == [0.9, 0.05, 0.05]
        assert record["params"] == {"block_by": "order", "block_size": 4, "n_blocks": 15}
        back = Split.from_dict(record, n=60)
        for name in ("train", "val", "test"):
            np.testing.assert_array_equal(getattr(back, name), getattr(split, name))
        assert back.params == split.params

    def test_wrong_dataset_size(self) -> None:
        record = split_indices(50).to_dict()
        with pytest.raises(ConfigError, match="dataset of 50 frames; this dataset has 49"):
            Split.from_dict(record, n=49)

    def test_overlap_and_gaps_rejected(self) -> None:
        with pytest.raises(ConfigError, match=r"indices \[2\] sit in more than one split"):
            Split(np.array([0, 1, 2]), np.array([2]), np.array([3]), "random", 0, (0.5, 0.25, 0.25))
        with pytest.raises(ConfigError, match=r"do not cover 0\.\.2"):
            Split(np.array([0, 1]), np.array([5]), np.array([], int), "random", 0, (1.0, 0, 0))
        with pytest.raises(ConfigError, match="lacks val, test"):
            Split.from_dict({"method": "random", "seed": 0, "fractions": [1, 0, 0], "train": [0]})


# --------------------------------------------------------------------------- blocked


class TestBlockedSplit:
    def test_runs_in_recording_order_stay_together(self) -> None:
        n = 1000
        split = split_indices(n, method="blocked")
        assert_partition(split, n)
        assert split.params == {"block_by": "order", "block_size": 50, "n_blocks": 20}
        owner = split_of_each(split, n)
        blocks = np.arange(n) // 50
        for b in range(20):
            assert len(set(owner[blocks == b])) == 1
        # equal blocks hit the targets exactly
        assert split.sizes() == {"train": 900, "val": 50, "test": 50}
        # held-out frames come in whole runs (one block of 50: no gap)
        assert np.count_nonzero(np.diff(split.val) != 1) == 0

    def test_block_size_option_and_no_straddling(self) -> None:
        n = 103
        split = split_indices(n, method="blocked", block_size=7, seed=3)
        assert_partition(split, n)
        owner = split_of_each(split, n)
        blocks = block_ids(n, block_size=7)
        np.testing.assert_array_equal(blocks, np.arange(n) // 7)
        for b in np.unique(blocks):
            assert len(set(owner[blocks == b])) == 1
        sizes = split.sizes()
        assert sizes["val"] >= 1 and sizes["test"] >= 1
        assert abs(sizes["train"] - 0.9 * n) <= 7

    def test_whole_scans_go_to_one_split(self) -> None:
        rng = np.random.default_rng(0)
        lengths = rng.integers(20, 40, size=12)
        scan = np.repeat(np.arange(100, 112), lengths)
        depth = np.concatenate([np.linspace(-8, 8, k) for k in lengths])
        index = make_index(depth, scan)
        split = split_indices(index, method="blocked", seed=5)
        assert split.params["block_by"] == "scan" and split.params["n_blocks"] == 12
        assert_partition(split, len(index))
        parts = [set(scan[p]) for p in (split.train, split.val, split.test)]
        assert all(parts)
        assert not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
        assert set.union(*parts) == set(range(100, 112))

    def test_few_scans_each_split_gets_one(self) -> None:
        scan = np.repeat([0, 1, 2], [50, 10, 10])
        split = split_indices(make_index(np.zeros(70), scan), method="blocked")
        assert sorted(len(set(scan[p])) for p in (split.train, split.val, split.test)) == [1, 1, 1]

    def test_one_scan_blocks_by_depth(self) -> None:
        split = split_indices(make_index(np.arange(200.0)), method="blocked")
        assert split.params == {"block_by": "depth", "band_um": 199 / 20, "n_blocks": 20}

    def test_one_scan_keeps_depth_neighbours_on_one_side(self) -> None:
        # one z-scan of 291 frames, 0.1 um apart, recorded out of depth order: the default
        # blocks are bands of contiguous depth, each 5 % of the range (about 15 frames), so
        # a held-out frame's depth neighbours are held out with it but at a band's edges
        rng = np.random.default_rng(3)
        depth = rng.permutation(np.arange(291) * 0.1)
        split = split_indices(make_index(depth), method="blocked", seed=0)
        assert split.params["block_by"] == "depth" and split.params["n_blocks"] == 20
        owner = split_of_each(split, 291)[np.argsort(depth)]  # in depth order
        changes = int(np.count_nonzero(np.diff(owner)))
        held_blocks = 2  # 5 % val and 5 % test: one band each
        assert changes <= 2 * held_blocks
        assert min(np.bincount(block_ids(make_index(depth)))) >= MIN_BLOCK_FRAMES

    def test_a_small_scan_gets_fewer_longer_blocks_or_none(self) -> None:
        split = split_indices(make_index(np.linspace(0, 3, 40)), method="blocked")
        assert split.params["n_blocks"] == 40 // MIN_BLOCK_FRAMES
        with pytest.raises(ConfigError, match="needs at least 3 blocks; blocking by depth gives 2"):
            split_indices(make_index(np.linspace(0, 3, 12)), method="blocked")

    def test_depth_bands(self) -> None:
        # two sweeps through the same depths: a band holds frames of both
        depth = np.concatenate([np.linspace(-5, 5, 101), np.linspace(5, -5, 101)])
        index = make_index(depth)
        split = split_indices(index, method="blocked", block_by="depth", band_um=0.5, seed=1)
        assert_partition(split, len(index))
        assert split.params["block_by"] == "depth" and split.params["n_blocks"] == 20
        bands = block_ids(index, block_by="depth", band_um=0.5)
        owner = split_of_each(split, len(index))
        for b in np.unique(bands):
            assert len(set(owner[bands == b])) == 1
        # no test depth lies inside a training band
        train_bands = set(bands[split.train])
        assert not train_bands & set(bands[split.test])
        assert not train_bands & set(bands[split.val])

    def test_explicit_groups(self) -> None:
        groups = np.array(["a", "a", "b", "b", "c", "c", "d", "d"])
        split = split_indices(8, method="blocked", groups=groups, seed=0)
        assert split.params["block_by"] == "groups"
        owner = split_of_each(split, 8)
        assert all(owner[2 * k] == owner[2 * k + 1] for k in range(4))

    def test_seeded(self) -> None:
        a = split_indices(500, method="blocked", seed=11)
        np.testing.assert_array_equal(a.test, split_indices(500, method="blocked", seed=11).test)
        assert not np.array_equal(a.test, split_indices(500, method="blocked", seed=12).test)

    def test_too_few_blocks(self) -> None:
        scan = np.repeat([0, 1], 10)
        with pytest.raises(ConfigError, match="at least 3 blocks; blocking by scan gives 2"):
            split_indices(make_index(np.zeros(20), scan), method="blocked")

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"block_by": "time"}, "expected one of auto, scan, order, depth"),
            ({"block_by": "depth"}, "needs a DatasetIndex"),
            ({"block_size": 0}, "block_size=0"),
            ({"block_by": "scan", "block_size": 3}, "applies to block_by='order'"),
            ({"groups": [0, 1]}, r"expected \(100,\)"),
        ],
    )
    def test_bad_options(self, kwargs: dict[str, object], match: str) -> None:
        with pytest.raises(ConfigError, match=match):
            split_indices(100, method="blocked", **kwargs)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- fractions


class TestTrainingSubset:
    def test_nested_inside_train_and_sized(self) -> None:
        split = split_indices(1000)
        subsets = {f: training_subset(split, f, seed=3) for f in TRAINING_FRACTIONS}
        np.testing.assert_array_equal(subsets[1.0], split.train)
        assert [subsets[f].size for f in TRAINING_FRACTIONS] == [900, 720, 540, 360, 180]
        for big, small in itertools.pairwise(TRAINING_FRACTIONS):
            assert np.isin(subsets[small], subsets[big]).all()
        for subset in subsets.values():
            assert np.isin(subset, split.train).all()
            assert not np.isin(subset, split.val).any() and not np.isin(subset, split.test).any()
            assert np.unique(subset).size == subset.size

    def test_deterministic_given_seed(self) -> None:
        split = split_indices(300)
        a = training_subset(split, 0.4, seed=9)
        np.testing.assert_array_equal(a, training_subset(split, 0.4, seed=9))
        assert not np.array_equal(a, training_subset(split, 0.4, seed=10))
        # the order the training indices come in does not matter
        np.testing.assert_array_equal(a, training_subset(split.train[::-1].copy(), 0.4, seed=9))

    def test_leaves_split_untouched(self) -> None:
        split = split_indices(100)
        val, test = split.val.copy(), split.test.copy()
        training_subset(split, 0.2)
        np.testing.assert_array_equal(split.val, val)
        np.testing.assert_array_equal(split.test, test)

    def test_at_least_one_frame(self) -> None:
        assert training_subset(np.array([4, 5, 6]), 0.01).size == 1

    @pytest.mark.parametrize("fraction", [0.0, -0.2, 1.5, float("nan")])
    def test_bad_fraction(self, fraction: float) -> None:
        with pytest.raises(ConfigError, match=r"expected a number in \(0, 1\]"):
            training_subset(split_indices(10), fraction)


# --------------------------------------------------------------------------- datasets


def write_dataset(root: Path, shapes: list[tuple[int, int]], depths: list[float]) -> DatasetIndex:
    root.mkdir(parents=True, exist_ok=True)
    lines = []
    for k, (shape, depth) in enumerate(zip(shapes, depths, strict=True)):
        image = np.full(shape, 40 * (k % 6 + 1), np.uint8)
        image[: shape[0] // 2] = 0  # top half dark: a resize must average, not pick
        assert cv2.imwrite(str(root / f"frame_{k:03d}.png"), image)
        lines.append(f"frame_{k:03d}.png {depth}")
    (root / "labels.txt").write_text("\n".join(lines) + "\n")
    return read_dataset(root)


@dataclass
class FakeResult:
    image: np.ndarray
    roi: tuple[int, int, int, int] = (0, 0, 1, 1)


def counting_chain(calls: list[tuple[int, int, tuple[int, ...]]]) -> Callable[..., FakeResult]:
    """A preprocessing chain that records its sizes and returns the frame's maximum."""

    def chain(frame: np.ndarray, *, roi_size: int, out_size: int, source: object) -> FakeResult:
        calls.append((roi_size, out_size, frame.shape))
        return FakeResult(np.full((out_size, out_size), float(frame.max()), np.float32))

    return chain


class TestFrameDataset:
    def test_items_without_preprocessing(self, tmp_path: Path) -> None:
        index = write_dataset(tmp_path, [(32, 32), (64, 64), (32, 48)], [-1.5, 0.25, 2.0])
        ds = FrameDataset(index, [2, 0], preprocess=False, image_size=32)
        assert len(ds) == 2
        image, depth = ds[0]
        assert image.shape == (1, 32, 32) and image.dtype == torch.float32
        assert depth.shape == () and depth.dtype == torch.float32
        assert float(depth) == 2.0
        assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
        np.testing.assert_allclose(ds.depth_um, [2.0, -1.5])
        # the 32x32 frame comes back as it is
        image0, _ = ds[1]
        np.testing.assert_allclose(image0[0, 16:], 40 / 255, rtol=1e-6)
        np.testing.assert_allclose(image0[0, :16], 0.0)

    def test_resize_averages_with_inter_area(self, tmp_path: Path) -> None:
        index = write_dataset(tmp_path, [(64, 64)], [0.0])
        image, _ = FrameDataset(index, preprocess=False, image_size=32)[0]
        expected = cv2.resize(index.load(0), (32, 32), interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(image[0].numpy(), expected)
        np.testing.assert_allclose(image[0, 16:], 40 / 255, rtol=1e-6)

    def test_dataloader_batches(self, tmp_path: Path) -> None:
        index = write_dataset(tmp_path, [(40, 40)] * 4, [0.0, 1.0, 2.0, 3.0])
        images, depths = next(
            iter(DataLoader(FrameDataset(index, preprocess=False, image_size=16), batch_size=4))
        )
        assert images.shape == (4, 1, 16, 16)
        np.testing.assert_allclose(depths.numpy(), [0.0, 1.0, 2.0, 3.0])

    def test_preprocess_is_called_with_sizes(self, tmp_path: Path) -> None:
        calls: list[tuple[int, int, tuple[int, ...]]] = []
        index = write_dataset(tmp_path, [(50, 60), (50, 60)], [1.0, 2.0])
        ds = FrameDataset(index, image_size=24, roi_size=40, chain=counting_chain(calls))
        image, _ = ds[1]
        assert calls == [(40, 24, (50, 60))]
        assert image.shape == (1, 24, 24)
        np.testing.assert_allclose(image, 80 / 255, rtol=1e-6)

    @pytest.mark.parametrize(("cache", "expected_calls"), [(True, 2), (False, 6)])
    def test_cache_prepares_each_frame_once(
        self, tmp_path: Path, cache: bool, expected_calls: int
    ) -> None:
        calls: list[tuple[int, int, tuple[int, ...]]] = []
        index = write_dataset(tmp_path, [(20, 20), (20, 20)], [1.0, 2.0])
        ds = FrameDataset(index, image_size=16, cache=cache, chain=counting_chain(calls))
        for _ in range(3):
            for k in range(len(ds)):
                ds[k]
        assert len(calls) == expected_calls

    def test_preload_and_transform_not_cached(self, tmp_path: Path) -> None:
        index = write_dataset(tmp_path, [(20, 20)], [1.0])
        ds = FrameDataset(
            index, preprocess=False, image_size=20, cache=True, transform=lambda t: t.mul_(0.0)
        )
        ds.preload()
        first, _ = ds[0]
        assert float(first.max()) == 0.0
        assert float(ds.frame(0).max()) == pytest.approx(40 / 255)
        with pytest.raises(ConfigError, match="preload needs cache=True"):
            FrameDataset(index, preprocess=False).preload()

    def test_bad_frame_names_the_file(self, tmp_path: Path) -> None:
        index = write_dataset(tmp_path, [(20, 20), (20, 20)], [1.0, 2.0])
        (tmp_path / "frame_001.png").write_bytes(b"\x89PNG broken")
        ds = FrameDataset(index, preprocess=False, image_size=20)
        ds[0]
        with pytest.raises(FrameError, match=r"frame_001\.png"):
            ds[1]

    def test_preprocess_failure_names_the_file(self, tmp_path: Path) -> None:
        def failing(frame: np.ndarray, *, roi_size: int, out_size: int, source: object) -> None:
            raise FrameError(source, "no robot found")

        index = write_dataset(tmp_path, [(20, 20)], [1.0])
        with pytest.raises(FrameError, match=r"frame_000\.png: preprocessing failed: no robot"):
            FrameDataset(index, image_size=16, chain=failing)[0]

    def test_real_preprocessing_shape(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(0)
        base = np.full((120, 160), 80.0)
        cv2.circle(base, (80, 60), 12, 20.0, -1)
        frame = (base + 3 * rng.standard_normal(base.shape)).clip(0, 255).astype(np.uint8)
        assert cv2.imwrite(str(tmp_path / "a.png"), frame)
        (tmp_path / "labels.txt").write_text("a.png 1.0\n")
        image, depth = FrameDataset(read_dataset(tmp_path), image_size=64, roi_size=96)[0]
        assert image.shape == (1, 64, 64) and image.dtype == torch.float32
        assert 0.0 <= float(image.min()) <= float(image.max()) <= 1.0
        assert float(depth) == 1.0

    def test_bad_options(self, tmp_path: Path) -> None:
        index = write_dataset(tmp_path, [(20, 20)], [1.0])
        with pytest.raises(ConfigError, match=r"indices \[1\] out of range"):
            FrameDataset(index, [0, 1])
        with pytest.raises(ConfigError, match="image_size must be an integer >= 8"):
            FrameDataset(index, image_size=4)
        with pytest.raises(IndexError):
            FrameDataset(index, preprocess=False)[1]


def test_dataset_pickles_for_worker_processes(tmp_path: Path) -> None:
    index = write_dataset(tmp_path, [(20, 20)] * 2, [1.0, 2.0])
    ds = FrameDataset(index, preprocess=False, image_size=20, cache=True)
    ds.preload()
    back = pickle.loads(pickle.dumps(ds))
    assert len(back) == 2 and float(back[1][1]) == 2.0
    np.testing.assert_array_equal(back.index.depth_um, index.depth_um)
    torch.testing.assert_close(back[0][0], ds[0][0])


def test_split_datasets(tmp_path: Path) -> None:
    index = write_dataset(tmp_path, [(20, 20)] * 40, list(np.linspace(-1, 1, 40)))
    split = split_indices(index)
    sets = split_datasets(index, split, train_fraction=0.5, preprocess=False, image_size=20)
    assert {k: len(v) for k, v in sets.items()} == {"train": 18, "val": 2, "test": 2}
    np.testing.assert_array_equal(sets["test"].indices, split.test)
    assert np.isin(sets["train"].indices, split.train).all()


def test_prepare_frame_is_the_chain_or_a_resize_on_the_shipped_frames() -> None:
    """The one frame -> image path against its parts, on the six real frames."""
    for path in real_frame_paths():
        frame = read_frame(path)
        for size in (224, 112):
            ready = prepare_frame(frame, Preprocessing(True, 256, size), source=path)
            chain = preprocess_frame(frame, roi_size=256, out_size=size)
            np.testing.assert_array_equal(ready.image, chain.image)
            assert ready.image.dtype == np.float32 and ready.roi == tuple(chain.roi)
        plain = prepare_frame(frame, Preprocessing(False, 256, 64), source=path)
        resized = cv2.resize(frame, (64, 64), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(plain.image, resized)
        assert plain.roi == (0, 0, *frame.shape)
    with pytest.raises(FrameError, match=r"x\.png: preprocessing failed: image is constant"):
        prepare_frame(np.full((40, 40), 0.5, np.float32), Preprocessing(), source="x.png")
    with pytest.raises(ConfigError, match="roi_size must be an integer >= 8"):
        Preprocessing(roi_size=-5)
