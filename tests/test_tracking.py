"""Tests for microdepth.tracking: known answers, a reference filter, a moving robot."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from microdepth._errors import ConfigError, InputError
from microdepth.tracking import DepthKalman, filter_series


def van_loan(q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the continuous white-acceleration model by Van Loan's matrix exponential.

    Independent of the closed form the filter uses: exp([[-A, G G^T], [0, A^T]] dt)
    gives F = block22^T and Q = F block12.
    """
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    gq = np.array([[0.0, 0.0], [0.0, q]])
    m = np.zeros((4, 4))
    m[:2, :2], m[:2, 2:], m[2:, 2:] = -a, gq, a.T
    e = expm(m * dt)
    f = e[2:, 2:].T
    return f, f @ e[:2, 2:]


def reference_filter(
    depths: np.ndarray, sigmas: np.ndarray, times: np.ndarray, q: float, v_sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Textbook matrix Kalman filter (predict, then update when a depth is given)."""
    h = np.array([[1.0, 0.0]])
    x: np.ndarray | None = None
    p = np.zeros((2, 2))
    out_d, out_s = [], []
    for k, (z, s, t) in enumerate(zip(depths, sigmas, times, strict=True)):
        if x is not None:
            f, qm = van_loan(q, t - times[k - 1])
            x, p = f @ x, f @ p @ f.T + qm
        if np.isfinite(z):
            if x is None:
                x, p = np.array([z, 0.0]), np.diag([s * s, v_sigma**2])
            else:
                gain = p @ h.T / (h @ p @ h.T + s * s)
                x = x + (gain * (z - h @ x)).ravel()
                p = (np.eye(2) - gain @ h) @ p
        out_d.append(np.nan if x is None else x[0])
        out_s.append(np.nan if x is None else math.sqrt(p[0, 0]))
    return np.asarray(out_d), np.asarray(out_s)


def test_first_measurement_starts_the_track() -> None:
    kf = DepthKalman(process_noise=1.0)
    assert all(math.isnan(v) for v in kf.update(float("nan"), 0.5, t=0.0))
    assert not kf.initialised
    assert kf.update(3.25, 0.4, t=0.1) == (3.25, 0.4)
    assert kf.initialised and kf.velocity_um_s == 0.0
    np.testing.assert_allclose(kf.covariance, [[0.16, 0.0], [0.0, 100.0]])


def test_without_process_noise_it_is_the_weighted_line_fit() -> None:
    # q = 0 and a flat velocity prior: the filter's estimate at the last frame is
    # the weighted least-squares line through all measurements, and its sigma
    # the fit's standard error there (closed form, irregular times).
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.02, 0.2, 25))
    sigma = rng.uniform(0.2, 1.0, t.size)
    z = 1.5 - 0.8 * t + sigma * rng.standard_normal(t.size)
    d, s = filter_series(z, sigma, t, process_noise=0.0, initial_velocity_sigma_um_s=1e6)
    design = np.stack([np.ones_like(t), t - t[-1]], axis=1)
    w = 1.0 / sigma**2
    cov = np.linalg.inv(design.T @ (design * w[:, None]))
    beta = cov @ design.T @ (w * z)
    assert d[-1] == pytest.approx(beta[0], abs=1e-7)
    assert s[-1] == pytest.approx(math.sqrt(cov[0, 0]), rel=1e-6)


@pytest.mark.numerics
def test_steady_state_gain_solves_the_riccati_equation() -> None:
    q, dt, sigma = 2.0, 0.05, 0.4
    kf = DepthKalman(process_noise=q, frame_interval_s=dt)
    for _ in range(3000):
        _, post_sigma = kf.update(1.0, sigma)
    f, qm = van_loan(q, dt)
    h = np.array([[1.0, 0.0]])
    prior = solve_discrete_are(f.T, h.T, qm, np.array([[sigma**2]]))
    gain = (prior @ h.T / (prior[0, 0] + sigma**2)).ravel()
    np.testing.assert_allclose(kf.gain, gain, rtol=1e-9)
    assert post_sigma == pytest.approx(math.sqrt((1 - gain[0]) * prior[0, 0]), rel=1e-9)
    # For these numbers the filter weighs a new frame by about 0.27.
    assert 0.2 < kf.gain[0] < 0.35


def test_equals_a_reference_filter_on_irregular_frames_with_gaps() -> None:
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.choice([0.0, 0.03, 0.05, 0.4], 80, p=[0.05, 0.5, 0.4, 0.05]))
    sigma = rng.uniform(0.1, 0.8, t.size)
    z = np.sin(t) * 3 + sigma * rng.standard_normal(t.size)
    z[[0, 1, 17, 18, 19, 50]] = np.nan  # no robot at the start and in two gaps
    d, s = filter_series(z, sigma, t, process_noise=4.0, initial_velocity_sigma_um_s=5.0)
    rd, rs = reference_filter(z, sigma, t, q=4.0, v_sigma=5.0)
    np.testing.assert_allclose(d, rd, rtol=1e-9, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(s, rs, rtol=1e-9, atol=1e-12, equal_nan=True)
    assert np.isnan(d[:2]).all() and np.isfinite(d[2:]).all()


def test_a_missing_frame_only_predicts() -> None:
    kf = DepthKalman(process_noise=0.5)
    for k in range(19):
        kf.update(2.0 + 1.0 * k * 0.1, 0.05, t=k * 0.1)
    depth, sigma = kf.update(2.0 + 1.9, 0.05, t=1.9)
    v = kf.velocity_um_s
    assert v == pytest.approx(1.0, abs=0.05)
    ahead = kf.predict(2.3)  # no state change
    assert kf.time_s == 1.9
    d2, s2 = kf.update(float("nan"), None, t=2.3)
    assert (d2, s2) == pytest.approx(ahead)
    assert d2 == pytest.approx(depth + 0.4 * v)
    assert s2 > sigma
    # an infinite sigma (a refused frame) also only predicts
    d3, s3 = kf.update(100.0, float("inf"), t=2.4)
    assert d3 == pytest.approx(d2 + 0.1 * v) and s3 > s2


def test_gate_rejects_an_outlier_then_follows_a_real_jump() -> None:
    kf = DepthKalman(process_noise=1.0, gate=4.0, max_rejections=2, frame_interval_s=0.1)
    for _ in range(30):
        kf.update(1.0, 0.1)
    depth, _ = kf.update(9.0, 0.1)
    assert kf.rejected and depth == pytest.approx(1.0, abs=1e-6)
    kf.update(1.0, 0.1)
    assert not kf.rejected
    for _ in range(2):
        kf.update(9.0, 0.1)
        assert kf.rejected
    assert kf.update(9.0, 0.1) == (9.0, 0.1)  # third in a row: the robot did move
    assert not kf.rejected


def test_reset_and_default_times() -> None:
    kf = DepthKalman(frame_interval_s=0.5, measurement_sigma_um=0.3)
    kf.update(1.0)
    kf.update(1.2)
    assert kf.time_s == 0.5
    kf.reset()
    assert not kf.initialised and kf.time_s is None
    assert kf.update(5.0, None, t=10.0) == (5.0, 0.3)
    d_series, s_series = filter_series([1.0, 1.2, 1.1], 0.3, frame_interval_s=0.5)
    kf = DepthKalman(frame_interval_s=0.5)
    stepped = [kf.update(z, 0.3) for z in (1.0, 1.2, 1.1)]
    assert stepped == list(zip(d_series, s_series, strict=True))


def test_bad_input() -> None:
    kf = DepthKalman()
    kf.update(1.0, 0.2, t=1.0)
    with pytest.raises(InputError, match="backwards"):
        kf.update(1.0, 0.2, t=0.5)
    with pytest.raises(InputError, match="sigma_um must be > 0"):
        kf.update(1.0, 0.0, t=2.0)
    with pytest.raises(ConfigError, match="measurement_sigma_um"):
        kf.update(1.0, None, t=2.0)
    with pytest.raises(InputError, match="finite time"):
        kf.update(1.0, 0.2, t=float("nan"))
    for bad in ({"process_noise": -1.0}, {"frame_interval_s": 0.0}, {"gate": float("nan")}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            DepthKalman(**bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"shape \(3,\)"):
        filter_series([1.0, 2.0, 3.0], [0.1, 0.2])
    with pytest.raises(InputError, match="times_s"):
        filter_series([1.0, 2.0, 3.0], 0.1, [0.0, 1.0])


def moving_robot(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """20 s at 20 frames/s of a robot swinging 3 um about 4 um depth with a slow ramp.

    Measurements carry Gaussian errors of known, frame-varying sigma (0.3 to
    1 um) and 10 % of frames have no measurement. Returns (t, truth, z, sigma).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(400) / 20.0
    truth = 4.0 + 3.0 * np.sin(2 * np.pi * t / 8.0) + 0.05 * t
    sigma = rng.uniform(0.3, 1.0, t.size)
    z = truth + sigma * rng.standard_normal(t.size)
    z[rng.random(t.size) < 0.1] = np.nan
    return t, truth, z, sigma


@pytest.mark.numerics
def test_lowers_the_error_on_a_moving_robot() -> None:
    t, truth, z, sigma = moving_robot()
    # q from the motion: a ~ 3 (2 pi / 8)^2 ~ 1.9 um/s^2 over tau ~ 1.3 s -> q ~ 4.
    d, s = filter_series(z, sigma, t, process_noise=4.0)
    ok = np.isfinite(z)
    raw_rmse = float(np.sqrt(np.mean((z[ok] - truth[ok]) ** 2)))
    settled = slice(20, None)  # after the first second
    err = d[settled] - truth[settled]
    filt_rmse = float(np.sqrt(np.mean(err**2)))
    assert 0.6 < raw_rmse < 0.8
    assert filt_rmse < 0.45 * raw_rmse, (raw_rmse, filt_rmse)
    # The reported sigma is honest: about 68 % of errors inside +-1 sigma.
    inside = float(np.mean(np.abs(err) <= s[settled]))
    assert 0.55 < inside < 0.85
    # Every frame gets a depth, the missing ones included.
    assert np.isfinite(d).all()


@pytest.mark.slow
def test_lowers_the_error_on_simulated_frames_of_a_moving_robot(tmp_path: Path) -> None:
    """Frames -> a small trained model -> `microdepth.live.watch` -> raw vs filtered.

    A dumbbell robot (0.4 scale, 64x64 px, a noisy camera: 0.5 e-/DN) is
    rendered at 400 depths in 0.5..8 um (four camera seeds) to train the
    OTMR CNN at 64x64 for 15 epochs; then at 20 frames/s for 8 s swinging
    1.75 um about 2.75 um (period 8 s), written as a TIFF stack and watched.
    The filter uses the checkpoint's validation RMSE as every frame's sigma.
    """
    import cv2
    import tifffile
    import torch

    from microdepth.live import LiveRow, watch
    from microdepth.simulate import Camera, create_robot, render_scan
    from microdepth.train import TrainConfig, train

    torch.set_num_threads(2)
    robot = create_robot("dumbbell", scale=0.4)
    camera = Camera(gain_e_per_dn=0.5)
    rng = np.random.default_rng(0)
    depths = np.sort(rng.uniform(0.5, 8.0, 400))
    data = tmp_path / "data"
    data.mkdir()
    lines = []
    for k in range(4):
        scan = render_scan(robot, depths[k::4], seed=10 + k, size=64, camera=camera)
        for j, (image, z) in enumerate(zip(scan.images, depths[k::4], strict=True)):
            cv2.imwrite(str(data / f"s{k}_f{j:04d}.png"), image)
            lines.append(f"s{k}_f{j:04d}.png {k} {z:.4f}")
    (data / "labels.txt").write_text("\n".join(lines) + "\n")
    cfg = {"out": str(tmp_path / "run"), "data": str(data), "model": "cnn", "image_size": 64}
    cfg |= {"epochs": 15, "batch_size": 16, "preprocess": False, "device": "cpu"}
    cfg |= {"fractions": (0.8, 0.1, 0.1), "progress": False}
    train(TrainConfig.from_dict(cfg))

    t = np.arange(160) / 20.0
    # 1..4.5 um: at the far end the robot barely stands out of this camera's
    # noise, and a frame where the localisation finds no robot is refused.
    truth = 2.75 + 1.75 * np.sin(2 * np.pi * t / 8.0)
    scan = render_scan(robot, truth, seed=5, size=64, camera=camera)
    tifffile.imwrite(
        tmp_path / "moving.tif", scan.images, imagej=True, metadata={"finterval": 0.05}
    )
    rows: list[LiveRow] = []
    watch(
        tmp_path / "moving.tif",
        tmp_path / "run",
        kalman=DepthKalman(process_noise=3.0),
        on_row=rows.append,
        device="cpu",
    )
    ok = np.array([r.status == "ok" for r in rows])
    assert ok.mean() > 0.9
    raw = np.array([r.depth_um for r in rows])
    filtered = np.array([r.filtered_depth_um for r in rows])
    raw_rmse = float(np.sqrt(np.mean((raw[ok] - truth[ok]) ** 2)))
    # every frame has a filtered depth, the refused ones included
    filt_rmse = float(np.sqrt(np.mean((filtered - truth) ** 2)))
    print(f"frames: raw RMSE {raw_rmse:.3f} um ({ok.sum()} frames), filtered {filt_rmse:.3f} um")
    assert raw_rmse < 0.2
    assert filt_rmse < 0.9 * raw_rmse, (raw_rmse, filt_rmse)
