"""Tests for microdepth.io dataset reading: OTMR folders, CSV manifests, TIFF stacks."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from microdepth._errors import ConfigError, DatasetError, FrameError
from microdepth.io import (
    DatasetIndex,
    looks_like_number,
    parse_number,
    read_dataset,
    read_stack,
    read_tiff_page,
)


def write_png(path: Path, value: int, shape: tuple[int, int] = (12, 16)) -> Path:
    """A flat 8-bit frame whose gray level identifies it once read back."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full(shape, value, np.uint8))
    return path


def frame_value(index: DatasetIndex, i: int) -> int:
    return round(float(index.load(i).mean()) * 255)


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
    }


def problems_of(excinfo: pytest.ExceptionInfo[DatasetError]) -> str:
    err = excinfo.value
    assert str(err).count("\n  - ") == len(err.problems)
    return str(err)


# --------------------------------------------------------------------------- OTMR folders


class TestOtmrFolder:
    def test_pairs_by_name_in_label_order(self, tmp_path: Path) -> None:
        for name, value in (("a.png", 10), ("b.png", 20), ("c.png", 30)):
            write_png(tmp_path / name, value)
        (tmp_path / "labels.txt").write_text("c.png 3.5\na.png -1.25\n\nb.png 0\n")
        index = read_dataset(tmp_path)
        assert index.kind == "otmr"
        assert [p.name for p in index.paths] == ["c.png", "a.png", "b.png"]
        np.testing.assert_array_equal(index.depth_um, [3.5, -1.25, 0.0])
        assert index.depth_um.dtype == np.float64
        np.testing.assert_array_equal(index.scan, [0, 0, 0])
        np.testing.assert_array_equal(index.page, [-1, -1, -1])
        assert [frame_value(index, i) for i in range(3)] == [30, 10, 20]
        assert index.load(0).dtype == np.float32 and index.load(0).shape == (12, 16)

    def test_simulator_format_gives_scan_ids_and_ignores_json(self, tmp_path: Path) -> None:
        lines = []
        for scan in (0, 3):
            for f in range(2):
                name = f"s{scan:04d}_f{f:04d}.png"
                write_png(tmp_path / name, 40 + 10 * scan + f)
                lines.append(f"{name} {scan} {-1.25 + f:.6f}")
        (tmp_path / "labels.txt").write_text("\n".join(lines) + "\n")
        (tmp_path / "simulation.json").write_text(json.dumps({"seed": 1}))
        index = read_dataset(tmp_path)
        assert len(index) == 4
        np.testing.assert_array_equal(index.scan, [0, 0, 3, 3])
        np.testing.assert_allclose(index.depth_um, [-1.25, -0.25, -1.25, -0.25])
        assert index.n_scans == 2
        assert frame_value(index, 3) == 71

    def test_depth_only_labels_pair_in_natural_sorted_order(self, tmp_path: Path) -> None:
        for k in (10, 2, 1):
            write_png(tmp_path / f"img{k}.jpg", 20 * k)
        (tmp_path / "depth.txt").write_text("# z in um\n0.1\n0.2\n1.0\n")
        index = read_dataset(tmp_path)
        assert [p.name for p in index.paths] == ["img1.jpg", "img2.jpg", "img10.jpg"]
        np.testing.assert_allclose(index.depth_um, [0.1, 0.2, 1.0])

    def test_tuple_lines_with_foreign_names_pair_by_order(self, tmp_path: Path) -> None:
        # lines as in the published OTMR pose folders: names of the source video
        for k in (1, 2):
            write_png(tmp_path / f"image_{k:03d}.jpg", 50 * k)
        (tmp_path / "P10_R0-depth.txt").write_text(
            "('video_14_P10_R0_00255.jpg', 0.893)\n('video_14_P10_R0_00256.jpg', 0.903)\n"
        )
        index = read_dataset(tmp_path)
        assert [p.name for p in index.paths] == ["image_001.jpg", "image_002.jpg"]
        np.testing.assert_allclose(index.depth_um, [0.893, 0.903])
        write_png(tmp_path / "image_003.jpg", 200)
        with pytest.raises(DatasetError, match="none of the file names in the labels is a frame"):
            read_dataset(tmp_path)

    def test_header_line_of_words_is_skipped(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        write_png(tmp_path / "b.png", 20)
        (tmp_path / "labels.txt").write_text("frame depth_um\nb.png 2\na.png 1\n")
        index = read_dataset(tmp_path)
        assert [p.name for p in index.paths] == ["b.png", "a.png"]
        np.testing.assert_allclose(index.depth_um, [2.0, 1.0])

    def test_every_problem_of_a_named_label_file_is_listed(self, tmp_path: Path) -> None:
        for name in ("a.png", "b.png", "c.png", "d.png", "e.png"):
            write_png(tmp_path / name, 10)
        (tmp_path / "labels.txt").write_text(
            "a.png 1.0\n"
            "b.png 1.5um\n"  # line 2: non-numeric depth
            "zzz.png 2.0\n"  # line 3: no such frame
            "a.png 3.0\n"  # line 4: duplicate
            "c.png nan\n"  # line 5: not finite
            # d.png and e.png have no label
        )
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        message = problems_of(excinfo)
        assert len(excinfo.value.problems) == 5
        assert "labels.txt line 2: depth '1.5um' is not a plain number" in message
        assert "labels.txt line 3: names frame 'zzz.png', which is not in the folder" in message
        assert "labels.txt line 4: frame 'a.png' is labelled twice (first on line 1)" in message
        assert "labels.txt line 5: depth 'nan' is not a finite number" in message
        assert "2 frame(s) without a label in labels.txt: d.png, e.png" in message
        assert excinfo.value.source == str(tmp_path)

    def test_count_mismatch_and_bad_depth_both_listed(self, tmp_path: Path) -> None:
        for k in range(3):
            write_png(tmp_path / f"f{k}.png", 10)
        (tmp_path / "labels.txt").write_text("1.0\n\nx2\n3.0\n4.0\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        message = problems_of(excinfo)
        assert "4 label line(s) but the folder holds 3 frame(s); without frame names" in message
        assert "labels.txt line 3: depth 'x2'" in message
        assert len(excinfo.value.problems) == 2

    def test_empty_folder_lists_frames_and_labels(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        message = problems_of(excinfo)
        assert "holds no frame files" in message
        assert "no labels file" in message

    def test_interrupted_simulation_is_refused(self, tmp_path: Path) -> None:
        write_png(tmp_path / "s0000_f0000.png", 10)
        (tmp_path / "labels.txt").write_text("s0000_f0000.png 0 1.0\n")
        (tmp_path / ".simulation-incomplete").write_text("")
        with pytest.raises(DatasetError, match="still running or was interrupted"):
            read_dataset(tmp_path)

    def test_frames_without_labels_file(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "simulation.json").write_text("{}")
        with pytest.raises(DatasetError, match=r"no labels file: expected exactly one \.txt"):
            read_dataset(tmp_path)

    def test_several_label_files(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "depth.txt").write_text("1\n")
        (tmp_path / "notes.txt").write_text("1\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        assert "2 .txt files (depth.txt, notes.txt)" in problems_of(excinfo)

    def test_label_file_without_labels(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "labels.txt").write_text("# nothing yet\n\n")
        with pytest.raises(DatasetError, match=r"labels\.txt holds no labels"):
            read_dataset(tmp_path)

    def test_long_lists_are_counted_not_dropped(self, tmp_path: Path) -> None:
        for k in range(30):
            write_png(tmp_path / f"f{k:02d}.png", 10, shape=(4, 4))
        (tmp_path / "labels.txt").write_text("f00.png 1\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        message = str(excinfo.value)
        assert "29 frame(s) without a label" in message
        assert "f01.png" in message and "(9 more)" in message

    def test_nested_recordings_get_one_scan_each(self, tmp_path: Path) -> None:
        for scan, pose in enumerate(("P10_R0", "P15_R15")):
            for k in range(2):
                write_png(tmp_path / pose / f"image_{k:03d}.png", 10 + 100 * scan + k)
            (tmp_path / pose / f"{pose}-depth.txt").write_text(f"{scan}.0\n{scan}.5\n")
        index = read_dataset(tmp_path)
        np.testing.assert_array_equal(index.scan, [0, 0, 1, 1])
        np.testing.assert_allclose(index.depth_um, [0.0, 0.5, 1.0, 1.5])
        assert index.extra["recording"] == ["P10_R0", "P10_R0", "P15_R15", "P15_R15"]
        assert frame_value(index, 2) == 110

    def test_nested_recording_problems_name_the_subfolder(self, tmp_path: Path) -> None:
        write_png(tmp_path / "good" / "a.png", 10)
        (tmp_path / "good" / "d.txt").write_text("1\n")
        write_png(tmp_path / "bad" / "a.png", 10)
        (tmp_path / "bad" / "d.txt").write_text("oops\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        assert "bad/: d.txt line 1: depth 'oops'" in problems_of(excinfo)
        assert len(excinfo.value.problems) == 1

    def test_bad_frame_is_named_on_load_and_by_check_frames(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "b.png").write_bytes(b"not a png")
        (tmp_path / "c.png").write_bytes(b"")
        (tmp_path / "labels.txt").write_text("a.png 1\nb.png 2\nc.png 3\n")
        index = read_dataset(tmp_path)  # reading the index opens no frame
        with pytest.raises(FrameError, match=r"b\.png"):
            index.load(1)
        with pytest.raises(DatasetError) as excinfo:
            index.check_frames()
        message = problems_of(excinfo)
        assert "b.png" in message and "c.png" in message and "a.png" not in message


# --------------------------------------------------------------------------- CSV manifests


class TestCsvManifest:
    def test_relative_and_absolute_paths_extra_columns(self, tmp_path: Path) -> None:
        write_png(tmp_path / "frames" / "a.png", 10)
        b = write_png(tmp_path / "elsewhere" / "b.png", 20)
        manifest = tmp_path / "meta" / "set.csv"
        manifest.parent.mkdir()
        write_png(manifest.parent / "c.png", 30)
        manifest.write_text(
            "path,depth_um,scan,pose,exposure_ms\n"
            f"../frames/a.png,1.5,2,P10,3\n"
            f"{b},-2,2,P15,4\n"
            "c.png,0.25,5,P10,2.5\n"
        )
        index = read_dataset(manifest)
        assert index.kind == "csv"
        assert index.paths[1] == b
        np.testing.assert_allclose(index.depth_um, [1.5, -2.0, 0.25])
        np.testing.assert_array_equal(index.scan, [2, 2, 5])
        assert index.extra["pose"] == ["P10", "P15", "P10"]
        assert index.extra["exposure_ms"].dtype == np.float64
        np.testing.assert_allclose(index.extra["exposure_ms"], [3.0, 4.0, 2.5])
        assert "scan" not in index.extra and "depth_um" not in index.extra
        assert [frame_value(index, i) for i in range(3)] == [10, 20, 30]

    def test_integer_extra_column_and_no_scan_column(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "m.csv").write_text("path,depth_um,frame_no\na.png,1,17\n")
        index = read_dataset(tmp_path / "m.csv")
        np.testing.assert_array_equal(index.scan, [0])
        assert index.extra["frame_no"].dtype == np.int64

    def test_missing_columns_named(self, tmp_path: Path) -> None:
        (tmp_path / "m.csv").write_text("file,z\na.png,1\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path / "m.csv")
        message = problems_of(excinfo)
        assert "missing column(s) path, depth_um" in message
        assert "the header has file, z" in message

    def test_every_row_problem_listed(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "m.csv").write_text(
            "path,depth_um,scan\n"
            "a.png,1,0\n"
            "missing.png,2,0\n"  # line 3
            "a.png,deep,0\n"  # line 4
            "a.png,3\n"  # line 5: short row
            ",4,0\n"  # line 6
            "a.png,5,first\n"  # line 7
            "a.png,6,0\n"  # line 8: duplicate of line 2
        )
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path / "m.csv")
        message = problems_of(excinfo)
        assert f"line 3: path 'missing.png' does not exist (looked for {tmp_path}" in message
        assert "line 4: depth_um 'deep' is not a plain number" in message
        assert "line 5: 2 field(s) but the header has 3" in message
        assert "line 6: empty path" in message
        assert "line 7: scan 'first' is not an integer" in message
        assert "line 8: 'a.png' is listed twice (first on line 2)" in message
        assert len(excinfo.value.problems) == 6

    def test_page_column_points_into_a_tiff_stack(self, tmp_path: Path) -> None:
        stack = np.stack([np.full((8, 8), v, np.uint8) for v in (10, 20, 30)])
        tifffile.imwrite(tmp_path / "stack.tif", stack, photometric="minisblack")
        write_png(tmp_path / "a.png", 40)
        (tmp_path / "m.csv").write_text(
            "path,depth_um,page\nstack.tif,0.0,2\nstack.tif,0.5,0\na.png,1.0,0\na.png,1.5,\n"
        )
        with pytest.raises(DatasetError, match=r"line 5: 'a\.png' is listed twice"):
            read_dataset(tmp_path / "m.csv")
        (tmp_path / "m.csv").write_text(
            "path,depth_um,page\nstack.tif,0.0,2\nstack.tif,0.5,0\na.png,1.0,\n"
        )
        index = read_dataset(tmp_path / "m.csv")
        np.testing.assert_array_equal(index.page, [2, 0, -1])
        assert [frame_value(index, i) for i in range(3)] == [30, 10, 40]
        assert index.frame_name(0).endswith("stack.tif [page 2]")

    def test_bad_pages_listed(self, tmp_path: Path) -> None:
        tifffile.imwrite(
            tmp_path / "stack.tif", np.zeros((2, 8, 8), np.uint8), photometric="minisblack"
        )
        write_png(tmp_path / "a.png", 40)
        (tmp_path / "m.csv").write_text(
            "path,depth_um,page\nstack.tif,0,5\na.png,1,1\nstack.tif,2,-1\n"
        )
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path / "m.csv")
        message = problems_of(excinfo)
        assert "line 2: page 5 of 'stack.tif', which holds 2 page(s)" in message
        assert "line 3: page 1 given for 'a.png', which is not a TIFF stack" in message
        assert "line 4: page '-1' is not an integer >= 0" in message

    def test_empty_and_header_only(self, tmp_path: Path) -> None:
        (tmp_path / "e.csv").write_text("")
        with pytest.raises(DatasetError, match="file is empty"):
            read_dataset(tmp_path / "e.csv")
        (tmp_path / "h.csv").write_text("path,depth_um\n")
        with pytest.raises(DatasetError, match="no data rows"):
            read_dataset(tmp_path / "h.csv")


# --------------------------------------------------------------------------- TIFF stacks


def stack_data(n: int = 4) -> np.ndarray:
    return np.stack([np.full((10, 12), 1000 * (k + 1), np.uint16) for k in range(n)])


class TestTiffStack:
    def test_imagej_spacing(self, tmp_path: Path) -> None:
        path = tmp_path / "ij.tif"
        tifffile.imwrite(path, stack_data(), imagej=True, metadata={"spacing": 0.5, "unit": "um"})
        index = read_dataset(path, z0_um=-1.0)
        assert index.kind == "tiff"
        np.testing.assert_allclose(index.depth_um, [-1.0, -0.5, 0.0, 0.5])
        np.testing.assert_array_equal(index.page, [0, 1, 2, 3])
        assert index.info["z_from"] == "ImageJ spacing"
        assert index.load(2).dtype == np.float32
        np.testing.assert_allclose(index.load(2), 3000 / 65535, rtol=1e-6)

    def test_imagej_spacing_in_nm_is_converted(self, tmp_path: Path) -> None:
        path = tmp_path / "ij.tif"
        tifffile.imwrite(path, stack_data(3), imagej=True, metadata={"spacing": 250, "unit": "nm"})
        np.testing.assert_allclose(read_dataset(path).depth_um, [0.0, 0.25, 0.5])

    def test_ome_physical_size_z(self, tmp_path: Path) -> None:
        path = tmp_path / "s.ome.tif"
        tifffile.imwrite(
            path, stack_data(), ome=True, metadata={"PhysicalSizeZ": 0.2, "axes": "ZYX"}
        )
        index = read_dataset(path)
        np.testing.assert_allclose(index.depth_um, [0.0, 0.2, 0.4, 0.6])
        assert index.info["z_from"] == "OME PhysicalSizeZ"

    def test_ome_plane_position_z(self, tmp_path: Path) -> None:
        path = tmp_path / "p.ome.tif"
        positions = [-2.0, -1.0, 0.5, 3.0]
        tifffile.imwrite(
            path,
            stack_data(),
            ome=True,
            metadata={"axes": "ZYX", "PhysicalSizeZ": 1.0, "Plane": {"PositionZ": positions}},
        )
        index = read_dataset(path, z0_um=10.0)
        np.testing.assert_allclose(index.depth_um, np.add(positions, 10.0))
        assert index.info["z_from"] == "OME PositionZ"

    def test_user_step_overrides_metadata(self, tmp_path: Path) -> None:
        path = tmp_path / "ij.tif"
        tifffile.imwrite(path, stack_data(3), imagej=True, metadata={"spacing": 0.5})
        index = read_dataset(path, z_step_um=-0.1, z0_um=1.0)
        np.testing.assert_allclose(index.depth_um, [1.0, 0.9, 0.8])
        assert index.info["z_from"] == "z_step_um"

    def test_unknown_step_asks_for_z_step(self, tmp_path: Path) -> None:
        path = tmp_path / "plain.tif"
        tifffile.imwrite(path, stack_data(), photometric="minisblack")
        with pytest.raises(DatasetError, match=r"z spacing of its 4 pages is unknown.*--z-step"):
            read_dataset(path)
        np.testing.assert_allclose(read_dataset(path, z_step_um=2.0).depth_um, [0, 2, 4, 6])

    def test_single_page_needs_no_step(self, tmp_path: Path) -> None:
        path = tmp_path / "one.tif"
        tifffile.imwrite(path, stack_data(1)[0])
        np.testing.assert_allclose(read_dataset(path, z0_um=4.0).depth_um, [4.0])

    def test_rgb_pages_read_as_gray(self, tmp_path: Path) -> None:
        path = tmp_path / "rgb.tif"
        data = np.zeros((2, 6, 6, 3), np.uint8)
        data[1, ..., 1] = 255
        tifffile.imwrite(path, data, photometric="rgb")
        index = read_dataset(path, z_step_um=1.0)
        assert len(index) == 2
        np.testing.assert_allclose(index.load(1), 0.587, atol=1e-6)

    def test_multichannel_imagej_rejected(self, tmp_path: Path) -> None:
        path = tmp_path / "czyx.tif"
        data = np.zeros((3, 2, 8, 8), np.uint8)  # Z, C, Y, X
        tifffile.imwrite(path, data, imagej=True, metadata={"axes": "ZCYX", "spacing": 1.0})
        with pytest.raises(DatasetError, match=r"2 channel\(s\) x 3 slice\(s\)"):
            read_dataset(path)

    def test_bad_options(self, tmp_path: Path) -> None:
        path = tmp_path / "plain.tif"
        tifffile.imwrite(path, stack_data(2), photometric="minisblack")
        with pytest.raises(ConfigError, match="z_step_um=0"):
            read_dataset(path, z_step_um=0.0)
        write_png(tmp_path / "dir" / "a.png", 1)
        with pytest.raises(ConfigError, match="applies only to TIFF"):
            read_dataset(tmp_path / "dir", z_step_um=1.0)

    def test_read_stack_and_page(self, tmp_path: Path) -> None:
        path = tmp_path / "plain.tif"
        tifffile.imwrite(path, stack_data(3), photometric="minisblack")
        stack = read_stack(path)
        assert stack.shape == (3, 10, 12) and stack.dtype == np.float32
        np.testing.assert_allclose(stack[:, 0, 0], np.array([1, 2, 3]) * 1000 / 65535, rtol=1e-6)
        with pytest.raises(FrameError, match=r"plain.tif \[page 3\]: page out of range"):
            read_tiff_page(path, 3)


# --------------------------------------------------------------------------- plain numbers


class TestPlainNumbers:
    @pytest.mark.parametrize(
        ("text", "value"),
        [
            ("1e-3", 0.001),
            ("-0.5", -0.5),
            ("+2", 2.0),
            ("3.", 3.0),
            (".5", 0.5),
            ("2.5E+4", 25000.0),
        ],
    )
    def test_plain_numbers_read(self, text: str, value: float) -> None:
        assert parse_number(text) == value

    @pytest.mark.parametrize(
        ("text", "why"),
        [
            ("1,5", "decimal commas are not accepted (write 1.5)"),
            ("-1,25", "decimal commas are not accepted (write -1.25)"),
            ("1.000,5", "decimal commas are not accepted"),
            ("nan", "is not a finite number"),
            ("-Infinity", "is not a finite number"),
            ("1e999", "too large"),
            ("0x10", "is not a plain number"),
            ("1_000", "is not a plain number"),
            (" ", "is empty"),
            ("", "is empty"),
            (" 2", "has spaces around it"),
            ("١٢", "is not a plain number"),  # digits of another script: float() reads 12
        ],
    )
    def test_what_float_accepts_is_refused_with_the_reason(self, text: str, why: str) -> None:
        with pytest.raises(ValueError) as excinfo:
            parse_number(text)
        message = str(excinfo.value)
        assert message.startswith(repr(text)) and why in message

    def test_integers(self) -> None:
        assert parse_number("-3", integer=True) == -3
        assert parse_number("+7", integer=True) == 7
        for text, why in (("2.0", "is not an integer"), ("1e3", "is not an integer"),
                          ("1,5", "decimal commas"), ("0x1", "is not an integer")):  # fmt: skip
            with pytest.raises(ValueError, match=why):
                parse_number(text, integer=True)

    def test_number_like_words(self) -> None:
        assert all(map(looks_like_number, ["1,5", "nan", "-inf", "1e3", "1_0", "+2"]))
        assert all(map(looks_like_number, [".5", "-0.5e-3", "1.000,5", "0x1f"]))
        assert not any(map(looks_like_number, ["P10", "E1", "img_001.png", "depth_um", "e", "."]))


class TestDecimalCommas:
    """Every numeric field of every reader refuses a decimal comma, naming file and line."""

    def test_labels_with_names_are_not_split_at_the_comma(self, tmp_path: Path) -> None:
        for name in ("a.png", "b.png", "c.png"):
            write_png(tmp_path / name, 10)
        # main read line 1 as scan -1, depth 25 and line 3 as scan 1, depth 5
        (tmp_path / "labels.txt").write_text("a.png -1,25\nb.png 2.0\nc.png 1,5 0.5\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        message = problems_of(excinfo)
        assert len(excinfo.value.problems) == 2
        assert (
            "labels.txt line 1: depth '-1,25' is not a plain number: decimal commas are not "
            "accepted (write -1.25)" in message
        )
        assert "labels.txt line 3: scan id '1,5' is not an integer: decimal commas" in message

    def test_depth_only_labels(self, tmp_path: Path) -> None:
        write_png(tmp_path / "f1.png", 10)
        write_png(tmp_path / "f2.png", 20)
        (tmp_path / "z.txt").write_text("0,5\n1.5\n")  # main read 0,5 as 5.0
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        assert excinfo.value.problems == [
            "z.txt line 1: depth '0,5' is not a plain number: decimal commas are not accepted "
            "(write 0.5); a comma between two digits does not separate values"
        ]

    def test_other_non_plain_label_numbers(self, tmp_path: Path) -> None:
        for k in range(5):
            write_png(tmp_path / f"f{k}.png", 10)
        (tmp_path / "z.txt").write_text("1_000\n0x10\ninf\n+2\n3.\n")
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path)
        message = problems_of(excinfo)
        assert len(excinfo.value.problems) == 3
        assert "line 1: depth '1_000' is not a plain number" in message
        assert "line 2: depth '0x10' is not a plain number" in message
        assert "line 3: depth 'inf' is not a finite number" in message
        (tmp_path / "z.txt").write_text("1e-3\n-0.5\n+2\n3.\n.5\n")
        np.testing.assert_array_equal(read_dataset(tmp_path).depth_um, [1e-3, -0.5, 2, 3, 0.5])

    def test_word_in_the_middle_is_not_a_scan(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        (tmp_path / "labels.txt").write_text("a.png P10 0.5\n")
        index = read_dataset(tmp_path)
        np.testing.assert_array_equal(index.scan, [0])
        np.testing.assert_array_equal(index.depth_um, [0.5])

    def test_csv_cells(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        write_png(tmp_path / "b.png", 20)
        (tmp_path / "m.csv").write_text(
            "path,depth_um,scan,page\n"
            'a.png,"-1,25",0,\n'  # line 2
            'b.png,1_000,"1,5",\n'  # line 3: main read the depth as 1000.0
            "a.png,0.5,0,0x0\n"  # line 4
            "b.png,-1,25,0,\n"  # line 5: one field too many
        )
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(tmp_path / "m.csv")
        message = problems_of(excinfo)
        assert "line 2: depth_um '-1,25' is not a plain number: decimal commas are not" in message
        assert "line 3: depth_um '1_000' is not a plain number" in message
        assert "line 3: scan '1,5' is not an integer: decimal commas are not accepted" in message
        assert "line 4: page '0x0' is not an integer" in message
        assert "line 5: 5 field(s) but the header has 4 (decimal commas are not accepted" in message
        assert len(excinfo.value.problems) == 5

    def test_csv_extra_column_of_plain_numbers_only(self, tmp_path: Path) -> None:
        write_png(tmp_path / "a.png", 10)
        write_png(tmp_path / "b.png", 20)
        (tmp_path / "m.csv").write_text('path,depth_um,gain\na.png,1,"1,5"\nb.png,2,2\n')
        assert read_dataset(tmp_path / "m.csv").extra["gain"] == ["1,5", "2"]

    def test_imagej_spacing(self, tmp_path: Path) -> None:
        path = tmp_path / "ij.tif"
        tifffile.imwrite(path, stack_data(3), imagej=True, metadata={"spacing": "0,5"})
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(path)
        assert excinfo.value.problems == [
            "ImageJ spacing '0,5' is not a plain number: decimal commas are not accepted "
            "(write 0.5)"
        ]

    @pytest.mark.parametrize(
        ("old", "new", "problem"),
        [
            ('PositionZ="1.5"', 'PositionZ="1,5"', "OME-XML PositionZ of plane 1 '1,5' is not"),
            ('PhysicalSizeZ="0.2"', 'PhysicalSizeZ="0,2"', "OME-XML PhysicalSizeZ '0,2' is not"),
            ('PhysicalSizeZ="0.2"', 'PhysicalSizeZ="1_0"', "OME-XML PhysicalSizeZ '1_0' is not"),
            ('SizeZ="3"', 'SizeZ="3.0"', "OME-XML SizeZ '3.0' is not an integer"),
        ],
    )
    def test_ome_values(self, tmp_path: Path, old: str, new: str, problem: str) -> None:
        path = tmp_path / "s.ome.tif"
        plane = {"PositionZ": [0.0, 1.5, 3.0]} if "PositionZ" in old else {}
        meta = {"axes": "ZYX", "PhysicalSizeZ": 0.2, "Plane": plane}
        tifffile.imwrite(path, stack_data(3), ome=True, metadata=meta)
        with tifffile.TiffFile(path) as tif:
            xml = tif.ome_metadata
        assert old in xml
        tifffile.imwrite(
            path, stack_data(3), photometric="minisblack", description=xml.replace(old, new),
            metadata=None,
        )  # fmt: skip
        with pytest.raises(DatasetError) as excinfo:
            read_dataset(path)
        assert len(excinfo.value.problems) == 1
        assert excinfo.value.problems[0].startswith(problem)


# --------------------------------------------------------------------------- index and dispatch


def test_unknown_path_and_suffix(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such file or folder"):
        read_dataset(tmp_path / "nope")
    write_png(tmp_path / "a.png", 1)
    with pytest.raises(DatasetError, match=r"unknown dataset type '\.png'"):
        read_dataset(tmp_path / "a.png")


def test_subset_selects_every_field(tmp_path: Path) -> None:
    write_png(tmp_path / "a.png", 10)
    write_png(tmp_path / "b.png", 20)
    write_png(tmp_path / "c.png", 30)
    (tmp_path / "m.csv").write_text(
        "path,depth_um,scan,note\na.png,1,7,x\nb.png,2,8,y\nc.png,3,9,z\n"
    )
    index = read_dataset(tmp_path / "m.csv")
    sub = index.subset([2, 0])
    assert len(sub) == 2 and [p.name for p in sub.paths] == ["c.png", "a.png"]
    np.testing.assert_array_equal(sub.depth_um, [3.0, 1.0])
    np.testing.assert_array_equal(sub.scan, [9, 7])
    assert sub.extra["note"] == ["z", "x"]
    assert frame_value(sub, 0) == 30
    assert [p.name for p in index.subset([-1]).paths] == ["c.png"]
    with pytest.raises(IndexError):
        index.subset([3])
    with pytest.raises(ValueError, match="read-only"):
        index.depth_um[0] = 5.0
    assert "n=3" in repr(index) and "depth_um=[1, 3]" in repr(index)


def test_reading_writes_nothing(tmp_path: Path) -> None:
    write_png(tmp_path / "otmr" / "a.png", 10)
    (tmp_path / "otmr" / "labels.txt").write_text("a.png 1\n")
    (tmp_path / "m.csv").write_text("path,depth_um\notmr/a.png,1\n")
    tifffile.imwrite(tmp_path / "s.tif", stack_data(2), imagej=True, metadata={"spacing": 1.0})
    (tmp_path / "bad").mkdir()
    before = snapshot(tmp_path)
    read_dataset(tmp_path / "otmr").load(0)
    read_dataset(tmp_path / "m.csv").load(0)
    read_dataset(tmp_path / "s.tif").load(1)
    with pytest.raises(DatasetError):
        read_dataset(tmp_path / "bad")
    assert snapshot(tmp_path) == before
