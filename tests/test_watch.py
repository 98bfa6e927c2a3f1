"""Tests for microdepth.live and ``microdepth watch``: TIFF stack, a folder being written."""

from __future__ import annotations

import csv
import io
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import pytest
import tifffile

from microdepth import DepthEstimator
from microdepth._errors import ConfigError, InputError
from microdepth._predictions import REFERENCE_COLUMNS
from microdepth.live import CSV_COLUMNS, LiveRow, format_row, open_live_source, watch
from microdepth.live.sources import Frame, FrameSource
from microdepth.predict import StreamFrame
from microdepth.reference import ZStackReference
from microdepth.simulate import create_robot, render_scan
from microdepth.tracking import DepthKalman, filter_series

if TYPE_CHECKING:  # the type of the `small_model` fixture
    from conftest import SmallModel

RunCli = Callable[[str, list[str]], int]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, small_model: SmallModel) -> Path:
    """A folder with ``run`` (the session's small model) and six frames in ``frames``."""
    root = tmp_path_factory.mktemp("watch")
    (root / "run").symlink_to(small_model.run, target_is_directory=True)
    robot = create_robot("dumbbell", scale=small_model.robot_scale)
    scan = render_scan(robot, [2.0, 2.8, 3.5, 4.1, 5.0, 5.6], seed=9, size=small_model.size)
    (root / "frames").mkdir()
    for k, image in enumerate(scan.images):
        cv2.imwrite(str(root / "frames" / f"frame_{k:04d}.png"), image)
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
    assert [r.status for r in rows] == ["ok"] * 3 + ["no_robot"] + ["ok"] * 3
    # per frame: exactly the estimator's depth
    expected = est.predict_batch(frames)
    got = np.array([r.depth_um for r in rows if r.status == "ok"])
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    # and the filter over them, the blank page only predicting
    depth = np.array([r.depth_um if r.status == "ok" else math.nan for r in rows])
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
    assert table[3]["status"] == "no_robot"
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
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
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


def test_watch_command_options(run_dir: Path, tmp_path: Path, run_cli: RunCli) -> None:
    tifffile.imwrite(tmp_path / "rec.tif", np.stack(frames_of(run_dir)[:2]))
    an_hour_ago = time.time() - 3600.0  # a finished recording: followed no longer
    os.utime(tmp_path / "rec.tif", (an_hour_ago, an_hour_ago))
    base = ["watch", str(tmp_path / "rec.tif"), "--checkpoint", str(run_dir / "run")]
    assert run_cli("_watch", [*base, "--no-track", "--csv", str(tmp_path / "o.csv")]) == 0
    assert all(r["filtered_depth_um"] == "" for r in read_rows(tmp_path / "o.csv"))
    (tmp_path / "one.png").write_bytes(png(frames_of(run_dir)[0]))
    one = ["watch", str(tmp_path / "one.png"), "--checkpoint", str(run_dir / "run")]
    assert run_cli("_watch", [*one, "--idle-timeout", "3"]) == 2  # one image: nothing to wait for
    with pytest.raises(ConfigError, match="--new-only"):
        open_live_source(tmp_path / "rec.tif", new_only=True)
    assert open_live_source(tmp_path / "rec.tif", fps=20.0).interval_s == 0.05  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match="--give-up"):
        open_live_source(tmp_path / "rec.tif", give_up_s=5.0)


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


# --------------------------------------------------------------------------- regressions


