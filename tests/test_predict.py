"""Tests for microdepth.predict: estimator parity with training, CSV, bad files, ONNX."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import tifffile
import torch

from microdepth import DepthEstimator
from microdepth._errors import FrameError, InputError
from microdepth.data import FrameDataset
from microdepth.io import read_dataset
from microdepth.predict import CSV_COLUMNS, FramePrediction, StreamFrame, predict_files
from microdepth.predict._frames import check_pool
from microdepth.tracking import DepthKalman, filter_series
from microdepth.train import TrainConfig, train


@pytest.fixture(scope="module")
def run_dir(
    tmp_path_factory: pytest.TempPathFactory,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> Path:
    root = tmp_path_factory.mktemp("pred")
    make_blur_dataset(root / "data", n=40, size=48, seed=2)
    cfg = tiny_config(root / "data", root / "run", model="physics-cnn", epochs=1)
    cfg.preprocess, cfg.roi_size = True, 40  # the full chain: denoise, locate, crop, resize
    train(cfg)
    return root


def test_estimator_matches_the_training_path(run_dir: Path) -> None:
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    index = read_dataset(run_dir / "data")
    ds = FrameDataset(index, range(6), image_size=32, roi_size=40, preprocess=True)
    images = torch.stack([ds[k][0] for k in range(6)])
    with torch.no_grad():
        reference = est.model(images).numpy()
    raw = [cv2.imread(str(index.paths[k]), cv2.IMREAD_UNCHANGED) for k in range(6)]
    np.testing.assert_allclose(est.predict_batch(raw), reference, rtol=1e-5, atol=1e-5)
    assert est.predict(raw[0]) == pytest.approx(float(reference[0]), abs=1e-5)
    detail = est.predict_detailed(raw[:1])[0]
    r0, c0, r1, c1 = detail.box
    assert 0 <= r0 < r1 <= 48 and 0 <= c0 < c1 <= 48


def test_estimator_bad_frames(run_dir: Path) -> None:
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    with pytest.raises(FrameError):
        est.predict(np.zeros((48, 48, 5), np.uint8))
    with pytest.raises(FrameError, match="constant"):
        est.predict(np.full((48, 48), 7, np.uint8))
    with pytest.raises(InputError, match="predict\\(\\)"):
        est.predict_batch(np.zeros((48, 48), np.float32))


def test_a_frame_check_that_fails_marks_its_frame_only(
    run_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The check's verdict is read after the model ran: its error becomes that
    frame's ``error`` status, and the other frames keep their results."""
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    index = read_dataset(run_dir / "data")
    raw = [cv2.imread(str(index.paths[k]), cv2.IMREAD_UNCHANGED) for k in range(3)]
    want = est.predict_batch(raw)
    real = est.assess

    def assess(frame: np.ndarray, *, source: object = "frame") -> tuple[str, str]:
        if source == "frame 1":
            raise FrameError(source, "the check could not read it")
        return real(frame, source=source)

    monkeypatch.setattr(est, "assess", assess)
    got = est.predict_batch(raw)
    assert got.status == [want.status[0], "error", want.status[2]]
    assert got[1].detail == "the check could not read it"
    np.testing.assert_array_equal(got.depth_um, want.depth_um)


def test_predict_cli_keeps_good_rows(
    run_dir: Path, tmp_path: Path, run_cli: Callable[[str, list[str]], int]
) -> None:
    frames = sorted((run_dir / "data").glob("*.png"))[:3]
    stack = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in frames])
    tifffile.imwrite(tmp_path / "stack.tif", stack, photometric="minisblack")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    out = tmp_path / "preds.csv"
    argv = ["predict", "--checkpoint", str(run_dir / "run"), "--out", str(out), "--no-progress"]
    argv += [str(frames[0]), str(tmp_path / "broken.png"), str(tmp_path / "stack.tif")]
    assert run_cli("_predict", argv) == 1
    rows = list(csv.DictReader(out.open()))
    assert [(Path(r["file"]).name, r["frame"]) for r in rows] == [
        (frames[0].name, "0"),
        ("stack.tif", "0"),
        ("stack.tif", "1"),
        ("stack.tif", "2"),
    ]
    # The first page of the stack is the first frame: same depth.
    assert float(rows[0]["depth_um"]) == pytest.approx(float(rows[1]["depth_um"]), abs=1e-5)
    assert {"box_row0", "box_col1", "robot_found"} <= set(rows[0])
    argv = ["predict", "--checkpoint", str(run_dir / "run"), "--out", str(tmp_path / "b.csv")]
    assert run_cli("_predict", [*argv, str(frames[1]), "--no-progress"]) == 0


