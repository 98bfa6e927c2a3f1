"""Tests for microdepth.augment: depth-preserving augmentation of training batches."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from microdepth._errors import ConfigError, InputError
from microdepth.augment import (
    AugmentConfig,
    augment_batch,
    correlated_noise,
    flip_rotate,
    noise_kernel,
    shift_batch,
)
from microdepth.simulate import create_robot, render_scan

GEOMETRY_ONLY = AugmentConfig(
    shift_px=0, gain=(1.0, 1.0), offset=0.0, gamma=(1.0, 1.0), noise_std=(0.0, 0.0)
)


def lag1_correlation(x: np.ndarray) -> float:
    """Mean of the row and column lag-1 correlations of a 2-D field."""
    x = x - x.mean()
    var = float((x * x).mean())
    return 0.5 * (float((x[:, 1:] * x[:, :-1]).mean()) + float((x[1:] * x[:-1]).mean())) / var


def dihedral(image: torch.Tensor) -> list[torch.Tensor]:
    """The eight symmetries of the square applied to a (1, S, S) image."""
    out = []
    for flipped in (image, image.flip(-1)):
        out += [torch.rot90(flipped, k, dims=(-2, -1)) for k in range(4)]
    return out


@pytest.fixture(scope="module")
def depth_library() -> tuple[np.ndarray, np.ndarray]:
    """(Z, 96, 96) float frames in [0, 1] of one dumbbell pose at depths -4..4 um, step 0.25."""
    depths = np.arange(-4.0, 4.01, 0.25)
    scan = render_scan(create_robot("dumbbell", scale=0.4), depths, seed=3, size=96)
    return scan.images.astype(np.float32) / 255.0, depths


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian over the variance: a focus measure blind to gain."""
    lap = cv2.Laplacian(image.astype(np.float64), cv2.CV_64F)
    return float(lap.var() / image.astype(np.float64).var())


def contrast_quantiles(image: np.ndarray) -> np.ndarray:
    """Quantiles of the relative contrast I / median - 1: blind to orientation and gain."""
    rel = image / np.median(image) - 1.0
    return np.quantile(rel, np.linspace(0.002, 0.998, 41))


class TestFlipRotate:
    def test_each_output_is_a_symmetry_of_its_input(self) -> None:
        g = torch.Generator().manual_seed(0)
        x = torch.rand(32, 1, 9, 9, generator=g)
        y = flip_rotate(x, g)
        seen = set()
        for xi, yi in zip(x, y, strict=True):
            matches = [k for k, t in enumerate(dihedral(xi)) if torch.equal(t, yi)]
            assert len(matches) == 1
            seen.add(matches[0])
        assert len(seen) >= 6  # 32 draws reach most of the eight symmetries

    def test_same_generator_state_same_result(self) -> None:
        x = torch.rand(8, 1, 6, 6)
        a = flip_rotate(x, torch.Generator().manual_seed(5))
        b = flip_rotate(x, torch.Generator().manual_seed(5))
        c = flip_rotate(x, torch.Generator().manual_seed(6))
        assert torch.equal(a, b)
        assert not torch.equal(a, c)

    def test_off_is_identity(self) -> None:
        x = torch.rand(4, 1, 5, 5)
        g = torch.Generator().manual_seed(0)
        assert torch.equal(flip_rotate(x, g, flips=False, rot90=False), x)

    def test_bad_input(self) -> None:
        g = torch.Generator()
        with pytest.raises(InputError, match=r"\(B, 1, S, S\)"):
            flip_rotate(torch.rand(4, 5, 5), g)
        with pytest.raises(InputError, match="square"):
            flip_rotate(torch.rand(2, 1, 5, 6), g)
        with pytest.raises(InputError, match="float"):
            flip_rotate(torch.zeros(2, 1, 5, 5, dtype=torch.uint8), g)


