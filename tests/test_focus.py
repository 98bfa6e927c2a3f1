"""Focus measures: agreement with a per-cell OpenCV reference and physical properties."""

from __future__ import annotations

import functools
import multiprocessing
import os
import threading
from collections.abc import Iterator

import cv2
import numpy as np
import pytest
import torch

from _reference import reference_features
from microdepth.io import read_frame
from microdepth.physics import _kernels, extract_features
from microdepth.physics import focus as focus_module
from microdepth.physics.focus import (
    CPU_CHUNK,
    METRICS,
    Partition,
    as_float_frames,
    focus_features,
    focus_maps,
    gaussian_taps,
)
from microdepth.physics.grids import (
    adaptive_grid,
    grid_partition,
    partition_from_cells,
    uniform_cells,
)
from microdepth.physics.preprocess import preprocess_frame, to_uint8
from microdepth.samples import real_frame_paths

RTOL = 1e-4


@pytest.fixture(scope="module")
def real_224() -> np.ndarray:
    """The six real frames, preprocessed to 224x224 uint8."""
    return np.stack([to_uint8(preprocess_frame(read_frame(p)).image) for p in real_frame_paths()])


def assert_close_rel(actual: np.ndarray, expected: np.ndarray, rtol: float = RTOL) -> None:
    # Relative agreement; values that are exactly zero in the reference must be ~zero.
    scale = np.maximum(np.abs(expected), 1e-6)
    rel = np.abs(actual - expected) / scale
    worst = np.unravel_index(np.argmax(rel), rel.shape)
    assert rel.max() <= rtol, f"worst at {worst}: {actual[worst]} vs {expected[worst]}"


@pytest.fixture(params=["torch", "fused"])
def engine(request: pytest.FixtureRequest) -> str:
    """Each implementation of the focus measures."""
    return str(request.param)


class TestReference:
    @pytest.mark.parametrize("n", [1, 2, 4, 6, 8])
    def test_uniform_grids_match_opencv_per_cell(
        self, real_224: np.ndarray, n: int, engine: str
    ) -> None:
        got = extract_features(real_224, f"uniform:{n}", engine=engine).numpy()
        ref = np.stack(
            [reference_features(f.astype(np.float64), uniform_cells(f.shape, n)) for f in real_224]
        )
        assert got.shape == (6, n * n, 6)
        assert_close_rel(got, ref)

    def test_adaptive_grid_matches_opencv_per_cell(self, real_224: np.ndarray, engine: str) -> None:
        got = extract_features(real_224, "adaptive", engine=engine).numpy()
        for k, frame in enumerate(real_224):
            grid = adaptive_grid(frame)
            ref = reference_features(frame.astype(np.float64), grid.cells)
            assert_close_rel(got[k], ref)

    def test_random_frames_odd_sizes(self, engine: str) -> None:
        rng = np.random.default_rng(7)
        frames = rng.integers(0, 256, (3, 61, 90), dtype=np.uint8)
        cells = np.array([[0, 0, 61, 90], [5, 7, 20, 33], [40, 80, 61, 90], [10, 88, 30, 90]])
        part = partition_from_cells(np.broadcast_to(cells, (3, 4, 4)), (61, 90))
        got = focus_features(frames, part, engine=engine).numpy()
        for k in range(3):
            assert_close_rel(got[k], reference_features(frames[k].astype(np.float64), cells))

    def test_float_and_uint8_input_agree(self, real_224: np.ndarray, engine: str) -> None:
        as_u8 = extract_features(real_224, "uniform:4", engine=engine)
        as_float = extract_features(
            torch.from_numpy(real_224).float()[:, None] / 255.0, "uniform:4", engine=engine
        )
        torch.testing.assert_close(as_float, as_u8, rtol=1e-4, atol=1e-4)

    def test_gaussian_taps_are_normalised_sigma_one(self) -> None:
        taps = gaussian_taps().numpy()
        assert taps.size == 9 and taps.sum() == pytest.approx(1.0)
        np.testing.assert_allclose(taps, cv2.getGaussianKernel(9, 1.0).ravel(), rtol=1e-12)


