"""Robot localisation and grids, on the six real frames and on constructed ones."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import scipy.ndimage
import torch

from microdepth._errors import ConfigError
from microdepth.io import read_frame
from microdepth.physics.focus import Partition
from microdepth.physics.grids import (
    GridSpec,
    adaptive_cells,
    adaptive_grid,
    expand_box,
    grid_partition,
    hysteresis,
    localise,
    parse_grid,
    partition_from_cells,
    uniform_cells,
)
from microdepth.physics.preprocess import preprocess_frame
from microdepth.samples import real_frame_paths

# The whole robot in each real 256x256 frame, read by eye off 3x enlargements
# with an 8-px ruler and a 4x contrast stretch: (row0, col0, row1, col1) of
# the outer edge of the bright rim around the balls' dark halos, and of the
# outermost fringe of the body. Reading error about +-2 px.
HAND_BOUNDS = {
    "robot16_00001.jpg": (43, 34, 210, 223),
    "robot16_00010.jpg": (39, 32, 211, 223),
    "robot16_00016.jpg": (36, 39, 218, 233),
    "robot16_00050.jpg": (38, 42, 218, 226),
    "robot16_00066.jpg": (31, 28, 227, 222),
    "robot16_00090.jpg": (44, 33, 211, 224),
}
READING_ERROR_PX = 2


def area(box: tuple[int, int, int, int] | np.ndarray) -> int:
    return int((box[2] - box[0]) * (box[3] - box[1]))


def assert_contains_robot(
    box: tuple[int, ...], hand: tuple[float, ...], margin_limit: float
) -> None:
    e = READING_ERROR_PX
    assert box[0] <= hand[0] + e and box[1] <= hand[1] + e, (box, hand)
    assert box[2] >= hand[2] - e and box[3] >= hand[3] - e, (box, hand)
    # ... and little else: the box adds no more than a thin margin on any side
    margins = (hand[0] - box[0], hand[1] - box[1], box[2] - hand[2], box[3] - hand[3])
    assert max(margins) <= margin_limit, (box, hand, margins)
    assert area(box) <= 1.45 * area(hand), (box, hand)


@pytest.fixture(scope="module")
def real_frames() -> dict[str, np.ndarray]:
    return {p.name: read_frame(p) for p in real_frame_paths()}


class TestLocaliseRealFrames:
    def test_hand_bounds_cover_every_frame(self, real_frames: dict[str, np.ndarray]) -> None:
        assert sorted(real_frames) == sorted(HAND_BOUNDS)

    @pytest.mark.parametrize("name", sorted(HAND_BOUNDS))
    def test_box_contains_whole_robot_and_little_else(
        self, real_frames: dict[str, np.ndarray], name: str
    ) -> None:
        loc = localise(real_frames[name])
        assert loc.found
        assert_contains_robot(loc.box, HAND_BOUNDS[name], margin_limit=25)

    @pytest.mark.parametrize("name", sorted(HAND_BOUNDS))
    def test_box_on_the_preprocessed_frame(
        self, real_frames: dict[str, np.ndarray], name: str
    ) -> None:
        # The model's path: ROI centred on the robot, 256 -> 224, then the grid.
        pre = preprocess_frame(real_frames[name])
        assert pre.found
        r0, c0 = pre.roi[0], pre.roi[1]
        s = 224 / 256
        hand = HAND_BOUNDS[name]
        moved = ((hand[0] - r0) * s, (hand[1] - c0) * s, (hand[2] - r0) * s, (hand[3] - c0) * s)
        grid = adaptive_grid(pre.image)
        assert grid.found
        assert_contains_robot(grid.box, moved, margin_limit=25 * s)

    def test_contour_box_is_inside_expanded_box(self, real_frames: dict[str, np.ndarray]) -> None:
        for frame in real_frames.values():
            loc = localise(frame)
            assert loc.contour_box is not None
            cb, b = loc.contour_box, loc.box
            assert b[0] <= cb[0] and b[1] <= cb[1] and b[2] >= cb[2] and b[3] >= cb[3]


class TestLocaliseConstructed:
    def test_dark_and_bright_robot_found_where_it_is(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        frame = synthetic_robot((224, 224), (70, 150), 25)
        loc = localise(frame)
        assert loc.found
        assert loc.contour_box is not None
        r0, c0, r1, c1 = loc.contour_box
        assert abs(r0 - 45) <= 3 and abs(r1 - 95) <= 3 and abs(c0 - 125) <= 3 and abs(c1 - 175) <= 3

    def test_box_is_expanded_by_factor_about_centre(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        frame = synthetic_robot((224, 224), (112, 112), 30)
        loc = localise(frame, expand=1.2)
        assert loc.contour_box is not None
        inner = area(loc.contour_box)
        assert area(loc.box) == pytest.approx(1.44 * inner, rel=0.08)

    @pytest.mark.parametrize(
        "frame",
        [
            np.full((224, 224), 90, np.uint8),
            np.clip(np.random.default_rng(1).normal(80, 2.0, (224, 224)), 0, 255).astype(np.uint8),
            np.clip(80 + np.linspace(-5, 5, 224)[:, None] + np.zeros((224, 224)), 0, 255).astype(
                np.uint8
            ),
        ],
        ids=["constant", "noise", "shading"],
    )
    def test_nothing_found_falls_back_to_whole_frame(self, frame: np.ndarray) -> None:
        loc = localise(frame)
        assert not loc.found and loc.box == (0, 0, 224, 224) and loc.contour_box is None
        grid = adaptive_grid(frame)
        assert not grid.found and grid.box == (0, 0, 224, 224)

    def test_robot_at_the_corner_box_clipped_to_frame(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        frame = synthetic_robot((200, 300), (10, 290), 30)
        loc = localise(frame)
        assert loc.found
        r0, c0, r1, c1 = loc.box
        assert r0 == 0 and c1 == 300 and r1 <= 60 and c0 >= 240

    def test_rejects_stacks(self) -> None:
        with pytest.raises(ValueError, match="one"):
            localise(np.zeros((2, 64, 64), np.uint8))


class TestGrids:
    @pytest.mark.parametrize(
        ("name", "cells"),
        [("adaptive", 52), ("uniform:2", 4), ("uniform:8", 64), ("adaptive:4x3", 25)],
    )
    def test_parse_grid(self, name: str, cells: int) -> None:
        spec = parse_grid(name)
        assert spec.num_cells == cells and parse_grid(spec.name) == spec

    @pytest.mark.parametrize(
        "bad", ["uniform", "uniform:0", "adaptive:0x4", "grid:3", "uniform:2x2"]
    )
    def test_bad_grid_names_are_named_in_the_error(self, bad: str) -> None:
        with pytest.raises(ConfigError, match="grid: ") as info:
            parse_grid(bad)
        assert repr(bad) in str(info.value)

    @pytest.mark.parametrize("n", [1, 2, 4, 6, 8])
    def test_uniform_cells_tile_the_frame_once(self, n: int) -> None:
        cells = uniform_cells((224, 200), n)
        cover = np.zeros((224, 200), int)
        for r0, c0, r1, c1 in cells:
            cover[r0:r1, c0:c1] += 1
        assert len(cells) == n * n and (cover == 1).all()
        # row-major: the second cell is to the right of the first
        if n > 1:
            assert cells[1][0] == cells[0][0] and cells[1][1] == cells[0][3]

    def test_adaptive_cells_fine_tile_the_box_then_coarse_tile_the_frame(self) -> None:
        box = (37, 20, 190, 211)
        cells = adaptive_cells(box, (224, 224))
        assert cells.shape == (52, 4)
        fine = np.zeros((224, 224), int)
        for r0, c0, r1, c1 in cells[:36]:
            fine[r0:r1, c0:c1] += 1
        inside = np.zeros((224, 224), bool)
        inside[box[0] : box[2], box[1] : box[3]] = True
        assert (fine[inside] == 1).all() and (fine[~inside] == 0).all()
        np.testing.assert_array_equal(cells[36:], uniform_cells((224, 224), 4))
        sizes = cells[:36, 2:] - cells[:36, :2]
        assert (np.ptp(sizes, axis=0) <= 1).all()  # near-equal fine cells along each axis

    def test_fine_and_coarse_sizes_are_parameters(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        frame = synthetic_robot((224, 224), (112, 112), 30)
        grid = adaptive_grid(frame, fine=3, coarse=2)
        assert grid.cells.shape == (13, 4) and grid.found

    def test_expand_box_clips(self) -> None:
        assert expand_box((0, 0, 10, 10), 2.0, (8, 8)) == (0, 0, 8, 8)
        assert expand_box((10, 10, 20, 30), 1.2, (100, 100)) == (9, 8, 21, 32)

    def test_gridspec_names(self) -> None:
        assert GridSpec("adaptive").name == "adaptive"
        assert GridSpec("uniform", n=4).name == "uniform:4"


def _cell_of_each_pixel(part: Partition, shape: tuple[int, int]) -> np.ndarray:
    """(B, H, W) cell of each pixel under a partition (``num_cells`` for none)."""
    h, w = shape
    rows, cols, cell = (t.numpy() for t in part[:3])
    out = np.empty((len(cell), h, w), np.int64)
    for b in range(len(cell)):
        r = np.searchsorted(rows[b], np.arange(h), side="right") - 1
        c = np.searchsorted(cols[b], np.arange(w), side="right") - 1
        out[b] = cell[b][np.clip(r, 0, cell.shape[1] - 1)][:, np.clip(c, 0, cell.shape[2] - 1)]
    return out


def test_adaptive_partition_pools_each_pixel_into_its_first_cell() -> None:
    # The partition built from the boxes against painting each box's cells
    # (adaptive_cells) in reverse slot order, so that each pixel keeps the
    # first cell holding it: random boxes, the whole-frame fallback, box
    # edges on coarse edges, one-pixel boxes, a frame that is not square.
    rng = np.random.default_rng(4)
    for (fine, coarse), (h, w) in [((5, 3), (224, 224)), ((6, 4), (224, 224)), ((3, 7), (61, 100))]:
        r0, c0 = rng.integers(0, h - 1, 40), rng.integers(0, w - 1, 40)
        r1 = np.minimum(h, r0 + rng.integers(1, h, 40))
        c1 = np.minimum(w, c0 + rng.integers(1, w, 40))
        boxes = np.stack((r0, c0, r1, c1), 1)
        boxes[0] = (0, 0, h, w)  # the whole-frame fallback
        boxes[1] = (h // 4, w // 4, h // 2, w // 2)  # box edges on coarse edges
        boxes[2] = (5, 7, 6, 8)  # one pixel
        part = grid_partition(f"adaptive:{fine}x{coarse}", (h, w), boxes)
        assert part.num_cells == fine * fine + coarse * coarse
        got = _cell_of_each_pixel(part, (h, w))
        for b, box in enumerate(boxes):
            paint = np.empty((h, w), np.int64)
            cells = adaptive_cells(tuple(box), (h, w), fine, coarse)
            for k in range(len(cells) - 1, -1, -1):
                y0, x0, y1, x1 = cells[k]
                paint[y0:y1, x0:x1] = k
            np.testing.assert_array_equal(got[b], paint)
        # the same from a tensor of boxes, and the same as the general builder's
        same = grid_partition(f"adaptive:{fine}x{coarse}", (h, w), torch.from_numpy(boxes))
        assert all(torch.equal(x, y) for x, y in zip(part[:3], same[:3], strict=True))
        cells = np.stack([adaptive_cells(tuple(bx), (h, w), fine, coarse) for bx in boxes[:5]])
        general = partition_from_cells(cells, (h, w))
        np.testing.assert_array_equal(_cell_of_each_pixel(general, (h, w)), got[:5])


def _hysteresis_reference(dev: np.ndarray, strong: np.ndarray, low: int) -> np.ndarray:
    """scipy's 8-connected labelling of dev >= low, the labels under strong pixels kept."""
    labels, _ = scipy.ndimage.label(dev >= low, structure=np.ones((3, 3), int))
    keep = np.unique(labels[(strong != 0) & (labels > 0)])
    return np.where(np.isin(labels, keep) & (labels > 0), 255, 0).astype(np.uint8)


