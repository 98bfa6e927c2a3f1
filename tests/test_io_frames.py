"""Reading frames: every supported type, and a clear message for every kind of bad file."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from microdepth._errors import FrameError
from microdepth.io import list_frames, quiet_opencv, read_frame, stack_frames, to_gray

#: A PNG signature followed by junk: OpenCV logs a warning and an error for it.
BROKEN_PNG = b"\x89PNG\r\n\x1a\n" + b"0" * 30


@pytest.fixture
def gradient() -> np.ndarray:
    return np.tile(np.arange(0, 250, 10, dtype=np.uint8), (20, 1))


@pytest.mark.parametrize("suffix", [".png", ".bmp", ".tif"])
def test_8_bit_lossless_round_trip(tmp_path: Path, gradient: np.ndarray, suffix: str) -> None:
    path = tmp_path / f"f{suffix}"
    if suffix == ".tif":
        tifffile.imwrite(path, gradient)
    else:
        cv2.imwrite(str(path), gradient)
    np.testing.assert_allclose(read_frame(path), gradient / 255.0, atol=1e-7)


def test_16_bit_png_and_rgb_jpg(tmp_path: Path, gradient: np.ndarray) -> None:
    g16 = gradient.astype(np.uint16) * 257
    cv2.imwrite(str(tmp_path / "a.png"), g16)
    np.testing.assert_allclose(read_frame(tmp_path / "a.png"), gradient / 255.0, atol=1e-6)
    rgb = np.dstack([gradient] * 3)
    cv2.imwrite(str(tmp_path / "b.jpg"), rgb, [cv2.IMWRITE_JPEG_QUALITY, 100])
    np.testing.assert_allclose(read_frame(tmp_path / "b.jpg"), gradient / 255.0, atol=3 / 255)


def test_float_tiff_in_unit_range_and_rescaled(tmp_path: Path) -> None:
    data = np.linspace(0.1, 0.9, 40, dtype=np.float32).reshape(5, 8)
    tifffile.imwrite(tmp_path / "u.tif", data)
    np.testing.assert_allclose(read_frame(tmp_path / "u.tif"), data)
    tifffile.imwrite(tmp_path / "w.tif", data * 1000)
    out = read_frame(tmp_path / "w.tif")
    assert out.min() == 0.0 and out.max() == pytest.approx(1.0)


def write_bytes(path: Path, payload: bytes) -> Path:
    path.write_bytes(payload)
    return path


def truncated(path: Path, image: np.ndarray, keep: float) -> Path:
    ok, buf = cv2.imencode(path.suffix, image)
    assert ok
    return write_bytes(path, buf.tobytes()[: int(len(buf) * keep)])


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d, g: d / "missing.png", "no such file"),
        (lambda d, g: write_bytes(d / "empty.png", b""), "empty"),
        (
            lambda d, g: write_bytes(d / "notes.png", b"these are not pixels\n" * 20),
            "not a readable image",
        ),
        (lambda d, g: truncated(d / "cut.jpg", np.dstack([g] * 3), 0.6), "truncated"),
        (lambda d, g: truncated(d / "cut.png", g, 0.7), "truncated"),
        (lambda d, g: write_bytes(d / "bad.tif", b"II*\x00garbage" * 3), "TIFF"),
    ],
    ids=["missing", "empty", "text", "truncated-jpg", "truncated-png", "bad-tiff"],
)
def test_bad_files_name_file_and_problem(
    tmp_path: Path, gradient: np.ndarray, make, message: str
) -> None:  # type: ignore[no-untyped-def]
    path = make(tmp_path, gradient)
    with pytest.raises(FrameError, match=message) as info:
        read_frame(path)
    assert str(path) in str(info.value)


def test_tiny_nan_and_stack_images(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "one.png"), np.zeros((1, 1), np.uint8))
    with pytest.raises(FrameError, match="too small"):
        read_frame(tmp_path / "one.png")
    nan = np.ones((8, 8), np.float32)
    nan[2, 3] = np.nan
    nan[4, 4] = np.inf
    tifffile.imwrite(tmp_path / "nan.tif", nan)
    with pytest.raises(FrameError, match=r"nan\.tif: float image holds 2 NaN or Inf"):
        read_frame(tmp_path / "nan.tif")
    tifffile.imwrite(
        tmp_path / "stack.tif", np.zeros((2, 3, 8, 8), np.uint8), photometric="minisblack"
    )
    with pytest.raises(FrameError, match="read_stack"):
        read_frame(tmp_path / "stack.tif")


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((2, 3, 4, 5)), "4-D"),
        (np.zeros((0, 5)), "too small"),
        (np.zeros((4, 4), bool), "unsupported pixel type"),
        (np.zeros((4, 4, 2)), "not one frame"),
    ],
)
def test_to_gray_bad_arrays(array: np.ndarray, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        to_gray(array, source="arr")


def test_list_frames_and_stack(tmp_path: Path, gradient: np.ndarray) -> None:
    for name in ("b.png", "a.png", "c.txt"):
        cv2.imwrite(str(tmp_path / name), gradient) if name.endswith(".png") else (
            tmp_path / name
        ).write_text("x")
    listed = list_frames([tmp_path, tmp_path / "c.txt"])
    assert [p.name for p in listed] == ["a.png", "b.png", "c.txt"]
    with pytest.raises(FrameError, match="differ in size"):
        stack_frames([np.zeros((2, 2)), np.zeros((3, 3))])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_to_gray_integer_scale_is_exact_for_every_level(dtype: type) -> None:
    levels = np.arange(np.iinfo(dtype).max + 1, dtype=dtype)
    frame = np.resize(levels, (16, max(16, len(levels) // 16)))
    expected = (frame.astype(np.float64) / float(np.iinfo(dtype).max)).astype(np.float32)
    got = to_gray(frame)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)
    assert got.max() == 1.0 and got.min() == 0.0


@pytest.fixture
def opencv_level() -> Iterator[None]:
    """Put OpenCV's log level back as it was after the test."""
    level = cv2.utils.logging.getLogLevel()
    yield
    cv2.utils.logging.setLogLevel(level)