def test_a_bad_page_of_a_stack_loses_only_itself(run_dir: Path, tmp_path: Path) -> None:
    """One NaN page of a float stack used to lose the whole stack (no rows at all)."""
    frames = sorted((run_dir / "data").glob("*.png"))[:4]
    stack = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in frames]) / 255.0
    stack = stack.astype(np.float32)
    stack[2, 5, 7] = np.nan
    tifffile.imwrite(tmp_path / "float.tif", stack, photometric="minisblack")
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    table = predict_files(est, [tmp_path / "float.tif", tmp_path / "missing.png"])
    assert [int(r["frame"]) for r in table.rows] == [0, 1, 3]
    assert [(Path(f.file).name, f.frame) for f in table.failed] == [
        ("float.tif", 2),
        ("missing.png", None),
    ]
    assert "NaN" in table.failed[0].problem and "float.tif frame 2: " in str(table.failed[0])
    # the good pages have the depths of the same frames read one by one
    alone = est.predict_batch([stack[0], stack[1], stack[3]]).depth_um
    np.testing.assert_allclose([float(r["depth_um"]) for r in table.rows], alone, atol=1e-5)


@pytest.mark.parametrize("name", ["physics-cnn", "physics-resnet18", "cnn"])
def test_onnx_matches_torch(
    name: str, tmp_path: Path, make_blur_dataset: Callable[..., np.ndarray]
) -> None:
    ort = pytest.importorskip("onnxruntime")
    from microdepth.export import export_onnx
    from microdepth.models import create_model
    from microdepth.physics import locate_robots

    torch.manual_seed(0)
    model = create_model(name, image_size=48).eval()
    if hasattr(model, "physics"):  # non-trivial normalisation statistics
        model.physics.feature_mean.uniform_(0.0, 3.0)
        model.physics.feature_std.uniform_(0.5, 2.0)
    path = export_onnx(model, tmp_path / "model.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    folder = tmp_path / "frames"
    make_blur_dataset(folder, n=5, size=48, seed=4)
    images = torch.from_numpy(
        np.stack([cv2.imread(str(p), 0) for p in sorted(folder.glob("*.png"))]) / 255.0
    ).float()[:, None]
    boxes, found = locate_robots(images[:, 0])
    assert bool(found.all())
    feeds = {"images": images.numpy(), "boxes": boxes.numpy()}
    feeds = {i.name: feeds[i.name] for i in session.get_inputs()}
    onnx_depth = session.run(None, feeds)[0]
    with torch.no_grad():
        torch_depth = model(images, boxes).numpy()
    assert onnx_depth.shape == (5,)
    np.testing.assert_allclose(onnx_depth, torch_depth, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------
# uncertainty, status and tracking on a simulated robot
# ---------------------------------------------------------------------------
def moving_robot(
    sim_robot: Any, n: int = 80, fps: float = 10.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, true depths and frames of the small dumbbell swinging 1.25 um about 2.75 um."""
    t = np.arange(n) / fps
    truth = 2.75 + 1.25 * np.sin(2 * np.pi * t / 8.0)
    return t, truth, sim_robot.frames(truth, seed=21)


class _KnownDepths(torch.nn.Module):
    """A model whose outputs are known: frame k carries k in its two top-left pixels
    (256 * a + b, gray levels), and the depth returned for it is ``depths[k]``."""

    def __init__(self, depths: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("depths", torch.as_tensor(depths, dtype=torch.float64))

    def forward(self, x: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
        code = torch.round(x[:, 0, 0, :2].double() * 255.0).long()
        return self.depths[code[:, 0] * 256 + code[:, 1]].float()


@pytest.mark.numerics
def test_track_filters_the_models_depths_of_known_noise(
    synthetic_robot: Callable[..., np.ndarray],
) -> None:
    """`DepthEstimator.track` with a model whose depths are a constant-velocity track
    plus Gaussian noise of known sigma: the filter the estimator runs gets exactly
    those depths, times and sigma, and its error is the Kalman filter's, not the raw one.

    Without acceleration the error of the steady-state filter, whose process noise is
    above the motion's (none), is no larger than the sigma it reports (the Riccati
    solution, 0.37 of the measurement sigma here). Over the 250 settled frames, its
    errors correlated over about 1 / gain ~ 7 frames, the filtered RMSE is known to
    about 1 / sqrt(2 * 35) ~ 12 % and the raw one to 5 %: a ratio of 0.6 lies about
    five standard errors above the expected 0.37. (numpy's generator draws the same
    noise on every machine; the margins hold for any draw.)
    """
    n, fps, sigma = 300, 10.0, 0.3
    t = np.arange(n) / fps
    truth = 2.0 + 0.1 * t  # um, a constant velocity of 0.1 um/s
    rng = np.random.default_rng(11)
    measured = truth + sigma * rng.standard_normal(n)
    frame = synthetic_robot((64, 64), (32, 32), 12)
    frames = []
    for k in range(n):
        f = frame.copy()
        f[0, 0], f[0, 1] = divmod(k, 256)
        frames.append(f)
    frames[40] = np.zeros((64, 64, 5), np.uint8)  # not one frame: only predicts
    meta = {"preprocess": {"enabled": False, "roi_size": 64, "image_size": 64}}
    est = DepthEstimator(_KnownDepths(measured), meta, device="cpu", check_frames=False)
    out = est.track(iter(frames), t, process_noise=0.01, measurement_sigma_um=sigma)
    assert [p.status for p in out].count("ok") == n - 1 and out[40].status == "error"
    raw = np.array([p.depth_um for p in out])
    ok = np.isfinite(raw)
    np.testing.assert_allclose(raw[ok], measured[ok], atol=1e-5)  # float32 of the model
    filtered = np.array([p.filtered_depth_um for p in out])
    fsigma = np.array([p.filtered_sigma_um for p in out])
    np.testing.assert_allclose([p.time_s for p in out], t)
    from microdepth.tracking import filter_series

    ref_d, ref_s = filter_series(np.where(ok, raw, np.nan), sigma, t, process_noise=0.01)
    np.testing.assert_allclose(filtered, ref_d, rtol=1e-12)
    np.testing.assert_allclose(fsigma, ref_s, rtol=1e-12)
    assert fsigma[40] > fsigma[39]
    settled = t >= 5.0
    raw_rmse = float(np.sqrt(np.mean((raw[ok & settled] - truth[ok & settled]) ** 2)))
    filt_rmse = float(np.sqrt(np.mean((filtered[settled] - truth[settled]) ** 2)))
    steady = float(np.median(fsigma[settled]))
    assert raw_rmse == pytest.approx(sigma, rel=0.15)
    assert steady < 0.45 * sigma
    assert filt_rmse < 0.6 * raw_rmse and filt_rmse < 1.3 * steady, (filt_rmse, steady)


@pytest.mark.numerics
def test_track_on_a_moving_robot_refuses_and_filters(sim_run: Path, sim_robot: Any) -> None:
    # what the estimator wires together on real frames, whatever the trained model's
    # accuracy (known-noise depths in the test above)
    est = DepthEstimator.from_checkpoint(sim_run, device="cpu")
    t, truth, frames = moving_robot(sim_robot)
    frames = list(frames)
    frames[30] = sim_robot.empty(seed=5)  # the robot lost for a frame
    frames[50] = np.zeros((96, 96, 5), np.uint8)  # a frame no camera of ours makes
    # q from the motion: a ~ 1.25 (2 pi / 8)^2 ~ 0.8 um/s^2 changing over ~1.3 s
    out = est.track(iter(frames), t, process_noise=1.0)
    assert len(out) == len(frames)
    assert out[30].status == "no_robot" and out[50].status == "error"
    assert np.isnan(out[50].depth_um) and "not one frame" in out[50].detail
    ok = np.array([p.ok for p in out])
    assert ok.sum() >= 70
    raw = np.array([p.depth_um for p in out])
    filtered = np.array([p.filtered_depth_um for p in out])
    fsigma = np.array([p.filtered_sigma_um for p in out])
    assert np.isfinite(filtered).all() and np.isfinite(fsigma).all()
    np.testing.assert_allclose([p.time_s for p in out], t)
    # a refused frame only predicts: the filter is less sure there
    assert fsigma[30] > fsigma[29] and fsigma[50] > fsigma[49]
    # the filtered depths follow the robot (within the trained range, 1 .. 5 um)
    assert np.all((filtered > 0.0) & (filtered < 6.0))
    print(f"moving robot: raw RMSE {np.sqrt(np.nanmean((raw - truth)[ok] ** 2)):.3f} um")
    # the filter equals tracking.filter_series on the ok frames' depths and sigmas
    from microdepth.tracking import filter_series

    depth = np.where(ok, raw, np.nan)
    sigma = np.array([p.sigma_um for p in out])
    ref_d, ref_s = filter_series(
        depth, sigma, t, process_noise=1.0, measurement_sigma_um=est.fallback_sigma_um
    )
    np.testing.assert_allclose(filtered, ref_d, rtol=1e-12)
    np.testing.assert_allclose(fsigma, ref_s, rtol=1e-12)


def test_predict_cli_track(
    sim_run: Path, tmp_path: Path, run_cli: Callable[[str, list[str]], int], sim_robot: Any
) -> None:
    t, _, frames = moving_robot(sim_robot, n=24)
    tifffile.imwrite(tmp_path / "moving.tif", frames, photometric="minisblack")
    out = tmp_path / "track.csv"
    argv = ["predict", "--checkpoint", str(sim_run), str(tmp_path / "moving.tif")]
    argv += ["--out", str(out), "--no-progress", "--track", "--fps", "10", "--process-noise", "1"]
    assert run_cli("_predict", argv) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 24
    assert {"time_s", "filtered_depth_um", "filtered_sigma_um", "sigma_um", "status"} <= set(
        rows[0]
    )
    np.testing.assert_allclose([float(r["time_s"]) for r in rows], t, atol=1e-6)
    est = DepthEstimator.from_checkpoint(sim_run, device="cpu")
    tracked = est.track(frames, t, process_noise=1.0)
    np.testing.assert_allclose(
        [float(r["filtered_depth_um"]) for r in rows],
        [p.filtered_depth_um for p in tracked],
        atol=1e-5,
    )
    # without --track the columns are the plain ones
    plain = tmp_path / "plain.csv"
    argv = ["predict", "--checkpoint", str(sim_run), str(tmp_path / "moving.tif")]
    assert run_cli("_predict", [*argv, "--out", str(plain), "--no-progress"]) == 0
    assert tuple(next(csv.reader(plain.open()))) == CSV_COLUMNS


def test_prediction_result_fields(sim_run: Path, sim_robot: Any) -> None:
    est = DepthEstimator.from_checkpoint(sim_run, device="cpu")
    frames = sim_robot.frames([2.0, 3.5], seed=22)
    batch = est.predict_batch(frames)
    one = est.predict(frames[0])
    assert isinstance(one, FramePrediction) and one.ok and one.status == "ok"
    assert float(one) == one.depth_um == pytest.approx(batch.depth_um[0])
    assert one.sigma_um == pytest.approx(batch.sigma_um[0]) and one.sigma_um > 0
    assert (
        np.asarray(batch).shape == (2,)
        and len(batch) == 2
        and batch[1].depth_um == batch.depth_um[1]
    )
    assert batch.ok.all() and batch[:1].status == ["ok"]
    assert [p.depth_um for p in est.predict_detailed(frames)] == list(batch.depth_um)


def test_optimised_estimator_gives_the_plain_models_depths(
    trained_like: Callable[..., torch.nn.Module],
) -> None:
    """The inference form (norms folded, layout timed) against the model as given,
    on the six real frames."""
    from microdepth.io import read_image
    from microdepth.models import create_model
    from microdepth.samples import real_frame_paths

    torch.manual_seed(0)
    model = trained_like(create_model("physics-resnet18", image_size=64))
    meta = {"preprocess": {"enabled": True, "roi_size": 256, "image_size": 64}}
    fast = DepthEstimator(model, meta, device="cpu")
    plain = DepthEstimator(model, meta, device="cpu", optimise=False)
    frames = [read_image(p) for p in real_frame_paths()]
    got, want = fast.predict_batch(frames), plain.predict_batch(frames)
    np.testing.assert_allclose(got.depth_um, want.depth_um, rtol=2e-5, atol=2e-5)
    assert float(np.std(want.depth_um)) > 1e-3
    assert got.status == want.status
    assert fast.layout in ("contiguous", "channels_last") and plain.layout == "contiguous"
    assert plain.inference_model is plain.model is model
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.model.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.inference_model.modules())


def test_the_frame_check_thread_follows_torchs_thread_count() -> None:
    """One torch thread: the check runs in line; more: on the module's own worker."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert check_pool() is None
        torch.set_num_threads(2)
        pool = check_pool()
        assert pool is not None and pool is check_pool()
        assert pool._max_workers == 1
    finally:
        torch.set_num_threads(threads)


def test_no_prediction_is_ok_without_a_robot_and_boxes_stay_in_the_frame(
    sim_robot: Any, tmp_path: Path
) -> None:
    """60 simulated frames, -9..9 um, 96 px: far from focus and near it the physics
    branch finds no robot on the 64 px network image of the 256 px ROI, though the
    raw frame shows one. Such frames used to be ``ok``, with the whole ROI, most of
    it outside the 96 px frame, as their box."""
    from microdepth.models import create_model

    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=64)
    meta = {"preprocess": {"enabled": True, "roi_size": 256, "image_size": 64}}
    est = DepthEstimator(model, meta, device="cpu")
    depths = np.linspace(-9.0, 9.0, 60)
    frames = sim_robot.frames(depths, seed=3)
    batch = est.predict_batch(list(frames))
    found = np.asarray([p.found for p in batch])
    checked = [est.assess(f)[0] for f in frames]
    lost = [k for k in range(60) if checked[k] == "ok" and not found[k]]
    assert len(lost) >= 5, found  # the case this test is about occurs
    assert not np.any(batch.ok & ~found)
    assert all(batch[k].status == "no_robot" for k in lost)
    assert "network image" in batch[lost[0]].detail
    assert sum(batch.ok) >= 20  # frames with a robot found stay ok
    for p in batch:
        r0, c0, r1, c1 = p.box
        assert 0 <= r0 <= r1 <= 96 and 0 <= c0 <= c1 <= 96, p.box
    # the CSV says the same, and so does a run without the raw-frame checks
    for k, frame in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"f{k:02d}.png"), frame)
    rows = predict_files(est, [tmp_path]).rows
    assert not [r for r in rows if r["status"] == "ok" and r["robot_found"] == 0]
    assert all(0 <= r["box_row0"] <= r["box_row1"] <= 96 for r in rows)
    loose = DepthEstimator(model, meta, device="cpu", check_frames=False).predict_batch(frames)
    assert [p.status for p in loose] == ["ok" if f else "no_robot" for f in found]