def test_hysteresis_equals_scipy_component_labelling() -> None:
    # The hysteresis of `localise` against scipy.ndimage's labelling, on the
    # real frames' deviations at several low levels, noise, a checkerboard
    # (diagonal joins only) and frames of one row or column.
    from microdepth.physics.preprocess import deviation_threshold, shrink, to_uint8

    rng = np.random.default_rng(11)
    cases = []
    for p in real_frame_paths():
        thr = deviation_threshold(shrink(to_uint8(read_frame(p)), 2), blur_sigma=0.75)
        cases += [(thr.deviation, thr.mask, low) for low in (2, 6, int(thr.level) + 1)]
    for shape in [(60, 80), (1, 9), (9, 1), (1, 1)]:
        dev = rng.integers(0, 40, shape, dtype=np.uint8)
        strong = np.where(rng.random(shape) < 0.05, 255, 0).astype(np.uint8)
        cases += [(dev, strong, low) for low in (1, 20, 41)]
    board = (np.indices((50, 61)).sum(0) % 2 * 200).astype(np.uint8)
    seed_one = np.zeros_like(board)
    seed_one[25, 30] = 255  # on a square of level 200
    cases += [(board, board, 100), (board, seed_one, 100), (board, seed_one, 201)]
    grown = 0
    for dev, strong, low in cases:
        got = hysteresis(dev, strong, low)
        np.testing.assert_array_equal(got, _hysteresis_reference(dev, strong, low))
        grown += int(np.count_nonzero(got) > np.count_nonzero(strong & (dev >= low)))
    assert grown >= 6  # the regions did grow beyond their seeds in many cases
    # one diagonal seed reaches the whole checkerboard's squares of its colour
    assert np.count_nonzero(hysteresis(board, seed_one, 100)) == np.count_nonzero(board)
    assert np.count_nonzero(hysteresis(board, seed_one, 201)) == 0  # the seed is below low
