"""Tests for microdepth.predict: estimator parity with training, CSV, bad files, ONNX."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
import torch

from microdepth import DepthEstimator
from microdepth._errors import FrameError, InputError
from microdepth.data import FrameDataset
from microdepth.io import read_dataset
from microdepth.train import train
from test_models import run_cli
from test_train import make_blur_dataset, tiny_config


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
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


def test_predict_cli_keeps_good_rows(run_dir: Path, tmp_path: Path) -> None:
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


@pytest.mark.parametrize("name", ["physics-cnn", "physics-resnet18", "cnn"])
def test_onnx_matches_torch(name: str, tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    from microdepth.models import create_model
    from microdepth.physics import locate_robots
    from microdepth.predict import export_onnx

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