class TestPhysicalProperties:
    @pytest.mark.parametrize("value", [0, 37, 255])
    @pytest.mark.parametrize("grid", ["uniform:1", "uniform:4", "adaptive"])
    def test_constant_frame_gives_zero_for_every_measure(
        self, value: int, grid: str, engine: str
    ) -> None:
        frames = np.full((2, 64, 80), value, np.uint8)
        assert torch.count_nonzero(extract_features(frames, grid, engine=engine)) == 0
        as_float = torch.full((2, 1, 64, 80), value / 255.0)
        assert torch.count_nonzero(extract_features(as_float, grid, engine=engine)) == 0

    def test_every_measure_falls_as_a_sharp_pattern_is_blurred(self) -> None:
        # A pattern of many random gray levels: blurring narrows its histogram
        # (entropy and variance fall) and softens every edge. (A two-level
        # pattern would not do for entropy: blur adds levels.)
        rng = np.random.default_rng(3)
        sharp = rng.uniform(0, 255, (128, 128))
        values = []
        for sigma in (0.0, 0.6, 1.0, 1.5, 2.0, 3.0, 4.0):
            img = (
                sharp
                if sigma == 0
                else cv2.GaussianBlur(sharp, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)
            )
            values.append(
                extract_features(torch.from_numpy(img / 255.0).float()[None], "uniform:1")[0, 0]
            )
        table = torch.stack(values)
        falls = (table[1:] < table[:-1]).all(0)
        assert falls.all(), (
            f"not falling: {[m for m, ok in zip(METRICS, falls, strict=True) if not ok]}"
        )

    def test_flips_leave_whole_frame_values_unchanged(self, real_224: np.ndarray) -> None:
        base = extract_features(real_224, "uniform:1")
        for flipped in (real_224[:, ::-1, :], real_224[:, :, ::-1], real_224[:, ::-1, ::-1]):
            torch.testing.assert_close(
                extract_features(flipped.copy(), "uniform:1"), base, rtol=1e-5, atol=1e-5
            )

    def test_uniform_grid_cells_permute_under_a_flip(self, real_224: np.ndarray) -> None:
        # Flipping left-right mirrors the cell columns; the LoG, Tenengrad,
        # variance, entropy and max-gradient of each cell follow it.
        base = extract_features(real_224, "uniform:4").reshape(6, 4, 4, 6)
        flipped = extract_features(real_224[:, :, ::-1].copy(), "uniform:4").reshape(6, 4, 4, 6)
        keep = [0, 1, 2, 4, 5]  # Brenner's undefined last columns move with the flip
        torch.testing.assert_close(
            flipped.flip(2)[..., keep], base[..., keep], rtol=1e-4, atol=1e-3
        )


class TestBatching:
    def test_batch_equals_frame_by_frame_across_chunks(self) -> None:
        rng = np.random.default_rng(11)
        frames = rng.integers(0, 256, (2 * CPU_CHUNK + 3, 48, 40), dtype=np.uint8)
        whole = extract_features(frames, "uniform:3")
        single = torch.cat(
            [extract_features(frames[k : k + 1], "uniform:3") for k in range(len(frames))]
        )
        torch.testing.assert_close(whole, single, rtol=1e-6, atol=1e-6)

    def test_single_frame_control_loop_shape(self, real_224: np.ndarray) -> None:
        out = extract_features(real_224[:1])
        assert out.shape == (1, 52, 6) and out.dtype == torch.float32

    def test_structured_partition_equals_generic(self, real_224: np.ndarray) -> None:
        grids = [adaptive_grid(f) for f in real_224]
        boxes = np.array([g.box for g in grids])
        fast = grid_partition("adaptive", (224, 224), boxes)
        generic = partition_from_cells(np.stack([g.cells for g in grids]), (224, 224))
        torch.testing.assert_close(
            focus_features(real_224, fast), focus_features(real_224, generic)
        )

    def test_empty_and_shadowed_cells_are_zero(self) -> None:
        rng = np.random.default_rng(0)
        frames = rng.integers(0, 256, (1, 32, 32), dtype=np.uint8)
        # cell 1 is empty, cell 2 lies inside cell 0 so has no pixels of its own
        cells = np.array([[0, 0, 16, 16], [5, 5, 5, 9], [2, 2, 8, 8], [16, 16, 32, 32]])
        out = focus_features(frames, partition_from_cells(cells, (32, 32)))[0]
        assert torch.count_nonzero(out[1]) == 0 and torch.count_nonzero(out[2]) == 0
        assert (out[0] > 0).all() and (out[3] > 0).all()


