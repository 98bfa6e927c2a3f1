"""Cramer-Rao bounds on depth: the Fisher machinery against closed forms, the simulator's
bound against its own maximum-likelihood fits, and `microdepth limit`.

The simulated cases use the dumbbell at 0.4 scale (3.5 um across) in 64-pixel frames,
which render in a fraction of a second per pose.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from scipy.special import ndtr

from microdepth._errors import ConfigError, InputError
from microdepth.cli import main
from microdepth.physics.preprocess import resize
from microdepth.simulate import (
    ROUNDING_EPS,
    Camera,
    DerivativeSteps,
    IlluminationField,
    Microscope,
    Optics,
    PixelNoise,
    Pose,
    Sample,
    bin_depths,
    binned_fisher,
    bound_per_bin,
    central_difference,
    create_robot,
    crlb,
    depth_crlb,
    depths_in_bins,
    fisher_information,
    fisher_matrix,
    frame_shape,
    nearest_setup,
    recorded_setup,
    render_scan,
    resize_weights,
    setup_bound,
    simulate_dataset,
)

ROBOT = create_robot("dumbbell", scale=0.4)
SIZE = 64
#: No clipping at the depths used below (the brightest pixel stays < 220 DN), no codec blur.
CAMERA = Camera(correlation_px=0.0, background_dn=60.0)
DEPTHS = (-3.0, -1.5, 0.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def small_bound():
    return depth_crlb(ROBOT, DEPTHS, size=SIZE, image_size=32, camera=CAMERA)


# --------------------------------------------------------------------------- closed forms

S0_PX, Z_R_UM, SPOT_PHOTONS = 2.5, 1.0, 2.0e4


def _spot(theta: np.ndarray, n: int = 64, background: float = 0.0) -> np.ndarray:
    """Photons per pixel of a 2-D Gaussian spot of width s(z)^2 = s0^2 (1 + (z / zR)^2).

    theta = (z_um[, row_px, col_px, background]); sampled at pixel centres, so the
    sum over pixels is the integral of the continuous spot to many digits.
    """
    z = theta[0]
    row, col = (theta[1], theta[2]) if theta.size > 1 else (0.0, 0.0)
    bg = theta[3] if theta.size > 3 else background
    s2 = S0_PX**2 * (1.0 + (z / Z_R_UM) ** 2)
    r = np.arange(n) - (n - 1) / 2.0
    rr, cc = np.meshgrid(r - row, r - col, indexing="ij")
    return SPOT_PHOTONS * np.exp(-(rr**2 + cc**2) / (2.0 * s2)) / (2.0 * math.pi * s2) + bg


def _spot_bound_um(z: float) -> float:
    """Poisson CRLB on z of the spot, N photons in all.

    I_s = 4 N / s^2 for the width, so sigma_z = zR^2 (1 + (z / zR)^2) / (2 |z| sqrt N).
    """
    return Z_R_UM**2 * (1.0 + (z / Z_R_UM) ** 2) / (2.0 * abs(z) * math.sqrt(SPOT_PHOTONS))


@pytest.mark.numerics
@pytest.mark.parametrize("z", [0.3, 1.0, 2.0, -1.5])
def test_gaussian_spot_matches_closed_form(z):
    fisher = fisher_information(_spot, [z], lambda mean: mean, [1e-3])
    known, full = crlb(fisher)
    assert float(known) == pytest.approx(_spot_bound_um(z), rel=1e-4)
    assert float(full) == float(known)


@pytest.mark.numerics
def test_spot_diverges_in_focus_and_without_depth_dependence():
    known, full = crlb(fisher_information(_spot, [0.0], lambda m: m, [1e-3]))
    assert np.isinf(known) and np.isinf(full)

    def no_depth(theta: np.ndarray) -> np.ndarray:
        return np.full((8, 8), 100.0 + 0.0 * theta[0])

    assert np.all(np.isinf(crlb(fisher_information(no_depth, [1.0], lambda m: m, [0.1]))))
    # near focus the bound is finite but grows like 1 / |z|
    near = [crlb(fisher_information(_spot, [z], lambda m: m, [1e-4]))[0] for z in (0.01, 0.001)]
    assert near[1] == pytest.approx(10.0 * near[0], rel=0.01)


@pytest.mark.numerics
def test_nuisance_parameters_never_lower_the_bound():
    theta_extra = [0.0, 0.0, 5.0]  # shift (px) and a background of 5 photons per pixel
    steps = [1e-3, 1e-3, 1e-3, 1e-3]
    for z in (0.3, 0.8, 1.5, 3.0):
        fisher = fisher_information(_spot, [z, *theta_extra], lambda m: m, steps)
        known, full = crlb(fisher)
        assert full >= known
    # the background trades against the width: an unknown background costs precision
    fisher = fisher_information(_spot, [1.0, *theta_extra], lambda m: m, steps)
    known, full = crlb(fisher)
    assert full > 1.005 * known
    # a nuisance parameter the frame says nothing about leaves the bound alone
    padded = np.zeros((5, 5))
    padded[:4, :4] = fisher
    assert crlb(padded)[1] == pytest.approx(full, rel=1e-9)


@pytest.mark.numerics
def test_simulated_bound_full_at_least_known(small_bound):
    b = small_bound
    assert np.all(b.crlb_full_um >= b.crlb_known_um)
    assert np.all(b.input_full_um >= b.input_known_um)
    # binning can only lose information: the network input's bound is never lower
    assert np.all(b.input_known_um >= b.crlb_known_um * (1 - 1e-9))
    assert np.all(np.isfinite(b.crlb_full_um)) and np.all(b.crlb_full_um < 0.05)
    assert b.fisher.shape == (len(DEPTHS), 5, 5)
    assert b.parameters == ("z_um", "row_um", "col_um", "rotation_deg", "gain")


@pytest.mark.numerics
def test_simulated_bound_diverges_without_a_robot():
    # a robot of the medium's own index scatters nothing: no frame depends on z or on
    # the pose, only the FFTs' rounding does (a few float32 epsilons, which CPUs round
    # differently); that counts as no information, so the bound is infinite everywhere
    ghost = create_robot("dumbbell", scale=0.4, n_particle=Optics().n_medium)
    b = depth_crlb(ghost, [-2.0, 1.0], size=SIZE, image_size=32, camera=CAMERA)
    assert np.all(np.isinf(b.crlb_known_um)) and np.all(np.isinf(b.crlb_full_um))
    assert np.all(np.isinf(b.input_known_um)) and np.all(np.isinf(b.input_full_um))
    # only the lamp's gain (d mu / d gain = mu, no difference) is still measured
    assert np.all(b.fisher[:, :4, :] == 0.0) and np.all(b.fisher[:, 4, 4] > 0)


@pytest.mark.numerics
def test_central_difference_takes_rounding_for_no_dependence():
    eps = float(np.finfo(np.float32).eps)
    base = np.full((8, 8), 1.5, np.float32)
    jitter = np.zeros((8, 8), np.float32)
    jitter[2, 3] = 2 * eps  # a few epsilons of the largest value: rounding
    got = central_difference(base + jitter, base, 0.01)
    assert got.dtype == np.float64 and np.all(got == 0.0)
    # just above the floor (ROUNDING_EPS epsilons of max |I| = 1.5) the slope is kept
    above = (ROUNDING_EPS + 2) * eps * 1.5
    plus = base.copy()
    plus[2, 3] += np.float32(above)
    got = central_difference(plus, base, 0.01)
    assert got[2, 3] == pytest.approx(above / 0.02, rel=0.1) and np.count_nonzero(got) == 1
    # the floor is per frame (axes): a bright frame beside a dim one leaves it alone
    frames = np.stack([base, 1000 * base])
    plus = frames + np.float32(20 * eps * 1.5)
    got = central_difference(plus, frames, 0.5, axes=(-2, -1))
    assert np.all(got[0] > 0) and np.all(got[1] == 0.0)
    # float64 frames have a float64 floor; integer frames are exact
    np.testing.assert_allclose(central_difference(np.float64(1 + 1e-13), 1.0, 0.5), 1e-13,
                               rtol=1e-3)  # fmt: skip
    assert central_difference(np.array([3]), np.array([2]), 0.5)[0] == 1.0


# --------------------------------------------------------------------------- noise and scaling


def test_bound_falls_as_one_over_sqrt_photons():
    # 16-bit (rounding negligible), no read noise, a dim background: nothing clips
    camera = CAMERA.with_(read_noise_e=0.0, bit_depth=16, background_dn=30.0)
    scaled = []
    for photons in (100.0, 1000.0, 10000.0):
        b = depth_crlb(
            ROBOT, (-2.0, 2.5), photons_per_pixel=photons, size=SIZE, image_size=None,
            camera=camera, nuisance=("row_um", "gain"),
        )  # fmt: skip
        scaled.append(np.concatenate([b.crlb_known_um, b.crlb_full_um]) * math.sqrt(photons))
    np.testing.assert_allclose(scaled[1], scaled[0], rtol=1e-4)
    np.testing.assert_allclose(scaled[2], scaled[0], rtol=1e-4)
    # read noise only adds variance: the bound rises
    noisy = depth_crlb(
        ROBOT, (-2.0,), photons_per_pixel=100.0, size=SIZE, image_size=None,
        camera=camera.with_(read_noise_e=20.0), nuisance=(),
    )  # fmt: skip
    assert noisy.crlb_known_um[0] > 1.2 * scaled[0][0] / 10.0


def _censored_information(mu: float, sigma: float, top: float) -> float:
    """Information on mu of clip(N(mu, sigma^2), 0, top), from the outcomes' probabilities alone."""
    edges = np.linspace(0.0, top, 20001)

    def probs(m: float) -> np.ndarray:
        cdf = ndtr((edges - m) / sigma)
        return np.concatenate([[cdf[0]], np.diff(cdf), [1.0 - cdf[-1]]])

    h = 1e-3 * sigma
    p, dp = probs(mu), (probs(mu + h) - probs(mu - h)) / (2 * h)
    keep = p > 1e-300
    return float(np.sum(dp[keep] ** 2 / p[keep]))


