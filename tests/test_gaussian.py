"""The one builder of sampled Gaussian taps, against OpenCV's and in each of its users."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from microdepth.augment import noise_kernel
from microdepth.physics import focus, signed
from microdepth.physics.gaussian import gaussian_taps


@pytest.mark.parametrize("sigma", [0.6, 1.0, 2.5])
def test_normalised_taps_are_opencvs_kernel(sigma: float) -> None:
    taps = gaussian_taps(sigma)
    radius = math.ceil(4 * sigma)  # the default radius rule
    assert taps.dtype == torch.float64 and taps.shape == (2 * radius + 1,)
    ref = cv2.getGaussianKernel(2 * radius + 1, sigma).ravel()
    np.testing.assert_allclose(taps.numpy(), ref, rtol=1e-12)


def test_unnormalised_taps_peak_at_one_and_explicit_radius() -> None:
    taps = gaussian_taps(2.0, 3, normalise=False).numpy()
    k = np.arange(-3, 4)
    np.testing.assert_allclose(taps, np.exp(-(k**2) / 8.0), rtol=1e-15)
    assert taps[3] == 1.0


def test_float32_taps_are_the_float64_ones_to_float32_rounding() -> None:
    sigma = 1.7
    t32 = gaussian_taps(sigma, dtype=torch.float32)
    t64 = gaussian_taps(sigma).numpy()
    assert t32.dtype == torch.float32
    # exp(-a) with a rounded to float32 is off by about eps * a relative, and
    # each of the few roundings (division, square, exp, sum) adds about eps
    k = np.arange(-7, 8)
    a = 0.5 * (k / sigma) ** 2
    bound = 4 * 2.0**-24 * (4 + a) * t64
    assert np.all(np.abs(t32.numpy() - t64) <= bound)


@pytest.mark.parametrize(("sigma", "radius"), [(0.0, None), (-1.0, None), (1.0, -1)])
def test_bad_arguments_are_named(sigma: float, radius: int | None) -> None:
    with pytest.raises(ValueError, match="sigma" if sigma <= 0 else "radius"):
        gaussian_taps(sigma, radius)


def test_focus_smoothing_uses_sigma_one_nine_taps() -> None:
    np.testing.assert_array_equal(focus._TAPS, gaussian_taps(1.0, 4).numpy())
    assert focus.gaussian_taps is gaussian_taps


def test_signed_blur_of_an_impulse_is_the_outer_product_of_the_taps() -> None:
    x = torch.zeros((1, 41, 41))
    x[0, 20, 20] = 1.0
    out = signed._blur(x, 2.0)[0].double()
    t = gaussian_taps(2.0).numpy()  # radius 8
    ref = np.zeros((41, 41))
    ref[12:29, 12:29] = np.outer(t, t)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-7)


def test_noise_kernel_is_a_fresh_tensor_each_call() -> None:
    a = noise_kernel(0.65)
    a.mul_(0.0)
    b = noise_kernel(0.65)
    assert float((b * b).sum()) == pytest.approx(1.0, rel=1e-12)