def _untrained_estimator(size: int = 48) -> DepthEstimator:
    from microdepth.models import create_model

    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=size)
    return DepthEstimator(
        model, {"preprocess": {"enabled": False, "image_size": size}}, device="cpu"
    )


@pytest.mark.parametrize(
    ("frame", "named"),
    [
        (None, "got None"),
        (np.zeros((0, 0)), "empty ndarray of shape \\(0, 0\\)"),
        (np.zeros(5), "1-D ndarray of shape \\(5,\\)"),
        ([[1, 2], [3]], "not one rectangular array"),
        (np.full((48, 48), 70000, np.int64), "int64 pixels span 70000..70000, outside 16-bit"),
        (np.full((48, 48), -3, np.int32), "int32 pixels span -3..-3"),
    ],
)
def test_predict_refuses_what_is_not_a_frame_in_one_line(frame: Any, named: str) -> None:
    with pytest.raises(FrameError, match=named) as info:
        _untrained_estimator().predict(frame)
    assert "\n" not in str(info.value)


def test_predict_reads_lists_other_integer_types_and_paths_as_the_uint8_frame(
    sim_robot: Any, tmp_path: Path
) -> None:
    """A list (int64) or an int32 array of 8-bit levels is that frame, not a black one
    scaled by the int64 maximum; a path is read from disk."""
    est = _untrained_estimator()
    frame = sim_robot.frames([2.0], seed=4, size=48)[0]
    cv2.imwrite(str(tmp_path / "f.png"), frame)
    want = est.predict(frame)
    for other in (frame.tolist(), frame.astype(np.int32), str(tmp_path / "f.png")):
        got = est.predict(other)
        assert got.depth_um == pytest.approx(want.depth_um, abs=1e-5)
        assert (got.status, got.found) == (want.status, want.found)
    wide = est.predict(frame.astype(np.int64) * 257)  # 16-bit levels of the same frame
    assert wide.depth_um == pytest.approx(want.depth_um, abs=1e-4)
    with pytest.raises(FrameError, match="no such file"):
        est.predict(tmp_path / "missing.png")
    with pytest.raises(InputError, match="predict\\(\\)"):
        est.predict_batch(str(tmp_path / "f.png"))