def test_clipped_pixels_carry_less_information():
    noise = PixelNoise(photons_per_dn=0.5, read_noise_dn=1.0, quantisation_dn2=0.0)
    means = np.array([2.0, 100.0, 250.0, 255.0, 262.0, 400.0])
    sigma = np.sqrt(noise.variance(means))
    info = 1.0 / noise.effective_variance(means)
    reference = [_censored_information(m, s, 255.0) for m, s in zip(means, sigma, strict=True)]
    np.testing.assert_allclose(info, reference, rtol=2e-3, atol=1e-12)
    assert info[1] == pytest.approx(1.0 / sigma[1] ** 2, rel=1e-9)
    assert info[-1] < 1e-4 * info[1]
    # the clipped value's slope and variance, against quadrature
    slope, var = noise.clipped_response(means)
    for m, s, sl, v in zip(means, sigma, slope, var, strict=True):
        x = np.linspace(m - 12 * s, m + 12 * s, 200001)
        w = np.exp(-0.5 * ((x - m) / s) ** 2)
        w /= w.sum()
        y = np.clip(x, 0.0, 255.0)
        assert sl == pytest.approx(float(np.sum(w[(x > 0) & (x < 255)])), abs=1e-4)
        assert v == pytest.approx(float(np.sum(w * y * y) - np.sum(w * y) ** 2), rel=1e-3, abs=1e-6)


