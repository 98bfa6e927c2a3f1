"""Tests for the uncertainty of predictions: Gaussian head, deep ensemble, calibration, tracking."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.calibration import MIN_CALIBRATION_FRAMES, calibrated_sigma, fit_uncertainty
from microdepth.evaluate import evaluate
from microdepth.metrics import calibration_metrics, sign_metrics
from microdepth.models import DeepEnsemble, build_model, create_model, model_spec
from microdepth.train import TrainConfig, gaussian_nll, train


def _frames(batch: int, size: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 1, size, size, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------
def test_calibration_metrics_by_hand() -> None:
    # |err| / sigma = 0.5, 0.5, 1.5, 3.0: one 68 % miss (1.5 > 0.994), two 95 % hits
    m = calibration_metrics([0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 2.0], [0.5, -0.5, 1.5, 6.0])
    assert m["coverage_68"] == 0.5
    assert m["coverage_95"] == 0.75
    assert m["mean_width_68_um"] == pytest.approx(2 * 0.994458 * 1.25, rel=1e-5)
    assert m["mean_width_95_um"] == pytest.approx(2 * 1.959964 * 1.25, rel=1e-5)
    assert m["z_rms"] == pytest.approx(np.sqrt((0.25 + 0.25 + 2.25 + 9.0) / 4))
    assert m["n_sigma"] == 4
    none = calibration_metrics([1.0, 2.0], [np.nan, np.nan], [1.0, 2.0])
    assert none["n_sigma"] == 0 and np.isnan(none["coverage_95"])
    with pytest.raises(InputError, match="differ in length"):
        calibration_metrics([1.0], [1.0, 2.0], [1.0])


def test_calibration_of_a_true_gaussian_sigma() -> None:
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.2, 2.0, 20000)
    true = rng.uniform(-8, 8, sigma.size)
    pred = true + sigma * rng.standard_normal(sigma.size)
    m = calibration_metrics(pred, sigma, true)
    assert m["coverage_68"] == pytest.approx(0.68, abs=0.01)
    assert m["coverage_95"] == pytest.approx(0.95, abs=0.005)
    assert m["z_rms"] == pytest.approx(1.0, abs=0.02)
    # a sigma half as large covers far less
    assert calibration_metrics(pred, sigma / 2, true)["coverage_95"] < 0.7


def test_sign_metrics_by_hand() -> None:
    pred = np.array([0.4, -0.2, 3.0, -5.0, 0.1, 2.0])
    true = np.array([-0.5, -0.3, 2.0, 4.0, 0.0, 0.9])
    m = sign_metrics(pred, true)
    # true = 0 has no sign; near focus: -0.5 (wrong), -0.3 (right), 0.9 (right)
    assert m["n_signed"] == 5 and m["sign_error_rate"] == pytest.approx(2 / 5)
    assert m["n_near_focus"] == 3 and m["sign_error_rate_near_focus"] == pytest.approx(1 / 3)
    assert np.isnan(sign_metrics([1.0], [5.0])["sign_error_rate_near_focus"])


def test_gross_sign_errors_count_frames_beyond_twice_the_rmse() -> None:
    # 20 frames at |z| = 4 um, predicted within 0.1 um except two on the wrong side
    # (-4 for +4): RMSE = sqrt(2 * 64 / 20) = 2.53 um, so |z| > 5.06 um would be needed
    # and no frame counts; with 200 frames the RMSE is 0.80 um and both errors count.
    for n, expected_n, expected_rate in ((20, 0, float("nan")), (200, 200, 2 / 200)):
        true = np.full(n, 4.0)
        true[::2] = -4.0
        pred = true + 0.1
        pred[1], pred[3] = -4.0, -4.0
        m = sign_metrics(pred, true)
        rmse = float(np.sqrt(np.mean((pred - true) ** 2)))
        assert m["gross_sign_um"] == pytest.approx(2 * rmse)
        assert m["n_gross"] == expected_n
        if expected_n:
            assert m["gross_sign_error_rate"] == pytest.approx(expected_rate)
        else:
            assert np.isnan(m["gross_sign_error_rate"])


def test_fit_uncertainty_scales_a_model_sigma_and_replaces_a_point_one() -> None:
    gauss = create_model("cnn", image_size=32, head="gaussian")
    rng = np.random.default_rng(1)
    true = rng.uniform(0, 10, 400)
    pred = true + 0.6 * rng.standard_normal(400)
    rec = fit_uncertainty(gauss, pred, np.full(400, 0.3), true)
    assert rec.kind == "model" and rec.scale == pytest.approx(2.0, rel=0.1)
    sigma = calibrated_sigma(np.full(400, 0.3), rec)
    assert calibration_metrics(pred, sigma, true)["coverage_95"] == pytest.approx(0.95, abs=0.03)
    point = fit_uncertainty(create_model("cnn", image_size=32), pred, np.full(400, np.nan), true)
    assert point.kind == "residual" and point.residual_um == pytest.approx(0.6, rel=0.1)
    assert np.all(calibrated_sigma(np.full(3, np.nan), point) == point.residual_um)
    # a checkpoint from before the record existed: the validation RMSE
    old = ckpt.CheckpointMeta.from_json(
        {"model": {"name": "cnn"}, "metrics": {"best_epoch": 3, "best_val_mse": 0.25}}
    )
    assert old.uncertainty.kind == "residual" and old.uncertainty.n == 0
    assert np.all(calibrated_sigma(np.full(2, np.nan), old.uncertainty) == 0.5)


# ---------------------------------------------------------------------------
# models
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["cnn", "physics-cnn", "resnet18", "physics-only"])
def test_gaussian_head(name: str) -> None:
    torch.manual_seed(0)
    model = create_model(name, image_size=64, head="gaussian")
    assert model.head_type == "gaussian" and model.model_kwargs["head"] == "gaussian"
    x = _frames(3, 64)
    depth = model(x)
    assert depth.shape == (3,)
    mean, log_var = model(x, return_log_var=True)
    assert torch.equal(mean, depth) and log_var.shape == (3,)
    d2, sigma = model.predict_with_sigma(x)
    torch.testing.assert_close(d2, depth)
    torch.testing.assert_close(sigma, torch.exp(0.5 * log_var))
    loss = gaussian_nll(mean, log_var, torch.tensor([1.0, 2.0, 3.0]))
    loss.backward()
    assert model.head.weight.grad is not None and torch.isfinite(model.head.weight.grad).all()
    assert float(model.head.weight.grad[1].abs().sum()) > 0  # the variance learns too


def test_point_head_has_no_sigma_of_its_own() -> None:
    model = create_model("cnn", image_size=32)
    depth, sigma = model.predict_with_sigma(_frames(2, 32))
    assert depth.shape == (2,) and torch.isnan(sigma).all()
    with pytest.raises(ConfigError, match="point head"):
        model(_frames(2, 32), return_log_var=True)
    with pytest.raises(ConfigError, match="head must be one of"):
        create_model("cnn", head="laplace")


def test_gaussian_nll_by_hand() -> None:
    mean, log_var, y = (
        torch.tensor([0.0, 1.0]),
        torch.log(torch.tensor([1.0, 4.0])),
        torch.tensor([1.0, 3.0]),
    )
    expected = 0.5 * ((0.0 + 1.0 / 1.0) + (np.log(4.0) + 4.0 / 4.0)) / 2
    assert float(gaussian_nll(mean, log_var, y)) == pytest.approx(expected)


def test_ensemble_sigma_is_the_mixture_variance() -> None:
    torch.manual_seed(0)
    members = [create_model("physics-cnn", image_size=48, head="gaussian") for _ in range(3)]
    ens = DeepEnsemble(members).eval()
    x = _frames(4, 48)
    with torch.no_grad():
        outs = [m.predict_with_sigma(x) for m in members]
        mean, sigma = ens.predict_with_sigma(x)
        depth = ens(x)
    mu = torch.stack([o[0] for o in outs])
    var = torch.stack([o[1] ** 2 for o in outs])
    torch.testing.assert_close(depth, mu.mean(0))
    torch.testing.assert_close(mean, mu.mean(0))
    expected = var.mean(0) + mu.var(0, unbiased=False)
    torch.testing.assert_close(sigma**2, expected, rtol=1e-5, atol=1e-6)
    # point members: the spread of their depths alone
    points = DeepEnsemble([create_model("cnn", image_size=48) for _ in range(2)]).eval()
    with torch.no_grad():
        a, b = (m(x) for m in points.members)
        _, s = points.predict_with_sigma(x)
    torch.testing.assert_close(s, (a - b).abs() / 2, rtol=1e-5, atol=1e-6)


def test_ensemble_rebuilds_from_its_spec_and_refuses_mixed_members() -> None:
    ens = DeepEnsemble([create_model("cnn", image_size=32) for _ in range(2)])
    spec = model_spec(ens)
    assert spec == {"name": "cnn", "kwargs": {"image_size": 32}, "ensemble": 2}
    again = build_model(spec)
    assert isinstance(again, DeepEnsemble) and again.size == 2
    assert set(again.state_dict()) == set(ens.state_dict())
    with pytest.raises(ConfigError, match="share one architecture"):
        DeepEnsemble([create_model("cnn", image_size=32), create_model("cnn", image_size=48)])
    with pytest.raises(ConfigError, match="at least 2"):
        DeepEnsemble([create_model("cnn", image_size=32)])


@pytest.mark.parametrize("kind", ["gaussian", "ensemble"])
def test_onnx_gives_depth_and_sigma(
    kind: str, tmp_path: Path, make_blur_dataset: Callable[..., np.ndarray]
) -> None:
    ort = pytest.importorskip("onnxruntime")
    from microdepth.export import export_onnx
    from microdepth.physics import locate_robots

    torch.manual_seed(0)
    if kind == "gaussian":
        model = create_model("physics-cnn", image_size=48, head="gaussian").eval()
    else:
        model = DeepEnsemble([create_model("physics-cnn", image_size=48) for _ in range(2)]).eval()
    for m in getattr(model, "members", [model]):
        m.physics.feature_mean.uniform_(0.0, 3.0)
        m.physics.feature_std.uniform_(0.5, 2.0)
    path = export_onnx(model, tmp_path / "model.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == ["depth_um", "sigma_um"]
    make_blur_dataset(tmp_path / "frames", n=4, size=48, seed=4)
    images = torch.from_numpy(
        np.stack([cv2.imread(str(p), 0) for p in sorted((tmp_path / "frames").glob("*.png"))])
        / 255.0
    ).float()[:, None]
    boxes, _ = locate_robots(images[:, 0])
    depth, sigma = session.run(None, {"images": images.numpy(), "boxes": boxes.numpy()})
    with torch.no_grad():
        ref_depth, ref_sigma = model.predict_with_sigma(images, boxes)
    np.testing.assert_allclose(depth, ref_depth.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(sigma, ref_sigma.numpy(), rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def blur(
    tmp_path_factory: pytest.TempPathFactory, make_blur_dataset: Callable[..., np.ndarray]
) -> Path:
    root = tmp_path_factory.mktemp("unc")
    make_blur_dataset(root / "data", n=96, size=32, seed=5)
    make_blur_dataset(root / "fresh", n=80, size=32, seed=6)  # held out: another draw
    return root


@pytest.fixture(scope="module")
def gaussian_run(blur: Path, tiny_config: Callable[..., TrainConfig]) -> Path:
    torch.set_num_threads(2)
    cfg = tiny_config(blur / "data", blur / "gauss", head="gaussian", epochs=12)
    cfg.fractions = (0.6, 0.2, 0.2)
    train(cfg)
    return blur / "gauss"


def test_gaussian_head_is_calibrated_on_held_out_frames(blur: Path, gaussian_run: Path) -> None:
    _, meta = ckpt.read_checkpoint(gaussian_run)
    assert meta.model.kwargs["head"] == "gaussian"
    assert meta.uncertainty.kind == "model" and meta.uncertainty.split == "val"
    run = json.loads((gaussian_run / "run.json").read_text())
    assert run["selection"] == "val_nll" and "val_nll" in run["history"][0]
    res = evaluate(gaussian_run, blur / "fresh", device="cpu")
    u = res.uncertainty
    assert res.metrics["n"] == 80 and u["n_sigma"] == 80
    # 80 frames: the binomial spread of a 95 % coverage is about 2.4 %
    assert 0.85 <= u["coverage_95"] <= 1.0, u
    assert 0.5 <= u["coverage_68"] <= 0.9, u
    assert u["mean_width_95_um"] == pytest.approx(1.959964 / 0.994458 * u["mean_width_68_um"])
    # the interval is informative: narrower than the 10 um depth range
    assert u["mean_width_95_um"] < 6.0, u
    # and the sigma follows the error: frames with the larger sigma err more
    err = np.abs(res.predicted - res.true)
    assert res.sigma is not None
    big = res.sigma > np.median(res.sigma)
    assert err[big].mean() > err[~big].mean()


def test_evaluate_reports_calibration_and_sign(
    gaussian_run: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[[str, list[str]], int]
) -> None:
    argv = ["evaluate", "--checkpoint", str(gaussian_run), "--device", "cpu", "--no-plots"]
    assert run_cli("_evaluate", [*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("coverage_68", "coverage_95", "mean_width_68_um", "mean_width_95_um"):
        assert 0 <= out[key] < 100
    # depths 0..10 um: only estimates of frames next to 0 um can have the wrong sign
    run = json.loads((gaussian_run / "run.json").read_text())
    labels = (Path(run["data"]) / "labels.txt").read_text().split("\n")
    true = np.array([float(labels[i].split()[2]) for i in run["split"]["test"]])
    assert out["n_signed"] == out["n"] and out["n_near_focus"] == int(np.sum(true < 1.0))
    assert 0.0 <= out["sign_error_rate"] <= out["n_near_focus"] / out["n"]
    assert out["sigma_source"]["kind"] == "model" and out["sigma_source"]["head"] == "gaussian"
    assert run_cli("_evaluate", argv) == 0
    text = capsys.readouterr().out
    assert "inside the 68 % interval" in text and "inside the 95 % interval" in text
    assert "near focus (|z| < 1 um)" in text


def test_ensemble_trains_members_and_loads_as_one(
    blur: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    torch.set_num_threads(2)
    cfg = tiny_config(blur / "data", tmp_path / "ens", ensemble=2, epochs=2)
    result = train(cfg)
    assert len(result.members) == 2
    assert [m.run_dir.name for m in result.members] == ["member0", "member1"]
    w0, w1 = (ckpt.read_checkpoint(m.checkpoint)[0] for m in result.members)
    assert not torch.equal(w0["model.head.weight"], w1["model.head.weight"])  # other seeds
    model, meta = ckpt.load_model(tmp_path / "ens")
    assert isinstance(model, DeepEnsemble) and model.size == 2
    assert meta.model.ensemble == 2 and meta.uncertainty.kind == "model"
    # the ensemble's test metrics, with a sigma of its own, in run.json
    run = json.loads((tmp_path / "ens" / "run.json").read_text())
    assert run["ensemble"] == 2 and run["test_metrics"]["n_sigma"] == run["n_test"]
    from microdepth import DepthEstimator

    est = DepthEstimator.from_checkpoint(tmp_path / "ens", device="cpu")
    paths = sorted((blur / "fresh").glob("*.png"))[:3]
    frames = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]
    batch = est.predict_batch(frames)
    # two epochs make a poor model with a wide interval: the frames (one whole
    # ring each) are not refused by the frame checks, only perhaps by the range
    assert set(batch.status) <= {"ok", "out_of_range"}
    # the estimator's sigma: the members' mixture sigma times the validation scale
    images = torch.from_numpy(np.stack([est.prepare(f).image for f in frames]))[:, None]
    with torch.no_grad():
        depth, sigma = model.predict_with_sigma(images)
    np.testing.assert_allclose(batch.depth_um, depth.numpy(), rtol=1e-5, atol=1e-5)
    scale = meta.uncertainty.scale
    np.testing.assert_allclose(batch.sigma_um, scale * sigma.numpy(), rtol=1e-5)
    # the same command again resumes the finished members instead of retraining
    again = train(tiny_config(blur / "data", tmp_path / "ens", ensemble=2, epochs=2))
    assert [m.resumed_from_epoch for m in again.members] == [2, 2]


def test_train_cli_head_and_ensemble_flags() -> None:
    import argparse

    from microdepth.cli._train import add_parser, config_from_args

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    cfg = config_from_args(parser.parse_args(["train", "--head", "gaussian", "--ensemble", "3"]))
    assert (cfg.head, cfg.ensemble) == ("gaussian", 3)
    with pytest.raises(SystemExit):  # refused by the option's type before any config
        parser.parse_args(["train", "--ensemble", "0"])


def test_a_sigma_scale_needs_enough_held_out_frames() -> None:
    gaussian = SimpleNamespace(head_type="gaussian")
    rng = np.random.default_rng(0)
    # the model says 1 um, the errors are 2 um: 400 frames fit a scale near 2
    err = rng.normal(0.0, 2.0, 400)
    fitted = fit_uncertainty(gaussian, err, np.ones(400), np.zeros(400))
    assert fitted.scale == pytest.approx(float(np.sqrt(np.mean(err**2))), rel=1e-12)
    assert 1.8 < fitted.scale < 2.2
    # two frames (errors of 536 um) would give a scale of 536: it stays 1, and n says why
    few = fit_uncertainty(gaussian, np.array([536.0, -536.0]), np.ones(2), np.zeros(2))
    assert (few.kind, few.scale, few.n) == ("model", 1.0, 2)
    edge = MIN_CALIBRATION_FRAMES
    assert fit_uncertainty(gaussian, err[:edge], np.ones(edge), np.zeros(edge)).scale != 1.0
    assert fit_uncertainty(gaussian, err[: edge - 1], np.ones(edge - 1),
                           np.zeros(edge - 1)).scale == 1.0  # fmt: skip
