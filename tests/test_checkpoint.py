"""Tests for microdepth._checkpoint's metadata record: typed, checked when read, older
records completed in one place."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.torch import save_file

from microdepth import _checkpoint as ckpt
from microdepth.calibration import Uncertainty
from microdepth.data import Preprocessing
from microdepth.models import create_model
from microdepth.predict import DepthEstimator


def _write(path: Path, **fields: Any) -> Path:
    model = create_model("cnn", image_size=32)
    meta = ckpt.CheckpointMeta(
        model=ckpt.ModelSpec.of(model),
        preprocessing=Preprocessing(enabled=True, roi_size=64, image_size=32),
        uncertainty=Uncertainty("residual", 1.0, 0.8, 12, "val"),
        **fields,
    )
    return ckpt.write_checkpoint(path, ckpt.model_tensors(model), meta)


def _edit_metadata(path: Path, edit: Callable[[dict[str, Any]], None]) -> None:
    """Rewrite the checkpoint's JSON metadata as a hand edit (or a bad writer) would."""
    with safe_open(str(path), framework="pt") as fh:
        record = json.loads(fh.metadata()["microdepth"])
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    edit(record)
    save_file(tensors, str(path), metadata={"microdepth": json.dumps(record)})


def test_a_negative_residual_is_refused_when_read(tmp_path: Path) -> None:
    # it used to give every prediction sigma_um -1.0 with status ok
    path = _write(tmp_path / "model.safetensors", depth_range_um=(0.0, 10.0))
    _edit_metadata(path, lambda r: r["uncertainty"].update(residual_um=-1))
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.read_checkpoint(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message and "'uncertainty.residual_um'" in message
    assert "a finite number >= 0" in message and "got -1" in message
    with pytest.raises(ckpt.CheckpointError, match=r"uncertainty\.residual_um"):
        DepthEstimator.from_checkpoint(path, device="cpu")


def test_a_negative_roi_size_is_refused_when_read(
    tmp_path: Path, run_cli: Callable[[str, list[str]], int], capsys: pytest.CaptureFixture[str]
) -> None:
    # it used to fail with a traceback when the first frame was prepared
    path = _write(tmp_path / "run" / "model.safetensors")
    _edit_metadata(path, lambda r: r["preprocess"].update(roi_size=-5))
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.load_model(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message and "'preprocess.roi_size'" in message
    assert "an integer >= 8 (pixels)" in message and "got -5" in message
    frame = tmp_path / "f.png"
    frame.write_bytes(b"")  # never read: the checkpoint is refused first
    assert run_cli("_predict", ["predict", "--checkpoint", str(path.parent), str(frame)]) == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "preprocess.roi_size" in out[0]


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda r: r["uncertainty"].update(kind="gauss"), "uncertainty.kind"),
        (lambda r: r["uncertainty"].update(scale=0), "uncertainty.scale"),
        (lambda r: r.update(depth_range_um=[5.0, 1.0]), "depth_range_um"),
        (lambda r: r.update(robot_span_px=-3), "robot_span_px"),
        (lambda r: r["model"].update(ensemble=0), "model.ensemble"),
        (lambda r: r["preprocess"].update(image_size="big"), "preprocess.image_size"),
    ],
)
def test_every_field_is_checked_when_read(
    tmp_path: Path, edit: Callable[[dict[str, Any]], None], field: str
) -> None:
    path = _write(tmp_path / "model.safetensors")
    _edit_metadata(path, edit)
    with pytest.raises(ckpt.CheckpointError, match=f"metadata field '{field}' must be"):
        ckpt.read_checkpoint(path)


def test_the_record_reads_back_as_written(tmp_path: Path) -> None:
    metrics = ckpt.RunMetrics(3, 0.49, "val_mse", ({"epoch": 1.0, "val_mse": 0.49},))
    path = _write(
        tmp_path / "model.safetensors",
        depth_range_um=(-4.5, 5.0),
        robot_span_px=61.5,
        data="/data/robot1",
        metrics=metrics,
        epoch=3,
        versions={"torch": "2"},
    )
    _, meta = ckpt.read_checkpoint(path)
    assert meta.preprocessing == Preprocessing(True, 64, 32)
    assert meta.uncertainty == Uncertainty("residual", 1.0, 0.8, 12, "val")
    assert meta.depth_range_um == (-4.5, 5.0) and meta.robot_span_px == 61.5
    assert meta.metrics == metrics and meta.epoch == 3 and meta.resume is None
    assert ckpt.CheckpointMeta.from_json(meta.to_json()).to_json() == meta.to_json()


def test_older_records_are_completed_when_read(tmp_path: Path) -> None:
    """A checkpoint of the first versions: no preprocessing nor uncertainty record."""
    path = _write(tmp_path / "model.safetensors")

    def strip(record: dict[str, Any]) -> None:
        del record["preprocess"], record["uncertainty"]
        record["metrics"] = {"best_epoch": 2, "best_val_mse": 0.36}

    _edit_metadata(path, strip)
    _, meta = ckpt.read_checkpoint(path)
    # the defaults of those versions: the whole chain, a 256 px ROI, the model's input size
    assert meta.preprocessing == Preprocessing(True, 256, 32)
    # a point model's sigma: the square root of its best validation MSE
    assert meta.uncertainty.kind == "residual" and meta.uncertainty.n == 0
    assert meta.uncertainty.residual_um == pytest.approx(0.6)
    est = DepthEstimator.from_checkpoint(path, device="cpu", check_frames=False)
    frame = np.random.default_rng(0).integers(0, 255, (40, 40), dtype=np.uint8)
    assert est.predict(frame).sigma_um == pytest.approx(0.6)
    assert math.isclose(est.fallback_sigma_um or 0.0, 0.6)


def test_metadata_is_strict_json(tmp_path: Path) -> None:
    """A number that is not finite (a diverged epoch's loss, say) is written as null."""
    history = ({"epoch": 1.0, "train_mse": math.inf, "val_mse": math.nan},)
    path = _write(tmp_path / "model.safetensors", metrics=ckpt.RunMetrics(1, None, history=history))
    with safe_open(str(path), framework="pt") as fh:
        text = fh.metadata()["microdepth"]

    def refuse(token: str) -> float:
        raise ValueError(f"{token} is not JSON")

    record = json.loads(text, parse_constant=refuse)
    assert record["metrics"]["history"] == [{"epoch": 1.0, "train_mse": None, "val_mse": None}]