def test_noise_from_camera_maps_photons_to_gray_levels():
    noise = PixelNoise.from_camera(Camera(), photons_per_pixel=300.0)
    assert noise.photons_per_dn == pytest.approx(300.0 / 79.0)
    assert noise.read_noise_dn == pytest.approx(10.0 / noise.photons_per_dn)
    # at the background: 300 photons of shot noise, 10 e- read noise, 1/12 DN^2 rounding
    expected = (300.0 + 100.0) / noise.photons_per_dn**2 + 1.0 / 12.0
    assert noise.variance(np.array([79.0]))[0] == pytest.approx(expected)
    assert PixelNoise.from_camera(Camera()).photons_per_dn == 10.0
    sixteen = PixelNoise.from_camera(Camera(bit_depth=16))
    assert sixteen.quantisation_dn2 == pytest.approx(1.0 / (12.0 * 257.0**2))


# --------------------------------------------------------------------------- attainability


def _gaussian_cost(frames: np.ndarray, means: np.ndarray, noise: PixelNoise) -> np.ndarray:
    """-2 log-likelihood (R, K) of frames (R, P) under means (K, P), Gaussian of variance(mean)."""
    var = noise.variance(means)
    return (
        (frames**2) @ (1.0 / var).T - 2.0 * frames @ (means / var).T
        + np.sum(means**2 / var + np.log(var), axis=1)[None]
    )  # fmt: skip


