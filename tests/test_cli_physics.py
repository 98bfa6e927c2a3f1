"""The features, grid and demo commands, run as a user runs them."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from microdepth.cli import main
from microdepth.physics import feature_names, features_for_files
from microdepth.samples import real_frame_paths

SAMPLES = real_frame_paths()[0].parent


def read_rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_features_csv_matches_library(tmp_path: Path) -> None:
    out = tmp_path / "features.csv"
    assert main(["features", str(SAMPLES), "--out", str(out)]) == 0
    rows = read_rows(out)
    assert rows[0] == ["file", *feature_names("adaptive")]
    assert len(rows) == 7
    table = features_for_files(real_frame_paths())
    got = np.array([[float(v) for v in r[1:]] for r in rows[1:]])
    np.testing.assert_allclose(got, np.stack(table.features).reshape(6, -1), rtol=1e-7)


def test_features_uniform_no_preprocess(tmp_path: Path) -> None:
    out = tmp_path / "f.csv"
    assert (
        main(
            [
                "features",
                str(SAMPLES / "robot16_00001.jpg"),
                "--grid",
                "uniform:2",
                "--no-preprocess",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rows = read_rows(out)
    assert len(rows[0]) == 1 + 4 * 6 and len(rows) == 2


def test_one_bad_file_keeps_good_rows_and_exits_non_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff garbage")
    out = tmp_path / "f.csv"
    status = main(["features", str(SAMPLES), str(bad), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1
    assert len(read_rows(out)) == 7
    assert "1 bad file(s)" in err and str(bad) in err and "truncated or damaged" in err
    assert "Traceback" not in err


def test_bad_grid_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = main(
        ["features", str(SAMPLES), "--grid", "hexagonal", "--out", str(tmp_path / "f.csv")]
    )
    err = capsys.readouterr().err
    assert status == 2 and "hexagonal" in err and "Traceback" not in err


def test_grid_overlay_png_has_both_cell_colours(tmp_path: Path) -> None:
    out = tmp_path / "overlay.png"
    assert main(["grid", str(SAMPLES / "robot16_00066.jpg"), "--out", str(out)]) == 0
    img = cv2.imread(str(out))[..., ::-1].astype(int)  # RGB
    cyan = (img[..., 0] < 80) & (img[..., 1] > 180) & (img[..., 2] > 200)
    amber = (img[..., 0] > 200) & (img[..., 1] > 140) & (img[..., 1] < 200) & (img[..., 2] < 60)
    assert cyan.sum() > 500 and amber.sum() > 200


def test_grid_on_missing_file_is_clear(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["grid", str(tmp_path / "nope.png"), "--out", str(tmp_path / "o.png")]) == 2
    assert "nope.png: no such file" in capsys.readouterr().err


def test_console_script_runs() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "microdepth", "features", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0 and "--grid" in done.stdout