def test_a_robot_filling_the_frame_is_cut_by_edge_and_status_agrees_with_found(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A cross twice the default size cropped to 48 px around its centre fills the frame.
    At -4.9 um the raw check sees nothing against the frame's border (the robot is the
    border), and the network image shows no robot either: ``no_robot``, not found. At
    +4.9 um the network image shows it reaching past the frame; a raw check that saw
    nothing there (as on a held-out frame) used to give ``no_robot`` with found 1."""
    from microdepth.models import create_model
    from microdepth.simulate import create_robot, render_scan

    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=64)
    meta = {"preprocess": {"enabled": True, "roi_size": 256, "image_size": 64}}
    est = DepthEstimator(model, meta, device="cpu")
    scan = render_scan(create_robot("cross4", scale=2.0), [-4.9, 4.9], seed=1, size=256).images
    near, far = (image[104:152, 104:152] for image in scan)
    empty_looking = est.predict(near)
    assert est.assess(near)[0] == "no_robot"
    assert (empty_looking.status, empty_looking.found) == ("no_robot", False)
    assert est.predict(far).found  # the network image shows it, reaching the border
    monkeypatch.setattr(est, "assess", lambda frame, source="frame": ("no_robot", "nothing"))
    filled = est.predict(far)
    assert (filled.status, filled.found) == ("cut_by_edge", True), filled.detail
    assert filled.box == (0, 0, 48, 48) and "fills it" in filled.detail


def test_the_stream_predicts_in_batches_in_order_and_reads_no_frame_ahead(
    sim_run: Path, sim_robot: Any
) -> None:
    """`DepthEstimator.stream` gives `predict_batch`'s predictions in input order, a bad
    frame in its place without a prediction; with ``batch_size=1`` each result comes
    before the next frame is read (what a control loop needs)."""
    est = DepthEstimator.from_checkpoint(sim_run, device="cpu")
    frames = list(sim_robot.frames(np.linspace(1.5, 4.5, 5), seed=3))
    bad = np.zeros((4,), np.uint8)  # 1-D: not a frame
    read: list[int] = []

    def source() -> Any:
        for k, frame in enumerate([*frames[:2], bad, *frames[2:]]):
            read.append(k)
            yield frame

    seen = []
    for out in est.stream(source(), batch_size=1):
        seen.append((out.index, len(read)))
    assert seen == [(k, k + 1) for k in range(6)]
    outs = list(est.stream([*frames[:2], bad, *frames[2:]], batch_size=2))
    assert [o.index for o in outs] == list(range(6))
    assert outs[2].prediction is None and "1-D" in outs[2].problem
    want = est.predict_batch(frames)
    got = [o.prediction for o in outs if o.prediction is not None]
    np.testing.assert_allclose([p.depth_um for p in got], want.depth_um, rtol=1e-5, atol=1e-5)
    assert [p.status for p in got] == want.status
    # with a filter: each frame updates it at its time, the bad one only predicting
    kalman = DepthKalman(1.0, measurement_sigma_um=est.fallback_sigma_um)
    items = [StreamFrame(f, time_s=0.1 * k) for k, f in enumerate([*frames[:2], bad])]
    filtered = list(est.stream(items, kalman=kalman))
    ref_d, ref_s = filter_series(
        [p.depth_um if p.ok else np.nan for p in [*got[:2]]] + [np.nan],
        [p.sigma_um for p in got[:2]] + [np.nan],
        [0.0, 0.1, 0.2],
        process_noise=1.0,
        measurement_sigma_um=est.fallback_sigma_um,
    )
    np.testing.assert_allclose([o.filtered_depth_um for o in filtered], ref_d, rtol=1e-6)
    np.testing.assert_allclose([o.filtered_sigma_um for o in filtered], ref_s, rtol=1e-6)
    assert filtered[1].prediction is not None and filtered[1].prediction.time_s == 0.1