def _ml_depths(
    frames: np.ndarray, table: np.ndarray, z_table: np.ndarray, noise: PixelNoise
) -> np.ndarray:
    """Maximum-likelihood depth of each frame (R, P) from a table of means (K, P) at z_table.

    The best node first, then the mean interpolated by the local quadratic through
    that node and its neighbours on a fine grid, and a parabola through the best three.
    """
    best = np.clip(np.argmin(_gaussian_cost(frames, table, noise), axis=1), 1, len(z_table) - 2)
    t = np.linspace(-1.0, 1.0, 41)[:, None]
    out = np.empty(len(frames))
    for k in np.unique(best):
        lo, mid, hi = table[k - 1], table[k], table[k + 1]
        fine = mid + t * (hi - lo) / 2 + t**2 * (hi - 2 * mid + lo) / 2
        cost = _gaussian_cost(frames[best == k], fine, noise)
        i = np.clip(np.argmin(cost, axis=1), 1, t.size - 2)
        rows = np.arange(len(i))
        c0, c1, c2 = cost[rows, i - 1], cost[rows, i], cost[rows, i + 1]
        curv = c0 - 2 * c1 + c2
        shift = np.where(curv > 0, 0.5 * (c0 - c2) / np.where(curv > 0, curv, 1.0), 0.0)
        step = (t[1, 0] - t[0, 0]) * (z_table[1] - z_table[0])
        out[best == k] = z_table[k] + t[i, 0] * (z_table[1] - z_table[0]) + shift * step
    return out


def test_maximum_likelihood_reaches_the_bound():
    z0, n_frames = 2.0, 300
    bound = depth_crlb(ROBOT, [z0], size=SIZE, image_size=None, camera=CAMERA, nuisance=())
    sigma = float(bound.crlb_known_um[0])
    scope = Microscope(Optics.preset("fast"), CAMERA, size=SIZE)
    sample = Sample(ROBOT)
    step = sigma / 2.0
    z_table = z0 + step * np.arange(-16, 17)
    table = scope.intensity(sample, z_table).astype(np.float64) * CAMERA.background_dn
    assert table.max() < 230.0  # no clipping: the Gaussian likelihood is the camera's
    # the simulator's camera on the one noise-free frame (what `Microscope.record` does
    # for each of n_frames identical depths), with a flat field
    flat = IlluminationField(np.ones((SIZE, SIZE), np.float32), [])
    rng = np.random.default_rng(7)
    clean = scope.intensity(sample, [z0])[0]
    frames = np.stack([CAMERA.expose(clean, flat, rng) for _ in range(n_frames)])
    noise = PixelNoise.from_camera(CAMERA)
    estimates = _ml_depths(
        frames.reshape(n_frames, -1).astype(np.float64),
        table.reshape(len(z_table), -1), z_table, noise,
    )  # fmt: skip
    rmse = float(np.sqrt(np.mean((estimates - z0) ** 2)))
    assert abs(float(np.mean(estimates)) - z0) < 0.3 * sigma  # unbiased
    assert rmse == pytest.approx(sigma, rel=0.2)


# --------------------------------------------------------------------------- steps and binning


@pytest.mark.numerics
def test_derivative_steps_converged(small_bound):
    half = depth_crlb(
        ROBOT, DEPTHS, size=SIZE, image_size=32, camera=CAMERA, steps=DerivativeSteps().halved()
    )
    for name in ("crlb_known_um", "crlb_full_um", "input_known_um", "input_full_um"):
        np.testing.assert_allclose(getattr(half, name), getattr(small_bound, name), rtol=0.01)