def test_importing_io_leaves_opencv_logging_alone() -> None:
    # A fresh interpreter (this one imported microdepth.io long ago), at a level
    # that is neither OpenCV's default nor silent.
    info = cv2.utils.logging.LOG_LEVEL_INFO
    code = (
        f"import cv2; cv2.utils.logging.setLogLevel({info}); import microdepth.io; "
        "print(cv2.utils.logging.getLogLevel())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.split() == [str(info)]


@pytest.mark.usefixtures("opencv_level")
def test_damaged_file_is_one_error_and_no_opencv_log(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "broken.png"
    path.write_bytes(BROKEN_PNG)
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_WARNING)
    with pytest.raises(FrameError, match=r"broken\.png: PNG data is truncated or damaged"):
        read_frame(path)
    assert capfd.readouterr().err == ""
    assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_WARNING
    # outside the read, OpenCV still speaks: the level was restored, not just read back
    cv2.imdecode(np.frombuffer(BROKEN_PNG, np.uint8), cv2.IMREAD_UNCHANGED)
    assert "IHDR" in capfd.readouterr().err


@pytest.mark.usefixtures("opencv_level")
def test_quiet_opencv_restores_the_level_after_errors_nesting_and_threads() -> None:
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_INFO)
    silent = cv2.utils.logging.LOG_LEVEL_SILENT
    with pytest.raises(RuntimeError), quiet_opencv():
        assert cv2.utils.logging.getLogLevel() == silent
        raise RuntimeError
    assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_INFO
    with quiet_opencv():
        with quiet_opencv():
            pass
        assert cv2.utils.logging.getLogLevel() == silent  # the outer block is still open

    inside = threading.Barrier(4)

    def decode() -> None:
        with quiet_opencv():
            inside.wait(timeout=10)  # all four blocks open at once, then left in any order

    threads = [threading.Thread(target=decode) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_INFO