class TestInput:
    def test_as_float_frames_layouts(self) -> None:
        u8 = np.full((2, 8, 9), 255, np.uint8)
        assert as_float_frames(u8).shape == (2, 8, 9)
        assert float(as_float_frames(u8).max()) == 1.0
        assert as_float_frames(torch.zeros(2, 1, 8, 9)).shape == (2, 8, 9)

    @pytest.mark.parametrize(
        ("array", "message"),
        [
            (np.zeros((2, 3, 8, 8), np.uint8), "one channel"),
            (np.zeros((1, 1, 1, 8, 8), np.uint8), "5-D"),
            (np.zeros((8, 8), np.uint8), "2-D"),
            (np.zeros((1, 8, 8), np.int32), "uint8 or float"),
            (np.zeros((1, 1, 8), np.uint8), "at least"),
        ],
    )
    def test_bad_shapes_and_types_are_named(self, array: np.ndarray, message: str) -> None:
        with pytest.raises((ValueError, TypeError), match=message):
            extract_features(array, "uniform:1")

    def test_partition_for_another_batch_is_refused(self) -> None:
        part = grid_partition("uniform:2", (16, 16), batch=3)
        with pytest.raises(ValueError, match="built for 3 frames"):
            focus_features(np.zeros((2, 16, 16), np.uint8), part)

    def test_maps_shapes(self) -> None:
        maps = focus_maps(torch.rand(2, 20, 30))
        assert all(m.shape == (2, 20, 30) for m in maps)
        assert torch.count_nonzero(maps.brenner[:, :, -2:]) == 0

    def test_partition_is_a_named_tuple(self) -> None:
        part = grid_partition("uniform:2", (16, 16), batch=1)
        assert isinstance(part, Partition) and part.num_cells == 4


def _chunk(seen: set[str], barrier: threading.Barrier | None, k: int, start: int, stop: int) -> int:
    """A chunk of `microdepth.physics._kernels.in_bands` that notes its thread (after
    the others at ``barrier``, if given)."""
    if barrier is not None:
        barrier.wait()
    seen.add(threading.current_thread().name)
    return k