@pytest.mark.parametrize(("size_in", "size_out"), [(256, 112), (256, 224), (96, 48), (64, 100)])
def test_resize_weights_are_the_preprocessing_resize(size_in, size_out):
    a = resize_weights(size_in, size_out)
    frame = np.random.default_rng(0).random((size_in, size_in)).astype(np.float32)
    np.testing.assert_allclose(a @ frame @ a.T, resize(frame, size_out), atol=2e-6)
    np.testing.assert_allclose(a.sum(axis=1), 1.0, atol=1e-6)


def test_binning_keeps_information_of_blockwise_constant_means():
    rng = np.random.default_rng(1)
    blocks = rng.random((3, 16, 16))
    jac = np.kron(blocks, np.ones((4, 4)))  # constant over each 4 x 4 block
    var = np.kron(rng.uniform(1.0, 5.0, (16, 16)), np.ones((4, 4)))
    np.testing.assert_allclose(binned_fisher(jac, var, 16), fisher_matrix(jac, var), rtol=1e-8)
    # a pattern that averages out over every block is lost
    checker = np.indices((64, 64)).sum(axis=0) % 2 * 2.0 - 1.0
    lost = binned_fisher(checker[None], var, 16)
    assert lost[0, 0] < 1e-20 * fisher_matrix(checker[None], var)[0, 0] + 1e-20


def test_binning_at_a_fractional_factor_never_gains():
    rng = np.random.default_rng(2)
    r = np.linspace(-1, 1, 256)
    smooth = np.stack([np.outer(np.sin(3 * r + k), np.cos(2 * r - k)) for k in range(3)])
    rough = rng.standard_normal((2, 256, 256))
    var = rng.uniform(1.0, 30.0, (256, 256))
    smooth_var = 10.0 + 5.0 * np.outer(np.cos(r), np.sin(2 * r))
    for jac, v in ((smooth, var), (rough, var), (smooth, smooth_var)):
        full = fisher_matrix(jac, v)
        for out in (112, 224):
            binned = binned_fisher(jac, v, out)
            assert np.linalg.eigvalsh(full - binned).min() > -1e-9 * np.trace(full)
    # a mean and noise smooth on the scale of the bins keep nearly all the information;
    # averaging pixels of unequal noise with equal weights loses some (harmonic vs
    # arithmetic mean of the variances)
    ratio = binned_fisher(smooth, smooth_var, 112)[0, 0] / fisher_matrix(smooth, smooth_var)[0, 0]
    assert 0.99 < ratio <= 1.0
    ratio = binned_fisher(smooth, var, 112)[0, 0] / fisher_matrix(smooth, var)[0, 0]
    assert 0.4 < ratio < 0.8


# --------------------------------------------------------------------------- bins, CLI


def test_bound_per_bin_is_the_rms_of_the_bound(small_bound):
    binned = bound_per_bin(small_bound, [-4.0, -1.0, 2.0, 4.0, 5.0])
    np.testing.assert_array_equal(binned.counts, [2, 1, 2, 0])
    expected = math.sqrt(np.mean(small_bound.crlb_full_um[3:5] ** 2))
    assert binned.full_um[2] == pytest.approx(expected)
    assert binned.known_um[1] == pytest.approx(small_bound.crlb_known_um[2])
    assert np.isnan(binned.full_um[3])
    np.testing.assert_allclose(binned.centres_um, [-2.5, 0.5, 3.0, 4.5])


def test_bins_of_depths_and_depths_in_bins():
    edges = [0.0, 1.0, 2.0]
    np.testing.assert_array_equal(
        bin_depths([0.0, 0.5, 1.0, 2.0, 2.5, -0.1], edges), [0, 0, 1, 1, -1, -1]
    )
    np.testing.assert_allclose(depths_in_bins([0.0, 2.0, 4.0], 2), [0.5, 1.5, 2.5, 3.5])
    # depths in bins sit inside their bins, evenly
    inner = depths_in_bins(edges, 3)
    np.testing.assert_array_equal(bin_depths(inner, edges), [0, 0, 0, 1, 1, 1])