def png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def test_a_file_that_never_decodes_gets_a_bad_frame_row_and_exit_status_1(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    """It used to be skipped with no row, no message and exit status 0."""
    folder = tmp_path / "camera"
    folder.mkdir()
    frames = frames_of(run_dir)
    (folder / "a_good.png").write_bytes(png(frames[0]))
    (folder / "b_corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a PNG")
    (folder / "c_good.png").write_bytes(png(frames[1]))
    out = tmp_path / "live.csv"
    argv = ["watch", str(folder), "--checkpoint", str(run_dir / "run"), "--csv", str(out)]
    argv += ["--idle-timeout", "0.5", "--give-up", "0.3", "--device", "cpu", "--quiet"]
    assert run_cli("_watch", argv) == 1
    table = read_rows(out)
    status = {r["name"]: r["status"] for r in table}  # the bad one comes once given up
    assert status == {"a_good.png": "ok", "b_corrupt.png": "bad_frame", "c_good.png": "ok"}
    assert len(table) == 3
    assert "1 unreadable file(s)" in capsys.readouterr().err


class StartOnReady(io.StringIO):
    """A log that starts a thread once `watch` says it is ready (the model warm)."""

    def __init__(self, thread: threading.Thread) -> None:
        super().__init__()
        self.thread = thread

    def write(self, text: str) -> int:
        if "ready" in text and not self.thread.is_alive():
            self.thread.start()
        return super().write(text)


def test_a_writer_that_pauses_longer_than_the_give_up_time(run_dir: Path, tmp_path: Path) -> None:
    """Half a PNG, a 3 s pause, the rest: at --give-up 2 a bad frame, then (the file
    changed again: it used to stay bad for ever) its good one; at 5 the good one alone."""
    frames = frames_of(run_dir)
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    for give_up, expected in ((2.0, ["bad_frame", "ok"]), (5.0, ["ok"])):
        folder = tmp_path / f"give_up_{give_up:g}"
        folder.mkdir()
        data = png(frames[2])

        def slow_writer(target: Path = folder / "slow.png", data: bytes = data) -> None:
            with open(target, "wb") as fh:
                fh.write(data[: len(data) // 2])
                fh.flush()
                time.sleep(3.0)
                fh.write(data[len(data) // 2 :])

        writer = threading.Thread(target=slow_writer)
        source = open_live_source(folder, idle_timeout_s=6.0, give_up_s=give_up)
        rows: list[LiveRow] = []
        watch(source, est, on_row=rows.append, log=StartOnReady(writer))  # after the warm-up
        writer.join()
        assert [(r.name, r.status) for r in rows] == [("slow.png", e) for e in expected]
        if expected[0] == "bad_frame":
            assert "after its last change" in rows[0].detail
        assert rows[-1].depth_um == pytest.approx(est.predict(frames[2]), abs=1e-5)


def test_an_empty_file_ends_as_a_bad_frame_and_the_idle_timeout_fires(
    run_dir: Path, tmp_path: Path
) -> None:
    """A 0-byte file used to stay pending for ever: the watch never ended."""
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "frame.png").write_bytes(png(frames_of(run_dir)[0]))
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    rows: list[LiveRow] = []
    start = time.monotonic()
    summary = watch(open_live_source(tmp_path, idle_timeout_s=1.0, give_up_s=0.5), est,
                    on_row=rows.append)  # fmt: skip
    assert time.monotonic() - start < 10.0
    by_name = {r.name: r for r in rows}
    assert set(by_name) == {"empty.png", "frame.png"} and summary.n_bad_files == 1
    assert by_name["empty.png"].status == "bad_frame" and "empty" in by_name["empty.png"].detail
    # with an idle timeout shorter than the give-up time the pending file still gets its row
    (tmp_path / "later").mkdir()
    (tmp_path / "later" / "empty.png").write_bytes(b"")
    rows = []
    watch(open_live_source(tmp_path / "later", idle_timeout_s=0.3, give_up_s=30.0), est,
          on_row=rows.append)  # fmt: skip
    assert [(r.name, r.status) for r in rows] == [("empty.png", "bad_frame")]
    assert "when the watch ended" in rows[0].detail


class CountingEstimator:
    """An estimator that records what it was asked, in order, for the ready line's test."""

    def __init__(self, inner: DepthEstimator, events: list[str]) -> None:
        self.inner, self.events = inner, events
        self.meta, self.roi_size, self.preprocess = inner.meta, 64, False
        self.image_size = inner.image_size
        self.reference, self.depth_range_um = None, inner.depth_range_um

    def stream(self, frames: Iterable[StreamFrame], **options: Any) -> Iterator[Any]:
        def counted() -> Iterator[StreamFrame]:
            for item in frames:
                self.events.append(f"predict {item.image.shape}")
                yield item

        return self.inner.stream(counted(), **options)


def test_watch_says_when_it_is_ready_after_warming_up(run_dir: Path, tmp_path: Path) -> None:
    """Nothing was printed until the first frame, 10-17 s after the launch."""
    tifffile.imwrite(tmp_path / "rec.tif", np.stack(frames_of(run_dir)[:2]))
    events: list[str] = []
    est = CountingEstimator(DepthEstimator.from_checkpoint(run_dir / "run", device="cpu"), events)

    class Log(io.StringIO):
        def write(self, text: str) -> int:
            if text.strip():
                events.append(f"log {text.strip()}")
            return super().write(text)

    watch(tmp_path / "rec.tif", est, log=Log(), label="rec.tif")
    size = run_dir and frames_of(run_dir)[0].shape
    assert events[0].startswith("predict (")  # the dummy frame, before the line
    assert events[1] == "log watching rec.tif (model physics-cnn, ready)"
    assert events[2:] == [f"predict {size}"] * 2


def test_a_video_with_no_decodable_frame_exits_2_naming_it(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    """It printed "0 frame(s)" and exited 0."""
    path = tmp_path / "empty.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48), False)
    writer.release()
    argv = ["watch", str(path), "--checkpoint", str(run_dir / "run"), "--device", "cpu"]
    assert run_cli("_watch", argv) == 2
    (line,) = [x for x in capsys.readouterr().out.splitlines() if "error" in x]
    assert "empty.avi: OpenCV opens this video but decodes no frame" in line


def test_planar_rgb_tiff_is_read_as_colour_and_every_bad_frame_counts(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    """A (3, H, W) page gave only bad_frame rows, counted as 0 unreadable, exit status 0."""
    frame = frames_of(run_dir)[3]
    planar = np.stack([frame, frame, frame])  # gray in R, G and B, channels first
    tifffile.imwrite(tmp_path / "rgb.tif", planar, photometric="rgb", planarconfig="separate")
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    rows: list[LiveRow] = []
    summary = watch(tmp_path / "rgb.tif", est, on_row=rows.append)
    assert [r.status for r in rows] == ["ok"] and summary.n_bad_frames == 0
    # 0.299 + 0.587 + 0.114 = 1: the gray frame again, to float32 rounding
    assert rows[0].depth_um == pytest.approx(est.predict(frame), abs=1e-4)
    # a frame that is read but cannot be used (1 x 1 pixel) counts as bad too
    folder = tmp_path / "camera"
    folder.mkdir()
    (folder / "a.png").write_bytes(png(frame))
    (folder / "b_tiny.png").write_bytes(png(np.full((1, 1), 90, np.uint8)))
    argv = ["watch", str(folder), "--checkpoint", str(run_dir / "run"), "--quiet"]
    argv += ["--idle-timeout", "0.3", "--device", "cpu"]
    assert run_cli("_watch", argv) == 1
    assert "bad_frame 1, ok 1; 1 bad frame(s), 0 unreadable file(s)" in capsys.readouterr().err


def test_watch_notes_files_it_does_not_read_once(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: RunCli
) -> None:
    """A .pgm frame was skipped without a word; now it is read, and a .txt is noted once."""
    frame = frames_of(run_dir)[1]
    cv2.imwrite(str(tmp_path / "f1.pgm"), frame)
    (tmp_path / "notes.txt").write_text("not a frame")
    out = tmp_path / "rows.csv"
    argv = ["watch", str(tmp_path), "--checkpoint", str(run_dir / "run"), "--quiet"]
    argv += ["--idle-timeout", "0.5", "--device", "cpu", "--csv", str(out)]
    assert run_cli("_watch", argv) == 0  # rows.csv: written into the folder, noted once too
    assert [r["name"] for r in read_rows(out)] == ["f1.pgm"]
    err = capsys.readouterr().err.splitlines()
    assert len([x for x in err if "notes.txt: not read" in x]) == 1
    assert len([x for x in err if "rows.csv: not read" in x]) == 1


class BackwardClock(FrameSource):
    """Three frames whose own times go negative and back (a camera clock reset)."""

    def __init__(self, image: np.ndarray) -> None:
        self.image = image

    def __iter__(self) -> Iterator[Frame]:
        for k, t in enumerate([5.0, -100.0, 5.5]):
            yield Frame(k, t, self.image, f"f{k}")


def test_watch_times_never_go_negative_or_back(run_dir: Path) -> None:
    """A frame time before the earlier frames' was written as a negative time_s."""
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu")
    rows: list[LiveRow] = []
    watch(BackwardClock(frames_of(run_dir)[2]), est, on_row=rows.append)
    assert [r.time_s for r in rows] == [5.0, 5.0, 5.5]
    # the filter saw dt = 0, then 0.5 s: its sigma after frame 2 as for those times
    sigma = np.array([r.sigma_um for r in rows])
    sigma = np.where(np.isfinite(sigma), sigma, fallback_sigma(est))
    times = np.array([5.0, 5.0, 5.5])
    ref_d, ref_s = filter_series(np.array([r.depth_um for r in rows]), sigma, times)
    np.testing.assert_allclose([r.filtered_depth_um for r in rows], ref_d, rtol=1e-9)
    np.testing.assert_allclose([r.filtered_sigma_um for r in rows], ref_s, rtol=1e-9)


def test_watch_with_a_reference_adds_the_refined_columns(
    run_dir: Path, tmp_path: Path, small_model: SmallModel, run_cli: RunCli
) -> None:
    """The rows carry the estimator's refined depths, near the true depths of the frames."""
    z = np.round(np.arange(-3.0, 4.0 + 1e-9, 0.2), 6)  # through focus, past the frames
    robot = create_robot("dumbbell", scale=small_model.robot_scale)
    stack = render_scan(robot, z, seed=3, size=small_model.size).images
    ref = ZStackReference.from_arrays(stack, z)
    truth = np.array([1.2, 1.7, 2.2, 2.7, 3.2])  # five pages: four would read as planar RGBA
    frames = list(render_scan(robot, truth, seed=9, size=small_model.size).images)
    tifffile.imwrite(tmp_path / "rec.tif", np.stack(frames))
    an_hour_ago = time.time() - 3600.0  # a finished recording: followed no longer
    os.utime(tmp_path / "rec.tif", (an_hour_ago, an_hour_ago))
    est = DepthEstimator.from_checkpoint(run_dir / "run", device="cpu", reference=ref)
    rows: list[LiveRow] = []
    out = tmp_path / "live.csv"
    watch(tmp_path / "rec.tif", est, csv_path=out, on_row=rows.append)
    expected = est.predict_detailed(frames)
    assert [r.depth_um for r in rows] == pytest.approx([p.depth_um for p in expected], abs=1e-6)
    assert [r.refined for r in rows] == [p.refined for p in expected]
    got = np.array([r.refined_depth_um for r in rows])
    np.testing.assert_allclose(got, [p.refined_depth_um for p in expected], atol=1e-6)
    refined = np.array([bool(r.refined) for r in rows])
    assert refined.sum() >= 2 and np.all(np.abs(got - truth)[refined] < 0.1), (got, refined)
    table = read_rows(out)
    assert tuple(table[0]) == CSV_COLUMNS + REFERENCE_COLUMNS
    assert [r["refined"] for r in table] == [str(int(f)) for f in refined]
    # the command: --reference REF; a reference that is not there is one line, exit 2
    ref.save(tmp_path / "ref.safetensors")
    base = ["watch", str(tmp_path / "rec.tif"), "--checkpoint", str(run_dir / "run")]
    cli_csv = tmp_path / "cli.csv"
    args = [*base, "--reference", str(tmp_path / "ref.safetensors"), "--csv", str(cli_csv)]
    assert run_cli("_watch", args) == 0
    assert [r["refined"] for r in read_rows(cli_csv)] == [str(int(f)) for f in refined]
    assert run_cli("_watch", [*base, "--reference", str(tmp_path / "none.safetensors")]) == 2