class TestShift:
    def test_known_answer_with_edge_fill(self) -> None:
        x = torch.arange(25, dtype=torch.float32).view(1, 1, 5, 5)
        y = shift_batch(x, torch.tensor([[1, -2]]))
        rows = np.clip(np.arange(5) - 1, 0, 4)
        cols = np.clip(np.arange(5) + 2, 0, 4)
        expected = x[0, 0].numpy()[np.ix_(rows, cols)]
        np.testing.assert_array_equal(y[0, 0].numpy(), expected)

    def test_zero_shift_is_identity_and_values_are_never_new(self) -> None:
        g = torch.Generator().manual_seed(1)
        x = torch.rand(3, 1, 7, 7, generator=g)
        assert torch.equal(shift_batch(x, torch.zeros(3, 2, dtype=torch.long)), x)
        y = shift_batch(x, torch.tensor([[3, 3], [-2, 1], [0, -6]]))
        for xi, yi in zip(x, y, strict=True):
            assert set(yi.flatten().tolist()) <= set(xi.flatten().tolist())

    def test_shape_of_shifts_checked(self) -> None:
        with pytest.raises(InputError, match="shifts"):
            shift_batch(torch.rand(2, 1, 4, 4), torch.zeros(3, 2, dtype=torch.long))


class TestNoise:
    @pytest.mark.parametrize("corr", [0.0, 0.3, 0.65, 0.85])
    def test_unit_variance_and_requested_correlation(self, corr: float) -> None:
        g = torch.Generator().manual_seed(2)
        n = correlated_noise((2, 1, 256, 256), corr, g)[:, 0].numpy()
        assert abs(float(n.std()) - 1.0) < 0.02
        for field in n:
            assert abs(lag1_correlation(field) - corr) < 0.015

    def test_kernel_sum_of_squares_is_one(self) -> None:
        taps = noise_kernel(0.65)
        assert math.isclose(float(taps.square().sum()), 1.0, rel_tol=1e-12)
        assert taps.numel() % 2 == 1 and torch.equal(taps, taps.flip(0))
        with pytest.raises(ConfigError, match="corr"):
            noise_kernel(1.0)

    def test_batch_noise_matches_requested_std_dn(self) -> None:
        std = 1.2 / 255.0
        cfg = AugmentConfig(
            flips=False, rot90=False, shift_px=0, gain=(1, 1), offset=0.0, gamma=(1, 1),
            noise_std=(std, std), noise_corr=0.65, noise_p=1.0,
        )  # fmt: skip
        x = torch.full((4, 1, 128, 128), 0.31)
        y = augment_batch(x, torch.Generator().manual_seed(3), cfg)
        d = (y - x)[:, 0].numpy()
        assert abs(float(d.std()) * 255.0 - 1.2) < 0.05
        assert abs(float(np.mean([lag1_correlation(f) for f in d])) - 0.65) < 0.02