def test_whole_frame_input_at_full_size_keeps_the_information():
    # without the ROI crop and with the input as large as the frame, the network's
    # input is the frame itself: the same bound (the resize is the identity)
    b = depth_crlb(ROBOT, [-2.0, 2.5], size=SIZE, image_size=SIZE, crop=False, camera=CAMERA)
    np.testing.assert_allclose(b.input_full_um, b.crlb_full_um, rtol=1e-4)
    assert b.settings.crop is False and b.settings.roi_size == SIZE
    cropped = depth_crlb(ROBOT, [-2.0], size=SIZE, image_size=16, roi_size=32, camera=CAMERA)
    # a 32 px ROI around the robot of a 64 px frame and a 16 px input lose information
    assert cropped.input_full_um[0] > cropped.crlb_full_um[0] * 1.05


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Three scans of one frame each, every parameter drawn anew per scan."""
    out = tmp_path_factory.mktemp("recorded") / "data"
    simulate_dataset(out, robot="dumbbell", n=3, frames_per_scan=1, size=48, seed=4,
                     progress=False)  # fmt: skip
    return out


def test_recorded_setup_is_the_median_of_the_scans(recorded):
    scans = json.loads((recorded / "simulation.json").read_text())["scans"]
    setup = recorded_setup(recorded)
    assert setup.origin == "simulation" and setup.n_scans == 3 and setup.size == 48
    assert setup.robot.name == "dumbbell"
    assert setup.scale == pytest.approx(np.median([s["robot"]["scale"] for s in scans]))
    assert setup.pose.rotation_deg == pytest.approx(
        np.median([s["pose"]["rotation_deg"] for s in scans])
    )
    assert setup.optics.na == pytest.approx(np.median([s["optics"]["na"] for s in scans]))
    assert setup.camera.gain_e_per_dn == pytest.approx(
        np.median([s["camera"]["gain_e_per_dn"] for s in scans])
    )
    assert isinstance(setup.camera.n_dust, int)
    assert "simulation.json" in setup.label and "3 of its 3 scan(s)" in setup.label
    # one scan: exactly its own parameters; photons per gray level given
    one = recorded_setup(recorded / "simulation.json", scans=[1], photons_per_dn=5.0)
    assert one.pose.offset_um == pytest.approx(tuple(scans[1]["pose"]["offset_um"]))
    assert one.optics.pixel_um == pytest.approx(scans[1]["optics"]["pixel_um"])
    assert one.camera.background_dn == pytest.approx(scans[1]["camera"]["background_dn"])
    assert one.camera.gain_e_per_dn == 5.0 and "(given)" in one.label
    assert one.photons_per_pixel == pytest.approx(5.0 * scans[1]["camera"]["background_dn"])
    with pytest.raises(InputError, match="none of the scans"):
        recorded_setup(recorded, scans=[7])
    bound = setup_bound(one, [2.0], image_size=None)
    assert bound.settings.robot == "dumbbell" and bound.settings.size == 48
    assert bound.settings.photons_per_pixel == pytest.approx(one.photons_per_pixel)
    assert 0 < bound.crlb_full_um[0] < 0.1


def test_a_broken_simulation_record_is_named(tmp_path):
    (tmp_path / "simulation.json").write_text('{"generator": "someone else"}')
    with pytest.raises(InputError, match=r"simulation\.json: not a record of microdepth"):
        recorded_setup(tmp_path)
    (tmp_path / "simulation.json").write_text("{")
    with pytest.raises(InputError, match="cannot read"):
        recorded_setup(tmp_path)


def test_frame_shape_is_the_robots_size_elongation_and_contrast():
    rng = np.random.default_rng(0)
    frame = np.full((96, 96), 80.0) + rng.normal(0, 1.0, (96, 96))
    frame[40:56, 20:76] = 120.0  # a bright bar, 56 x 16 px
    shape = frame_shape(np.clip(frame, 0, 255).astype(np.uint8))
    assert shape is not None
    # a uniform bar a x b has second moments a^2 / 12 and b^2 / 12 (blur widens it a bit)
    assert shape.radius_px == pytest.approx(math.sqrt((56**2 + 16**2) / 12), rel=0.1)
    assert shape.elongation == pytest.approx(16 / 56, rel=0.25)
    # |I / background - 1| is 0.5 on the bar, less on its blurred rim
    assert 0.3 < shape.contrast <= 0.5
    # the same shape turned by 90 degrees
    turned = frame_shape(np.clip(frame.T, 0, 255).astype(np.uint8))
    assert turned is not None and turned.distance(shape) < 0.02
    assert frame_shape(np.full((64, 64), 80, np.uint8)) is None


@pytest.mark.parametrize("robot", ["dumbbell", "cross4"])
def test_nearest_robot_of_simulated_frames_is_their_own(robot):
    # frames of a turned, shifted robot from another camera: the rule still finds it
    depths = [-4.0, 1.0, 5.0]
    camera = Camera(background_dn=90.0, gain_e_per_dn=6.0)
    pose = Pose(rotation_deg=40.0, offset_um=(0.3, -0.5))
    frames = render_scan(robot, depths, seed=3, size=256, camera=camera, pose=pose).images
    setup = nearest_setup(list(frames), depths, photons_per_dn=6.0)
    assert setup.robot.name == robot and setup.origin == "nearest"
    assert setup.matches[0].robot == robot and len(setup.matches) == 3
    assert setup.matches[0].distance <= setup.matches[1].distance <= setup.matches[2].distance
    assert setup.camera.gain_e_per_dn == 6.0
    assert setup.camera.background_dn == pytest.approx(90.0, abs=3.0)
    assert f"simulated {robot}, nearest to this data" in setup.label


def test_nearest_without_a_robot_says_so():
    rng = np.random.default_rng(1)
    frames = [np.clip(80 + rng.normal(0, 1, (64, 64)), 0, 255).astype(np.uint8)] * 2
    setup = nearest_setup(frames, [0.0, 1.0])
    assert setup.robot.name == "spring" and "no robot stood out" in setup.label


def test_limit_cli_writes_csv_and_png(tmp_path, capsys):
    out = tmp_path / "limit"
    status = main(
        ["limit", "--robot", "dumbbell", "--size", "96", "--z-range", "-7", "-1", "--n-depths",
         "4", "--photons", "300", "--image-size", "48", "--out", str(out), "--quiet"]
    )  # fmt: skip
    assert status == 0
    assert "pose unknown" in capsys.readouterr().out
    rows = np.loadtxt(out / "limit.csv", delimiter=",", skiprows=1)
    assert rows.shape == (4, 5)
    z, known, full, in_known, in_full = rows.T
    np.testing.assert_allclose(z, np.linspace(-7.0, -1.0, 4))
    assert np.all(full >= known) and np.all(in_full >= in_known) and np.all(in_known >= known)
    # away from focus the defocus blur spreads the signal: the bound grows with |z|
    for column in (known, full, in_known, in_full):
        assert np.all(np.diff(column) < 0)
    assert np.all((known > 1e-4) & (known < 0.1))
    settings = json.loads((out / "limit.json").read_text())["settings"]
    assert settings["photons_per_pixel"] == pytest.approx(300.0)
    assert settings["camera"]["gain_e_per_dn"] == pytest.approx(300.0 / 79.0)
    png = cv2.imread(str(out / "limit.png"))
    assert png is not None and png.shape[0] > 200 and png.std() > 10


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [("--photons", "-3", "expected a number > 0"), ("--photons", "nan", "not a finite number"),
     ("--n-depths", "0", "expected an integer >= 2"), ("--image-size", "x", "not an integer")],
)  # fmt: skip
def test_limit_cli_rejects_bad_numbers(tmp_path, capsys, option, value, message):
    with pytest.raises(SystemExit):
        main(["limit", option, value, "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("microdepth limit: error: argument") and message in err


def test_an_input_side_beyond_twice_the_roi_is_refused_before_rendering() -> None:
    with pytest.raises(ConfigError, match="image_size 600 is more than twice the 256 px"):
        depth_crlb("dumbbell", [0.0, 1.0], image_size=600, size=64)
