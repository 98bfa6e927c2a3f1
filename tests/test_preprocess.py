"""Preprocessing chain: each step alone, and the whole chain on raw-sized frames."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import cv2
import numpy as np
import pytest
import scipy.signal

from microdepth._errors import FrameError
from microdepth.io import read_frame
from microdepth.physics.preprocess import (
    _wiener,
    background_level,
    background_plane,
    canny_edges,
    centroid,
    crop_roi,
    deviation_front_end,
    deviation_threshold,
    gaussian_blur_u8,
    grayscale,
    noise_level,
    preprocess_frame,
    resize,
    robot_centroid,
    robot_window,
    scale_box,
    shrink,
    to_uint8,
    wiener,
)
from microdepth.physics.threshold import _ring
from microdepth.samples import real_frame_paths


def test_grayscale_rgb_and_16_bit() -> None:
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 1] = 255
    assert grayscale(rgb) == pytest.approx(np.full((4, 5), 0.587), abs=1e-6)
    g16 = np.full((4, 5), 65535, np.uint16)
    assert grayscale(g16).max() == 1.0


def test_to_uint8_rounds_half_to_even_and_clips() -> None:
    # The OpenCV call for 2-D frames against the NumPy definition: random
    # values beyond [0, 1], every level, every half level and its neighbours.
    rng = np.random.default_rng(0)
    halves = (np.arange(256, dtype=np.float32) + np.float32(0.5)) / np.float32(255)
    values = np.concatenate(
        [
            rng.uniform(-0.2, 1.2, 200_000).astype(np.float32),
            np.arange(256, dtype=np.float32) / np.float32(255),
            halves,
            np.nextafter(halves, np.float32(0)),
            np.nextafter(halves, np.float32(2)),
        ]
    )
    expected = np.clip(np.rint(values * np.float32(255)), 0, 255).astype(np.uint8)
    frame = values.reshape(-1, 8)
    assert np.array_equal(to_uint8(frame).ravel(), expected)
    assert np.array_equal(to_uint8(frame.astype(np.float64)).ravel(), expected)
    assert np.array_equal(to_uint8(values), expected)  # 1-D: the NumPy steps
    assert to_uint8(np.array([[0.5]], np.float32))[0, 0] == 128  # 127.5 rounds to even


def test_wiener_lowers_noise_keeps_mean_and_edges() -> None:
    rng = np.random.default_rng(0)
    clean = np.full((96, 96), 0.3, np.float32)
    clean[:, 48:] = 0.7
    noisy = clean + rng.normal(0, 0.02, clean.shape).astype(np.float32)
    out = wiener(noisy, 5)
    flat_in, flat_out = noisy[10:-10, 5:40], out[10:-10, 5:40]
    assert flat_out.std() < 0.6 * flat_in.std()
    assert flat_out.mean() == pytest.approx(0.3, abs=2e-3)
    # the step stays a step: contrast across it is kept
    assert out[:, 52:].mean() - out[:, :44].mean() == pytest.approx(0.4, abs=5e-3)


@pytest.mark.parametrize("shape", [(61, 90), (256, 256), (488, 678), (3, 7)])
@pytest.mark.parametrize("size", [3, 4, 5, 7])
def test_wiener_equals_scipy_on_the_reflected_frame(shape: tuple[int, int], size: int) -> None:
    # The filter is scipy.signal.wiener applied to the frame with its borders
    # reflected (an independent reference: scipy sums each window directly,
    # OpenCV's box filters keep running sums); clipped, it is np.clip of it.
    size = min(size, *shape)
    rng = np.random.default_rng(size)
    frame = (0.5 + 0.1 * rng.standard_normal(shape)).astype(np.float32)
    frame[shape[0] // 3 : shape[0] // 2, shape[1] // 4 : shape[1] // 2] += 0.3
    r = size // 2
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = scipy.signal.wiener(np.pad(frame.astype(np.float64), r, mode="reflect"), size)
    expected = expected[r:-r, r:-r] if r else expected
    got = wiener(frame, size)
    assert got.dtype == np.float32 and got.shape == shape
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(_wiener(frame, size, clip=True), np.clip(expected, 0, 1), atol=1e-6)
    if shape == (61, 90):  # float64 and integer frames too
        for other in (frame.astype(np.float64), np.round(frame * 1000).astype(np.int32)):
            with np.errstate(divide="ignore", invalid="ignore"):
                ref = scipy.signal.wiener(np.pad(other.astype(np.float64), r, mode="reflect"), size)
            np.testing.assert_allclose(wiener(other, size), ref[r:-r, r:-r], rtol=1e-6, atol=1e-6)


def test_wiener_constant_and_flat_regions_give_no_nan() -> None:
    assert np.array_equal(
        wiener(np.full((10, 10), 0.5, np.float32)), np.full((10, 10), 0.5, np.float32)
    )
    frame = np.zeros((40, 40), np.float32)
    frame[:, 20:] = 1.0  # each half perfectly flat
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = wiener(frame)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[:, :15], 0.0, atol=1e-6)
    np.testing.assert_allclose(out[:, 25:], 1.0, atol=1e-6)


def test_background_plane_recovers_shading() -> None:
    rows, cols = np.indices((120, 160))
    shaded = 80 + 0.05 * rows - 0.02 * cols
    plane = background_plane(shaded.astype(np.float32))
    assert np.abs(plane - shaded).max() < 0.3


def test_noise_level_measures_pixel_noise() -> None:
    rng = np.random.default_rng(2)
    frame = np.clip(100 + rng.normal(0, 3.0, (200, 200)), 0, 255).astype(np.uint8)
    assert noise_level(frame) == pytest.approx(3.0, rel=0.15)


def test_gaussian_blur_is_opencvs_8_bit_blur() -> None:
    # One float sepFilter2D call plus a half, truncated, gives cv2.GaussianBlur's
    # fixed-point levels: every sigma from 0.05 to 6 px in steps of 0.01 (the
    # working threshold's 1.5 / f among them), on noise, a thin frame and the
    # extremes of the range.
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, (41, 57), dtype=np.uint8)]
    frames += [rng.integers(0, 256, (5, 90), dtype=np.uint8), np.full((20, 20), 255, np.uint8)]
    sigmas = [*np.arange(0.05, 6.0, 0.01).tolist(), *(1.5 / f for f in range(1, 9))]
    for sigma in sigmas:
        for frame in frames:
            expected = cv2.GaussianBlur(frame, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)
            np.testing.assert_array_equal(gaussian_blur_u8(frame, sigma), expected, str(sigma))


@pytest.mark.parametrize("sigma", [0.3, 0.75, 1.5])
def test_threshold_front_end_equals_its_definition(
    sigma: float, synthetic_robot: Callable[..., np.ndarray]
) -> None:
    # Against the plain steps: OpenCV's blur, np.median of the border strips,
    # |blurred - plane| rounded, and the noise from the float residual after
    # a 3x3 box mean, on the real frames, noise and a synthetic robot.
    rng = np.random.default_rng(9)
    frames = [to_uint8(grayscale(read_frame(p))) for p in real_frame_paths()]
    frames += [
        rng.integers(0, 256, (37, 90), dtype=np.uint8),
        synthetic_robot((96, 128), (40, 70), 12),
    ]
    for frame in frames:
        dev, blurred, medians, background, noise = deviation_front_end(frame, sigma)
        ref_blurred = cv2.GaussianBlur(frame, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)
        np.testing.assert_array_equal(blurred, ref_blurred)
        k = _ring(frame.shape)
        strips = (blurred[:k], blurred[-k:], blurred[:, :k], blurred[:, -k:])
        assert medians == tuple(float(np.median(s)) for s in strips)
        plane = background_plane(blurred)
        assert background == pytest.approx(float(plane.mean(dtype=np.float64)), rel=1e-9)
        ref_dev = np.clip(np.rint(np.abs(blurred.astype(np.float32) - plane)), 0, 255)
        np.testing.assert_array_equal(dev, ref_dev.astype(np.uint8))
        f = frame.astype(np.float32)
        residual = np.abs(f - cv2.blur(f, (3, 3), borderType=cv2.BORDER_REFLECT_101))
        quarter = np.minimum(residual * 4.0 + 0.5, 255.0).astype(np.uint8)
        assert noise == 1.4826 * np.sqrt(9.0 / 8.0) * background_level(quarter) / 4.0
        assert noise == noise_level(frame)


def test_robot_centroid_equals_the_edges_of_the_whole_frame() -> None:
    # The centroid of the Canny edges, found on the mask's bounding box only,
    # is that of the whole frame's edges: masks inside, at every border, at a
    # corner, one pixel, none.
    rng = np.random.default_rng(4)
    shape = (120, 170)
    boxes = [(30, 40, 70, 95), (0, 50, 40, 90), (80, 0, 120, 60), (0, 120, 50, 170), (5, 5, 6, 6)]
    for r0, c0, r1, c1 in boxes:
        mask = np.zeros(shape, np.uint8)
        mask[r0:r1, c0:c1] = 255 * (rng.random((r1 - r0, c1 - c0)) < 0.7)
        assert robot_centroid(mask) == pytest.approx(centroid(canny_edges(mask)), abs=1e-9)
    assert robot_centroid(np.zeros(shape, np.uint8)) is None


def test_threshold_centroid_on_a_known_robot(synthetic_robot: Callable[..., np.ndarray]) -> None:
    frame = synthetic_robot((488, 678), (300, 420), 40)
    thr = deviation_threshold(frame)
    assert thr.significant and thr.level > 10
    c = centroid(canny_edges(thr.mask))
    assert c is not None
    assert c[0] == pytest.approx(300, abs=2) and c[1] == pytest.approx(420, abs=2)


def test_centroid_of_empty_edges_is_none() -> None:
    assert centroid(np.zeros((8, 8), np.uint8)) is None


def test_crop_roi_pads_never_wraps() -> None:
    frame = np.arange(100, dtype=np.float32).reshape(10, 10)
    roi, box = crop_roi(frame, (1.0, 8.0), 6, fill=-1.0)
    assert box == (-2, 5, 4, 11)
    assert (roi[:2] == -1).all() and (roi[:, 5:] == -1).all()
    np.testing.assert_array_equal(roi[2:, :5], frame[0:4, 5:10])


def test_resize_area_and_identity() -> None:
    frame = np.zeros((256, 256), np.float32)
    frame[:128] = 1.0
    out = resize(frame, 224)
    assert out.shape == (224, 224) and out[:100].min() == 1.0 and out[124:].max() == 0.0
    assert resize(out, 224) is out


class TestChain:
    def test_raw_frame_roi_centred_on_robot(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        frame = synthetic_robot((488, 678), (150, 500), 40)
        res = preprocess_frame(frame)
        assert res.found and res.image.shape == (224, 224) and res.image.dtype == np.float32
        assert res.centroid[0] == pytest.approx(150, abs=2) and res.centroid[1] == pytest.approx(
            500, abs=2
        )
        assert res.roi[2] - res.roi[0] == 256
        # the robot's bright core is at the centre of the output
        r, c = np.unravel_index(np.argmax(res.image), res.image.shape)
        assert abs(r - 112) < 12 and abs(c - 112) < 12

    def test_robot_near_border_is_padded_with_background(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        frame = synthetic_robot((300, 300), (20, 280), 18)
        res = preprocess_frame(frame, out_size=256)
        assert res.found and res.roi[0] < 0 and res.roi[3] > 300
        # rows above the frame are background level, not a mirrored robot
        pad_rows = -res.roi[0]
        assert res.image[: pad_rows - 2].std() < 1e-6
        assert res.image[: pad_rows - 2].mean() == pytest.approx(80 / 255, abs=6 / 255)

    def test_small_frame_is_padded_up(self, synthetic_robot: Callable[..., np.ndarray]) -> None:
        frame = synthetic_robot((120, 90), (60, 45), 15)
        res = preprocess_frame(frame)
        assert res.found and res.image.shape == (224, 224)

    def test_no_robot_centres_on_frame(self) -> None:
        rng = np.random.default_rng(4)
        frame = np.clip(rng.normal(80, 1.5, (300, 400)), 0, 255).astype(np.uint8)
        res = preprocess_frame(frame)
        assert not res.found and res.centroid == (149.5, 199.5)

    def test_constant_frame_is_a_clear_error(self) -> None:
        with pytest.raises(FrameError, match=r"cam\.png: image is constant"):
            preprocess_frame(np.full((50, 50), 7, np.uint8), source="cam.png")

    def test_roi_none_keeps_whole_frame(self, synthetic_robot: Callable[..., np.ndarray]) -> None:
        frame = synthetic_robot((200, 240), (100, 120), 30)
        res = preprocess_frame(frame, roi_size=None, out_size=100)
        assert res.roi == (0, 0, 200, 240) and res.image.shape == (100, 100)
        assert res.window is None

    def test_camera_frame_goes_through_a_window_around_the_robot(self) -> None:
        # Each real ROI pasted into 488x678 camera frames (centre, corners,
        # near the top, near the left edge): the chain runs on a 288 px window
        # holding the ROI (or meeting the frame's border where the ROI leaves
        # it), and the ROI lands within 5 px of where the stored ROI's own
        # preprocessing puts it, half as far off in all as the whole-frame
        # chain, which thresholds against a larger, emptier background: the
        # window keeps camera frames closer to 256 px training frames.
        rng = np.random.default_rng(0)
        window_off, whole_off = [], []
        for path in real_frame_paths():
            roi = to_uint8(read_frame(path))
            ref = preprocess_frame(roi)
            assert ref.window is None  # a 256 px frame is never cut
            background = float(np.median(roi[:8]))
            for r0, c0 in ((97, 251), (0, 0), (232, 422), (10, 300), (200, 30)):
                frame = background + rng.normal(0.0, 2.0, (488, 678))
                frame[r0 : r0 + 256, c0 : c0 + 256] = roi
                frame = np.clip(frame, 0, 255).astype(np.uint8)
                res = preprocess_frame(frame)
                whole = preprocess_frame(frame, window_margin=None)
                assert res.found and whole.window is None and res.window is not None
                w0, v0, w1, v1 = res.window
                assert (w1 - w0, v1 - v0) == (288, 288)
                assert 0 <= w0 and 0 <= v0 and w1 <= 488 and v1 <= 678
                b = res.roi
                assert (b[0] >= w0 or w0 == 0) and (b[1] >= v0 or v0 == 0)
                assert (b[2] <= w1 or w1 == 488) and (b[3] <= v1 or v1 == 678)
                for got, offs in ((res, window_off), (whole, whole_off)):
                    offs.append(
                        max(abs(got.roi[0] - r0 - ref.roi[0]), abs(got.roi[1] - c0 - ref.roi[1]))
                    )
        assert max(window_off) <= 5  # measured: 5 at most, 50 px over the 30 frames
        assert sum(window_off) < 0.75 * sum(whole_off)  # measured: 101 px

    def test_window_needs_a_large_frame_and_a_robot(
        self, synthetic_robot: Callable[..., np.ndarray]
    ) -> None:
        rng = np.random.default_rng(5)
        empty = np.clip(rng.normal(80, 1.5, (488, 678)), 0, 255).astype(np.uint8)
        res = preprocess_frame(empty)
        assert res.window is None and not res.found and res.centroid == (243.5, 338.5)
        assert robot_window(empty.astype(np.float32) / 255, 288) is None
        # a frame under twice the window's pixels goes through whole
        frame = synthetic_robot((300, 400), (150, 200), 30)
        assert robot_window(frame.astype(np.float32) / 255, 288) is None
        got, whole = preprocess_frame(frame), preprocess_frame(frame, window_margin=None)
        np.testing.assert_array_equal(got.image, whole.image)
        assert got.roi == whole.roi and got.window is None
        with pytest.raises(ValueError, match="window_margin"):
            preprocess_frame(frame, window_margin=-1)


def test_shrink_is_the_block_mean_and_scale_box_reaches_the_border() -> None:
    rng = np.random.default_rng(6)
    frame = rng.integers(0, 256, (488, 678), dtype=np.uint8)
    small = shrink(frame, 5)
    assert small.shape == (97, 135) and small.dtype == np.uint8
    blocks = frame[:485, :675].reshape(97, 5, 135, 5).mean(axis=(1, 3))
    assert np.abs(small - blocks).max() <= 0.5 + 1e-9  # the rounded block mean
    assert shrink(frame, 1) is frame and shrink(frame[:3], 8).shape == (1, 226)
    # a box reaching the shrunk frame's last row / column reaches the frame's
    assert scale_box((10, 20, 97, 135), 5, small.shape, frame.shape) == (50, 100, 488, 678)
    assert scale_box((10, 20, 40, 60), 5, small.shape, frame.shape) == (50, 100, 200, 300)


def test_shrink_rounds_the_block_mean() -> None:
    # Integer factors: each block's mean rounded half to even for factors of
    # 3 and more, half up for 2 (OpenCV's own 2x2 path), on random frames
    # and on blocks whose mean is exactly half a level.
    rng = np.random.default_rng(8)
    for factor in range(2, 9):
        for shape in [(factor * 13 + factor - 1, factor * 7 + 1), (factor, factor), (488, 678)]:
            frame = rng.integers(0, 256, shape, dtype=np.uint8)
            h, w = (shape[0] // factor, shape[1] // factor)
            blocks = frame[: h * factor, : w * factor].reshape(h, factor, w, factor)
            mean = blocks.sum(axis=(1, 3)) / factor**2
            expected = np.floor(mean + 0.5) if factor == 2 else np.rint(mean)
            np.testing.assert_array_equal(shrink(frame, factor), expected.astype(np.uint8))
    ties = np.zeros((4, 4), np.uint8)
    ties[:2] = 1  # block mean 0.5 -> 0; with 3 of 16 more, 11/16 -> 1
    assert shrink(ties, 4)[0, 0] == 0
    ties[2, :3] = 1
    assert shrink(ties, 4)[0, 0] == 1


def _area_matrix(src: int, dst: int) -> np.ndarray:
    """(dst, src) weights of an area shrink: each output pixel the mean of the
    source interval [d s, (d + 1) s) it covers, s = src / dst."""
    scale = src / dst
    edges = np.arange(dst + 1) * scale
    lo, hi = edges[:-1, None], edges[1:, None]
    pixel = np.arange(src)[None, :]
    overlap = np.clip(np.minimum(hi, pixel + 1) - np.maximum(lo, pixel), 0, None)
    return overlap / scale


def test_resize_is_the_area_mean() -> None:
    # The ROI's shrink to the network's input (256 -> 224 and 112, and a
    # window's 288 -> 224) equals the overlap-weighted mean of the pixels
    # each output pixel covers; a constant frame stays constant.
    rng = np.random.default_rng(11)
    roi = read_frame(real_frame_paths()[0])
    for frame, size in [(roi, 224), (roi, 112), (rng.random((288, 288), np.float32), 224)]:
        a = _area_matrix(frame.shape[0], size)
        expected = a @ frame.astype(np.float64) @ a.T
        got = resize(frame, size)
        assert got.shape == (size, size) and got.dtype == np.float32
        np.testing.assert_allclose(got, expected, rtol=0, atol=2e-6)
    flat = resize(np.full((256, 256), 0.25, np.float32), 224)
    np.testing.assert_allclose(flat, 0.25, rtol=1e-6)


def test_preprocess_frame_refuses_a_window_below_one() -> None:
    frame = np.random.default_rng(1).integers(0, 256, (64, 64), dtype=np.uint8)
    for size in (0, -1, -4):
        with pytest.raises(ValueError, match="window side >= 1"):
            preprocess_frame(frame, wiener_size=size)
