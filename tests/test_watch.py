"""Tests for microdepth.live and ``microdepth watch``: TIFF stack, a folder being written."""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from microdepth import DepthEstimator
from microdepth._errors import ConfigError, InputError
from microdepth.live import CSV_COLUMNS, LiveRow, format_row, open_live_source, watch
from microdepth.tracking import DepthKalman, filter_series
from microdepth.train import TrainConfig, train


@pytest.fixture(scope="module")
def run_dir(
    tmp_path_factory: pytest.TempPathFactory,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> Path:
    root = tmp_path_factory.mktemp("watch")
    make_blur_dataset(root / "data", n=40, size=48, seed=2)
    # The plain CNN trains fastest; the estimator still locates the robot in
    # every frame, and preprocessing runs the whole chain (denoise, crop, resize).
    cfg = tiny_config(root / "data", root / "run", model="cnn", epochs=1)
    cfg.preprocess, cfg.roi_size = True, 40
    train(cfg)
    make_blur_dataset(root / "frames", n=6, size=48, seed=9)
    return root


def frames_of(run_dir: Path) -> list[np.ndarray]:
    paths = sorted((run_dir / "frames").glob("*.png"))
    return [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in paths]


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def fallback_sigma(est: DepthEstimator) -> float:
    assert est.meta.metrics is not None and est.meta.metrics.best_val_mse is not None
    return math.sqrt(est.meta.metrics.best_val_mse)


def test_watch_a_tiff_stack(run_dir: Path, tmp_path: Path) -> None:
    frames = frames_of(run_dir)
    stack = np.stack([*frames[:3], np.full_like(frames[0], 90), *frames[3:]])  # page 3 is blank
    tifffile.imwrite(tmp_path / "rec.tif", stack, imagej=True, metadata={"finterval": 0.1})
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    rows: list[LiveRow] = []
    out = tmp_path / "live.csv"
    summary = watch(tmp_path / "rec.tif", est, csv_path=out, on_row=rows.append)
    assert summary.n_frames == 7 and summary.n_ok == 6 and not summary.interrupted
    assert [r.status for r in rows] == ["ok"] * 3 + ["bad_frame"] + ["ok"] * 3
    assert "constant" in rows[3].detail and math.isnan(rows[3].depth_um)
    # per frame: exactly the estimator's depth
    expected = est.predict_batch(frames)
    got = np.array([r.depth_um for r in rows if r.status == "ok"])
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    # and the filter over them, the blank page only predicting
    depth = np.array([r.depth_um for r in rows])
    sigma = np.array([r.sigma_um for r in rows])
    sigma = np.where(np.isfinite(sigma), sigma, fallback_sigma(est))
    times = np.array([r.time_s for r in rows])
    np.testing.assert_allclose(times, 0.1 * np.arange(7))
    ref_d, ref_s = filter_series(depth, sigma, times, process_noise=10.0)
    np.testing.assert_allclose([r.filtered_depth_um for r in rows], ref_d, rtol=1e-9)
    np.testing.assert_allclose([r.filtered_sigma_um for r in rows], ref_s, rtol=1e-9)
    assert rows[3].filtered_sigma_um > rows[2].filtered_sigma_um  # no measurement: less sure
    # the CSV holds the same rows
    table = read_rows(out)
    assert tuple(table[0]) == CSV_COLUMNS
    assert [r["name"] for r in table] == [f"rec.tif[{k}]" for k in range(7)]
    assert table[3]["depth_um"] == "" and table[3]["status"] == "bad_frame"
    assert float(table[5]["filtered_depth_um"]) == pytest.approx(ref_d[5], abs=1e-5)
    assert all(float(r["latency_ms"]) > 0 for r in table)
    # a second watch appends below the first, with one header
    watch(tmp_path / "rec.tif", est, csv_path=out, track=False, max_frames=2)
    table = read_rows(out)
    assert len(table) == 9 and table[7]["filtered_depth_um"] == ""


def test_watch_keeps_rows_when_interrupted_or_crashing(run_dir: Path, tmp_path: Path) -> None:
    tifffile.imwrite(tmp_path / "rec.tif", np.stack(frames_of(run_dir)))
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")

    def stop_after(n: int, exc: BaseException) -> object:
        seen = []

        def on_row(row: LiveRow) -> None:
            seen.append(row)
            if len(seen) == n:
                raise exc

        return on_row

    summary = watch(
        tmp_path / "rec.tif",
        est,
        csv_path=tmp_path / "a.csv",
        on_row=stop_after(2, KeyboardInterrupt()),  # type: ignore[arg-type]
    )
    assert summary.interrupted and summary.n_frames == 2
    assert len(read_rows(tmp_path / "a.csv")) == 2
    with pytest.raises(RuntimeError, match="boom"):
        watch(
            tmp_path / "rec.tif",
            est,
            csv_path=tmp_path / "b.csv",
            on_row=stop_after(3, RuntimeError("boom")),  # type: ignore[arg-type]
        )
    assert [r["frame"] for r in read_rows(tmp_path / "b.csv")] == ["0", "1", "2"]
    (tmp_path / "other.csv").write_text("file,depth_um\nx,1\n")
    with pytest.raises(InputError, match="other columns"):
        watch(tmp_path / "rec.tif", est, csv_path=tmp_path / "other.csv")


def test_watch_command_on_a_folder_being_written(
    run_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[[str, list[str]], int],
) -> None:
    folder = tmp_path / "camera"
    folder.mkdir()
    frames = frames_of(run_dir)

    def camera() -> None:
        for k, frame in enumerate(frames[:4]):
            time.sleep(0.1)
            ok, buf = cv2.imencode(".png", frame)
            assert ok
            tmp = folder / f"frame_{k}.png.part"
            tmp.write_bytes(buf.tobytes())
            tmp.rename(folder / f"frame_{k}.png")

    writer = threading.Thread(target=camera)
    writer.start()
    out = tmp_path / "live.csv"
    argv = ["watch", str(folder), "--checkpoint", str(run_dir / "run"), "--csv", str(out)]
    argv += ["--idle-timeout", "1.0", "--device", "cpu", "--process-noise", "3"]
    assert run_cli("_watch", argv) == 0
    writer.join()
    table = read_rows(out)
    assert [r["name"] for r in table] == [f"frame_{k}.png" for k in range(4)]
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    np.testing.assert_allclose(
        [float(r["depth_um"]) for r in table], est.predict_batch(frames[:4]), atol=1e-5
    )
    assert all(r["status"] == "ok" and r["filtered_sigma_um"] for r in table)
    assert float(table[-1]["filtered_sigma_um"]) < fallback_sigma(est)
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 4 and "filtered" in printed[0] and "frame_0.png" in printed[0]


def test_watch_command_options(
    run_dir: Path, tmp_path: Path, run_cli: Callable[[str, list[str]], int]
) -> None:
    tifffile.imwrite(tmp_path / "rec.tif", np.stack(frames_of(run_dir)[:2]))
    base = ["watch", str(tmp_path / "rec.tif"), "--checkpoint", str(run_dir / "run")]
    assert run_cli("_watch", [*base, "--no-track", "--csv", str(tmp_path / "o.csv")]) == 0
    assert all(r["filtered_depth_um"] == "" for r in read_rows(tmp_path / "o.csv"))
    assert run_cli("_watch", [*base, "--idle-timeout", "3"]) == 2  # not a folder
    with pytest.raises(ConfigError, match="--new-only"):
        open_live_source(tmp_path / "rec.tif", new_only=True)
    assert open_live_source(tmp_path / "rec.tif", fps=20.0).interval_s == 0.05  # type: ignore[attr-defined]


def test_format_row_and_kalman_fallback_sigma(run_dir: Path, tmp_path: Path) -> None:
    row = LiveRow(3, 0.25, "f.png", 2.5, 0.4, "ok", 2.45, 0.2, 12.5)
    line = format_row(row)
    assert "+2.500 +- 0.400 um" in line and "filtered   +2.450 +- 0.200 um" in line
    refused = format_row(LiveRow(4, 0.3, "g.png", math.nan, math.nan, "bad_frame", 2.5, 0.3, 1.0))
    assert "bad_frame" in refused and "nan" not in refused
    # a filter without a measurement sigma gets the checkpoint's validation RMSE
    tifffile.imwrite(tmp_path / "rec.tif", np.stack(frames_of(run_dir)[:1]))
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    kf = DepthKalman(process_noise=1.0)
    rows: list[LiveRow] = []
    watch(tmp_path / "rec.tif", est, kalman=kf, on_row=rows.append)
    if math.isnan(rows[0].sigma_um):
        assert rows[0].filtered_sigma_um == pytest.approx(fallback_sigma(est))
    assert kf.measurement_sigma_um == pytest.approx(fallback_sigma(est))