class TestAugmentBatch:
    def test_output_in_range_and_reproducible(self) -> None:
        x = torch.rand(6, 1, 16, 16)
        a = augment_batch(x, torch.Generator().manual_seed(9))
        b = augment_batch(x, torch.Generator().manual_seed(9))
        assert torch.equal(a, b)
        assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
        assert a.shape == x.shape

    def test_gain_keeps_relative_contrast(self) -> None:
        cfg = AugmentConfig(
            flips=False, rot90=False, shift_px=0, gain=(0.8, 1.2), offset=0.0, gamma=(1, 1),
            noise_std=(0.0, 0.0),
        )  # fmt: skip
        g = torch.Generator().manual_seed(4)
        x = 0.2 + 0.3 * torch.rand(5, 1, 12, 12, generator=g)
        y = augment_batch(x, g, cfg)
        rel_x = x / x.median(dim=-1, keepdim=True).values.median(dim=-2, keepdim=True).values
        rel_y = y / y.median(dim=-1, keepdim=True).values.median(dim=-2, keepdim=True).values
        torch.testing.assert_close(rel_x, rel_y, rtol=1e-5, atol=1e-6)

    def test_gamma_keeps_the_sign_of_the_contrast(self) -> None:
        """A tone curve is monotonic: pixels brighter than the background stay brighter."""
        cfg = AugmentConfig(
            flips=False, rot90=False, shift_px=0, gain=(1, 1), offset=0.0, gamma=(0.8, 1.25),
            noise_std=(0.0, 0.0),
        )  # fmt: skip
        g = torch.Generator().manual_seed(5)
        x = torch.rand(4, 1, 10, 10, generator=g)
        x[:, :, 0, 0] = 0.31  # the background level of each frame
        y = augment_batch(x, g, cfg)
        sign_x = torch.sign(x - x[:, :, :1, :1])
        sign_y = torch.sign(y - y[:, :, :1, :1])
        assert torch.equal(sign_x, sign_y)
        assert not torch.allclose(x, y)  # the curve did change the values

    def test_defocus_statistic_kept_by_geometry_and_gain(
        self, depth_library: tuple[np.ndarray, np.ndarray]
    ) -> None:
        frames, _ = depth_library
        x = torch.from_numpy(frames)[:, None]
        cfg = AugmentConfig(
            shift_px=0, gain=(0.7, 1.0), offset=0.0, gamma=(1, 1), noise_std=(0.0, 0.0)
        )
        y = augment_batch(x, torch.Generator().manual_seed(6), cfg)[:, 0].numpy()
        for a, b in zip(frames, y, strict=True):
            assert sharpness(b) == pytest.approx(sharpness(a), rel=1e-4)
        blurred = cv2.GaussianBlur(frames[8], (0, 0), 1.0)  # what the module must not do
        assert sharpness(blurred) / sharpness(frames[8]) < 0.5

    def test_shift_keeps_the_robot_pixels(
        self, depth_library: tuple[np.ndarray, np.ndarray]
    ) -> None:
        """Shifted back by the same amount, the frame's interior is unchanged, bit for bit."""
        frames, _ = depth_library
        x = torch.from_numpy(frames)[:, None]
        shifts = torch.randint(-4, 5, (len(frames), 2), generator=torch.Generator().manual_seed(8))
        back = shift_batch(shift_batch(x, shifts), -shifts)
        assert torch.equal(back[..., 4:-4, 4:-4], x[..., 4:-4, 4:-4])

    def test_depth_read_back_from_augmented_frames(
        self, depth_library: tuple[np.ndarray, np.ndarray]
    ) -> None:
        """Flipped, turned, brighter or darker frames are still read at their own depth."""
        frames, depths = depth_library
        library = np.stack([contrast_quantiles(f) for f in frames])

        def read(images: np.ndarray) -> np.ndarray:
            return np.array(
                [depths[np.argmin(((library - contrast_quantiles(f)) ** 2).sum(1))] for f in images]
            )

        # gain up to 1 only: a brighter frame clips its saturated focal spots at full scale
        cfg = AugmentConfig(shift_px=0, gain=(0.7, 1.0), offset=0.0, gamma=(1, 1),
                            noise_std=(0.0, 0.0))  # fmt: skip
        g = torch.Generator().manual_seed(7)
        x = torch.from_numpy(frames)[:, None]
        for _ in range(3):
            np.testing.assert_array_equal(read(augment_batch(x, g, cfg)[:, 0].numpy()), depths)
        # Blurring or magnifying is read as another depth: the check can fail.
        assert np.any(read(np.stack([cv2.GaussianBlur(f, (0, 0), 1.0) for f in frames])) != depths)
        zoomed = np.stack([cv2.resize(f, None, fx=1.1, fy=1.1)[:96, :96] for f in frames])
        assert np.any(read(zoomed) != depths)


def test_config_guards() -> None:
    with pytest.raises(ConfigError, match="gain"):
        AugmentConfig(gain=(1.2, 0.8))
    with pytest.raises(ConfigError, match="noise_corr"):
        AugmentConfig(noise_corr=0.99)
    with pytest.raises(ConfigError, match="shift_px"):
        AugmentConfig(shift_px=-1)
