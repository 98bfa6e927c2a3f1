"""Tests for microdepth.live.sources: TIFF stacks, video, a folder being written, Micro-Manager."""

from __future__ import annotations

import os
import threading
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from microdepth._errors import ConfigError, FrameError, InputError
from microdepth.io import list_frames
from microdepth.live._mmcore import optional_import
from microdepth.live.sources import (
    FolderSource,
    MicroManagerSource,
    MMCoreSource,
    SingleImageSource,
    TiffStackSource,
    VideoSource,
    open_source,
)


def gradient_frames(
    n: int, shape: tuple[int, int] = (24, 32), dtype: type = np.uint8
) -> np.ndarray:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 50, shape)
    return np.stack([(base + 20 * k).astype(dtype) for k in range(n)])


def png_bytes(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


# --------------------------------------------------------------------------- TIFF stack


def test_tiff_stack_pages_times_and_names(tmp_path: Path) -> None:
    stack = gradient_frames(5, dtype=np.uint16)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "TYX", "finterval": 0.05})
    with open_source(path) as source:
        assert isinstance(source, TiffStackSource)
        frames = list(source)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [f.time_s for f in frames] == pytest.approx([0.0, 0.05, 0.1, 0.15, 0.2])
    assert frames[3].name == "stack.tif[3]"
    assert frames[3].image.dtype == np.uint16
    np.testing.assert_array_equal(frames[3].image, stack[3])
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, stack[:3], photometric="minisblack")
    assert [f.time_s for f in TiffStackSource(plain)] == [0.0, 1.0, 2.0]
    assert [f.time_s for f in TiffStackSource(plain, interval_s=0.25)] == [0.0, 0.25, 0.5]


def test_tiff_stack_bad_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such TIFF"):
        TiffStackSource(tmp_path / "missing.tif")
    (tmp_path / "bad.tif").write_bytes(b"II*\x00 not a tiff")
    with pytest.raises(InputError, match=r"unreadable TIFF|holds no image"):
        TiffStackSource(tmp_path / "bad.tif")


# --------------------------------------------------------------------------- video


def write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    h, w = frames.shape[1:]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), False)
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()


def test_video_frames_in_gray_with_container_times(tmp_path: Path) -> None:
    frames = np.stack([np.full((48, 64), 30 * k + 10, np.uint8) for k in range(6)])
    path = tmp_path / "clip.avi"
    write_video(path, frames, fps=20.0)
    with open_source(path) as source:
        assert isinstance(source, VideoSource)
        got = list(source)
    assert len(got) == 6
    assert [f.time_s for f in got] == pytest.approx([0.0, 0.05, 0.1, 0.15, 0.2, 0.25])
    assert got[0].image.shape == (48, 64) and got[0].image.dtype == np.uint8
    # MJPEG is lossy; flat frames come back within a grey level or two
    assert [round(float(f.image.mean())) for f in got] == pytest.approx(
        [10, 40, 70, 100, 130, 160], abs=2
    )
    assert got[4].name == "clip.avi#4"
    assert [f.time_s for f in VideoSource(path, fps=4.0)][:3] == [0.0, 0.25, 0.5]


def test_video_that_cannot_be_opened(tmp_path: Path) -> None:
    (tmp_path / "junk.avi").write_bytes(b"RIFF\x00\x00 this is no video")
    with pytest.raises(InputError, match="cannot open this video"):
        VideoSource(tmp_path / "junk.avi")


# --------------------------------------------------------------------------- folder