@pytest.fixture
def torch_threads() -> Iterator[None]:
    """Puts torch's thread count back after a test that changes it."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


class TestFusedKernel:
    """The compiled one-pass CPU kernel against the torch implementation."""

    @pytest.mark.numerics
    @pytest.mark.parametrize("grid", ["uniform:1", "uniform:3", "uniform:8", "adaptive"])
    def test_real_frames_equal_torch(self, real_224: np.ndarray, grid: str) -> None:
        for frames in (real_224, torch.from_numpy(real_224).float()[:, None] / 255.0):
            torch.testing.assert_close(
                extract_features(frames, grid, engine="fused"),
                extract_features(frames, grid, engine="torch"),
                rtol=2e-5,
                atol=1e-4,
            )

    @pytest.mark.numerics
    def test_partitions_with_empty_segments_and_unpooled_pixels(self) -> None:
        # Edges that repeat (empty row and column segments), a block in no
        # cell, cells touching the last two columns (no Brenner there) and
        # the frame's first and last rows.
        rng = np.random.default_rng(3)
        frames = rng.integers(0, 256, (5, 37, 29), dtype=np.uint8)
        cells = np.array([[0, 0, 10, 29], [10, 27, 37, 29], [12, 3, 12, 9], [20, 0, 37, 14]])
        part = partition_from_cells(cells, (37, 29))
        part = Partition(*(t.expand(5, *t.shape[1:]) for t in part[:3]), part.num_cells)
        fused = focus_features(frames, part, engine="fused")
        torch.testing.assert_close(fused, focus_features(frames, part, engine="torch"))
        assert torch.count_nonzero(fused[:, 2]) == 0  # an empty cell
        assert torch.count_nonzero(fused[:, 1, 3]) == 0  # only the last two columns
        noisy = torch.rand(5, 37, 29, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(
            focus_features(noisy, part, engine="fused"),
            focus_features(noisy, part, engine="torch"),
            rtol=2e-5,
            atol=1e-4,
        )

    @pytest.mark.numerics
    def test_threads_split_the_batch_without_changing_it(
        self, real_224: np.ndarray, torch_threads: None
    ) -> None:
        frames = np.concatenate([real_224] * 3)
        torch.set_num_threads(1)
        one = extract_features(frames, engine="fused")
        torch.set_num_threads(3)
        three = extract_features(frames, engine="fused")
        assert torch.equal(one, three)

    @pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning")
    @pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:FutureWarning")
    @pytest.mark.numerics
    def test_auto_takes_the_kernel_on_the_cpu_and_torch_while_tracing(
        self, real_224: np.ndarray, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        # which engine ran is counted (the two agree to rounding, which on some CPUs
        # leaves them equal), and each path gives its own engine's result to the bit
        x = torch.from_numpy(real_224[:2]).float()[:, None] / 255.0
        part = grid_partition("uniform:3", (224, 224), batch=2)
        fused = focus_features(x, part, engine="fused")
        reference = focus_features(x, part, engine="torch")
        calls: list[int] = []
        kernel = focus_module._fused_features

        def counted(*args: object) -> torch.Tensor:
            calls.append(1)
            return kernel(*args)  # type: ignore[arg-type]

        monkeypatch.setattr(focus_module, "_fused_features", counted)
        assert torch.equal(focus_features(x, part), fused) and len(calls) == 1
        # (check_trace would run the function again untraced, through the kernel)
        traced = torch.jit.trace(
            lambda frames: focus_features(frames, part), (x,), check_trace=False
        )
        assert len(calls) == 1  # tracing took the torch path
        assert torch.equal(traced(x), reference) and len(calls) == 1

    def test_worker_threads_follow_torchs_thread_count(self, torch_threads: None) -> None:
        # Each chunk of a batch but the last goes to the kernel's pool, whose
        # size is torch's thread count less the calling thread, read when used:
        # n chunks that wait for each other all run at once, and 3n chunks
        # find no more than n - 1 workers.
        here = threading.current_thread().name
        for n in (3, 2, 4):
            torch.set_num_threads(n)
            seen: set[str] = set()
            together = functools.partial(_chunk, seen, threading.Barrier(n, timeout=30))
            chunks = list(range(n + 1))
            assert _kernels.in_bands(together, chunks) == chunks[:-1]
            assert len(seen - {here}) == n - 1
            chunks = list(range(3 * n + 1))
            assert _kernels.in_bands(functools.partial(_chunk, seen, None), chunks) == chunks[:-1]
            assert len(seen - {here}) == n - 1, (n, sorted(seen))

    @pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
    def test_kernel_threads_work_in_a_forked_child(
        self, real_224: np.ndarray, torch_threads: None
    ) -> None:
        # A data-loading worker forked after the parent used the kernel's
        # threads gets threads of its own instead of waiting on the parent's,
        # which do not exist in the child.
        frames = np.concatenate([real_224] * 2)
        torch.set_num_threads(2)
        expected = extract_features(frames, engine="fused")
        with multiprocessing.get_context("fork").Pool(1) as pool:
            job = pool.apply_async(extract_features, (frames,), {"engine": "fused"})
            got = job.get(timeout=120)
        assert torch.equal(got, expected)

    def test_engine_names_and_small_frames_are_checked(self) -> None:
        with pytest.raises(ValueError, match="engine"):
            focus_features(np.zeros((1, 16, 16), np.uint8), engine="cuda")
        with pytest.raises(ValueError, match="more than 5 pixels"):
            focus_features(np.zeros((1, 5, 16), np.uint8), engine="fused")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(real_224: np.ndarray) -> None:
    cpu = extract_features(real_224, "adaptive")
    gpu = extract_features(torch.from_numpy(real_224).cuda(), "adaptive")
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-4, atol=1e-3)


def test_empty_batch_gives_empty_features() -> None:
    from microdepth.physics import extract_features

    empty = np.zeros((0, 64, 64), np.uint8)
    assert extract_features(empty, "uniform:2").shape == (0, 4, 6)
    assert extract_features(empty).shape == (0, 52, 6)