def test_folder_source_takes_files_only_when_complete(tmp_path: Path) -> None:
    frames = gradient_frames(6)
    (tmp_path / "old.png").write_bytes(png_bytes(frames[0]))  # there before the start

    def camera() -> None:
        time.sleep(0.15)
        # frame 1: written in two parts with a pause, as a slow writer would
        data = png_bytes(frames[1])
        with open(tmp_path / "img2.png", "wb") as fh:
            fh.write(data[: len(data) // 2])
            fh.flush()
            time.sleep(0.3)
            fh.write(data[len(data) // 2 :])
        # frame 2: written to a temporary name and renamed
        (tmp_path / "img10.png.tmp").write_bytes(png_bytes(frames[2]))
        (tmp_path / "img10.png.tmp").rename(tmp_path / "img10.png")
        (tmp_path / ".hidden.png").write_bytes(png_bytes(frames[3]))
        (tmp_path / "notes.txt").write_text("not a frame")
        (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
        time.sleep(0.1)
        (tmp_path / "img11.png").write_bytes(png_bytes(frames[4]))

    writer = threading.Thread(target=camera)
    source = FolderSource(
        tmp_path, existing=False, poll_s=0.02, settle_s=0.05, idle_timeout_s=0.5, give_up_s=0.6
    )
    writer.start()
    start = time.monotonic()
    got = list(source)
    writer.join()
    good = [f for f in got if not f.problem]
    assert [f.name for f in good] == ["img2.png", "img10.png", "img11.png"]
    np.testing.assert_array_equal(good[0].image, frames[1])  # the whole frame, not half
    np.testing.assert_array_equal(good[1].image, frames[2])
    assert [f.index for f in got] == list(range(4))
    assert good[0].time_s == 0.0 and good[2].time_s >= good[1].time_s >= 0.0
    # the broken file is one frame too, with its problem and no image
    (bad,) = [f for f in got if f.problem]
    assert bad.name == "broken.png" and bad.image.size == 0 and "0.6 s" in bad.problem
    assert [name for name, _ in source.skipped] == ["broken.png"]
    # stopped by the idle timeout once nothing was pending, not before
    assert 1.0 < time.monotonic() - start < 5.0


def test_folder_source_existing_files_in_natural_order_and_stop(tmp_path: Path) -> None:
    frames = gradient_frames(3)
    for name, f in zip(["f10.png", "f9.png", "f1.png"], frames, strict=True):
        (tmp_path / name).write_bytes(png_bytes(f))
    source = FolderSource(tmp_path, poll_s=0.02, settle_s=0.0, idle_timeout_s=None, clock="arrival")
    names = []
    for frame in source:
        names.append(frame.name)
        if len(names) == 3:
            # no idle timeout: only stop() (here from another thread) ends it
            threading.Timer(0.2, source.stop).start()
    assert names == ["f1.png", "f9.png", "f10.png"]


def test_folder_source_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such folder"):
        FolderSource(tmp_path / "nowhere")
    with pytest.raises(ConfigError, match="poll_s"):
        FolderSource(tmp_path, poll_s=0)
    with pytest.raises(ConfigError, match="clock"):
        FolderSource(tmp_path, clock="wall")


# --------------------------------------------------------------------------- Micro-Manager


def test_optional_packages_say_how_to_install() -> None:
    with pytest.raises(ConfigError, match=r"needs the optional package no_such_pkg.*pip install x"):
        optional_import("no_such_pkg", "this input", "pip install x")
    with pytest.raises(ConfigError, match="port number"):
        open_source("mm:abc")


class FakePycromanagerCore:
    """The part of pycromanager's Core that MicroManagerSource uses."""

    def __init__(self, n: int = 3) -> None:
        self.images = [np.full((4, 6), k, np.uint16) for k in range(n)]
        self.running = False
        self.stopped = False

    def start_continuous_sequence_acquisition(self, interval_ms: float) -> None:
        self.running = True

    def get_remaining_image_count(self) -> int:
        return len(self.images) if self.running else 0

    def is_sequence_running(self) -> bool:
        return self.running and not self.stopped

    def pop_next_tagged_image(self) -> types.SimpleNamespace:
        image = self.images.pop(0)
        k = int(image[0, 0])
        tags = {"Height": 4, "Width": 6, "ElapsedTime-ms": 1000.0 + 40.0 * k}
        return types.SimpleNamespace(pix=image.ravel(), tags=tags)

    def stop_sequence_acquisition(self) -> None:
        self.stopped = True


def test_micromanager_frames_through_pycromanager() -> None:
    core = FakePycromanagerCore()
    source = open_source("mm:", core=core, idle_timeout_s=0.1)
    assert isinstance(source, MicroManagerSource)
    with source:
        frames = list(source)
    assert core.stopped
    assert [f.time_s for f in frames] == pytest.approx([0.0, 0.04, 0.08])
    assert frames[2].image.shape == (4, 6) and int(frames[2].image[0, 0]) == 2
    assert [f.name for f in frames] == ["mm#0", "mm#1", "mm#2"]


def test_mmcore_source_reads_a_core_with_python_devices() -> None:
    pytest.importorskip("pymmcore_plus", reason="needs microdepth[mmcore]")
    from pymmcore_plus.experimental.unicore import CameraDevice

    from microdepth.live._mmcore import new_core

    class Ramp(CameraDevice):  # type: ignore[misc]
        """Five frames, each of one value, 40 ms apart by its own clock."""

        def get_exposure(self) -> float:
            return 1.0

        def set_exposure(self, exposure: float) -> None: ...

        def shape(self) -> tuple[int, int]:
            return (5, 7)

        def dtype(self) -> type:
            return np.uint16

        def start_sequence(self, n, get_buffer):  # type: ignore[no-untyped-def]
            for k in range(5):
                get_buffer((5, 7), np.uint16)[:] = 100 * k
                yield {"CameraTime-ms": str(40.0 * k), "ZPositionUm": str(k / 2)}

    core = new_core(python_devices=True)
    core.loadPyDevice("Ramp", Ramp())
    core.initializeDevice("Ramp")
    core.setCameraDevice("Ramp")
    with open_source("mmcore:", core=core, time_tag="CameraTime-ms") as source:
        assert isinstance(source, MMCoreSource)
        frames = list(source)  # ends when the camera stops
    assert [int(f.image[0, 0]) for f in frames] == [0, 100, 200, 300, 400]
    assert [f.time_s for f in frames] == pytest.approx([0.0, 0.04, 0.08, 0.12, 0.16])
    assert [f.stage_um for f in frames] == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert frames[0].name == "mmcore#0" and not core.isSequenceRunning()
    empty = new_core(python_devices=True)
    with pytest.raises(ConfigError, match="no current camera"):
        MMCoreSource(empty)


# --------------------------------------------------------------------------- open_source


def test_open_source_chooses_by_spec(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "one.png"), gradient_frames(1)[0])
    assert isinstance(open_source(tmp_path), FolderSource)
    single = open_source(tmp_path / "one.png")
    assert isinstance(single, SingleImageSource)
    assert [(f.index, f.time_s, f.name) for f in single] == [(0, 0.0, "one.png")]
    with pytest.raises(InputError, match="no such file or folder"):
        open_source(tmp_path / "missing.avi")
    (tmp_path / "data.npy").write_bytes(b"x")
    with pytest.raises(InputError, match=r"unknown source type '\.npy'"):
        open_source(tmp_path / "data.npy")
    with pytest.raises(ConfigError, match="does not take these options"):
        open_source(tmp_path, fps=10)


# --------------------------------------------------------------------------- regressions


def test_a_growing_tiff_stack_is_followed_until_it_stays_unchanged(tmp_path: Path) -> None:
    """Only the pages there at the start were read; the appended ones were lost."""
    stack = gradient_frames(5, dtype=np.uint16)
    path = tmp_path / "growing.tif"
    tifffile.imwrite(path, stack[:2])

    def camera() -> None:
        for page in stack[2:]:
            time.sleep(0.25)
            tifffile.imwrite(path, page, append=True)

    writer = threading.Thread(target=camera)
    source = TiffStackSource(path, idle_timeout_s=1.0, poll_s=0.02)
    writer.start()
    frames = list(source)
    writer.join()
    assert [f.name for f in frames] == [f"growing.tif[{k}]" for k in range(5)]
    for frame, page in zip(frames, stack, strict=True):
        np.testing.assert_array_equal(frame.image, page)
    assert [f.time_s for f in frames] == [0.0, 1.0, 2.0, 3.0, 4.0]
    # not followed (the library's default): the pages there at the start
    assert len(list(TiffStackSource(path))) == 5
    # a finished recording (unchanged for an hour by its mtime) ends after its last page
    os.utime(path, (time.time() - 3600, time.time() - 3600))
    start = time.monotonic()
    assert len(list(TiffStackSource(path, idle_timeout_s=30.0))) == 5
    assert time.monotonic() - start < 10.0


def test_a_video_that_decodes_to_no_frame_is_an_error_naming_it(tmp_path: Path) -> None:
    """It gave no frame, no message, and ``watch`` exited 0."""
    path = tmp_path / "empty.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48), False)
    assert writer.isOpened()
    writer.release()  # a container with no frame in it, which OpenCV opens
    with pytest.raises(FrameError, match=r"empty\.avi: .*decodes no frame"):
        list(VideoSource(path))


def test_a_file_gets_a_frame_for_each_version_of_it(tmp_path: Path) -> None:
    """A file reported bad, then completed, and a processed file rewritten, got no new row."""
    frames = gradient_frames(3)
    (tmp_path / "a.png").write_bytes(png_bytes(frames[0]))
    data = png_bytes(frames[1])
    (tmp_path / "b.png").write_bytes(data[: len(data) // 2])  # half written, a long pause

    def camera() -> None:
        time.sleep(0.8)  # b.png has been given up by now
        (tmp_path / "b.png").write_bytes(data)
        time.sleep(0.3)
        (tmp_path / "a.png").write_bytes(png_bytes(frames[2]))  # a new frame, same name

    source = FolderSource(tmp_path, poll_s=0.02, settle_s=0.05, idle_timeout_s=1.0, give_up_s=0.3)
    writer = threading.Thread(target=camera)
    writer.start()
    got = list(source)
    writer.join()
    assert [(f.name, bool(f.problem)) for f in got] == [
        ("a.png", False), ("b.png", True), ("b.png", False), ("a.png", False),
    ]  # fmt: skip
    np.testing.assert_array_equal(got[2].image, frames[1])
    np.testing.assert_array_equal(got[3].image, frames[2])
    assert [f.index for f in got] == [0, 1, 2, 3]


def test_every_readable_image_suffix_is_taken_and_others_are_noted_once(tmp_path: Path) -> None:
    """.pgm, .webp and .gif files were skipped without a word although predict reads them."""
    frames = gradient_frames(3)
    cv2.imwrite(str(tmp_path / "f1.pgm"), frames[0])
    cv2.imwrite(str(tmp_path / "f2.webp"), frames[1], [cv2.IMWRITE_WEBP_QUALITY, 101])
    cv2.imwrite(str(tmp_path / "f3.gif"), cv2.cvtColor(frames[2], cv2.COLOR_GRAY2BGR))
    (tmp_path / "notes.txt").write_text("not a frame")
    (tmp_path / "f4.png.tmp").write_bytes(b"a frame being written, under a temporary name")
    notes: list[str] = []
    source = FolderSource(tmp_path, poll_s=0.02, settle_s=0.0, idle_timeout_s=0.3,
                          on_note=notes.append)  # fmt: skip
    got = list(source)
    assert [f.name for f in got] == ["f1.pgm", "f2.webp", "f3.gif"]
    assert not any(f.problem for f in got)
    np.testing.assert_array_equal(got[0].image, frames[0])  # lossless
    np.testing.assert_array_equal(got[1].image[..., 0], frames[1])
    assert len(notes) == 1 and "notes.txt: not read (suffix '.txt'" in notes[0]
    assert source.notes == notes  # once, although the folder was polled many times
    # with only the new files taken, the old ones are still noted once, when polled
    later: list[str] = []
    FolderSource(tmp_path, existing=False, idle_timeout_s=0.2, on_note=later.append)
    assert later == []  # not before the watch reads the folder
    list(FolderSource(tmp_path, existing=False, idle_timeout_s=0.2, on_note=later.append))
    assert later == notes
    # predict lists the same files, by the same list of suffixes
    assert [p.name for p in list_frames([tmp_path])] == ["f1.pgm", "f2.webp", "f3.gif"]


def test_folder_frame_times_are_never_negative_nor_frozen_by_a_future_file(
    tmp_path: Path,
) -> None:
    """An old file gave a negative time_s; a future one held every later time at its own."""
    now = time.time()
    frames = gradient_frames(4)
    mtimes = {
        "f1.png": now - 10.0,
        "f2.png": now - 86400.0,
        "f3.png": now + 3e7,
        "f4.png": now - 5.0,
    }
    for (name, mtime), frame in zip(mtimes.items(), frames, strict=True):
        (tmp_path / name).write_bytes(png_bytes(frame))
        os.utime(tmp_path / name, (mtime, mtime))
    start = time.time()
    got = list(FolderSource(tmp_path, poll_s=0.02, settle_s=0.0, idle_timeout_s=0.3))
    elapsed = time.time() - start
    times = [f.time_s for f in got]
    assert [f.name for f in got] == list(mtimes)
    assert times[0] == 0.0 and times[1] == 0.0  # the old file: not before the first
    # the future file counts as taken when read, 10 s (and the watch's run time) after f1
    assert 10.0 <= times[2] <= 10.0 + elapsed + 1.0
    assert times[3] == times[2]  # the next file is not held 1 year ahead
    assert times == sorted(times)


def test_taken_files_are_stat_ed_only_at_each_recheck(tmp_path: Path, monkeypatch) -> None:
    """Every poll stat'ed every file already taken: a folder of thousands kept a core busy."""
    for i, frame in enumerate(gradient_frames(6)):
        (tmp_path / f"f{i}.png").write_bytes(png_bytes(frame))
    source = FolderSource(tmp_path, poll_s=0.01, settle_s=0.0, idle_timeout_s=0.2, recheck_s=0.05)
    assert [f.name for f in source] == [f"f{i}.png" for i in range(6)]
    stats: list[str] = []
    real_scandir = os.scandir

    class Counted:
        def __init__(self, entry: os.DirEntry) -> None:
            self._entry, self.name, self.path = entry, entry.name, entry.path

        def is_file(self) -> bool:
            return self._entry.is_file()

        def stat(self) -> os.stat_result:
            stats.append(self.name)
            return self._entry.stat()

    monkeypatch.setattr(os, "scandir", lambda path: [Counted(e) for e in real_scandir(path)])
    source._rechecked_at = time.monotonic()  # just rechecked
    (tmp_path / "new.png").write_bytes(png_bytes(gradient_frames(1)[0]))
    assert [p.name for p, _ in source._candidates()] == ["new.png"]
    assert stats == ["new.png"]  # the six taken files were not stat'ed
    time.sleep(0.06)
    (tmp_path / "f0.png").write_bytes(png_bytes(gradient_frames(3)[2]))  # a new version
    assert [p.name for p, _ in source._candidates()] == ["f0.png", "new.png"]
    assert len(stats) == 1 + 7
