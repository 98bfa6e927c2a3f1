"""Tests for the napari plugin, headless: the reader, the widget, what it draws.

Qt runs on the offscreen platform (tests/conftest.py sets QT_QPA_PLATFORM).
The widget runs on a ``ViewerModel`` (napari's viewer without a canvas), so
the test needs no OpenGL; what the shapes layer draws is checked on napari's
own rasterisation of it and the plot on the pixels of its canvas. A real
viewer (which needs an X display and OpenGL: Xvfb and Mesa here) runs in a
process of its own, and its screenshot is checked for the grid's lines.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

pytest.importorskip("napari", reason="needs microdepth[napari]")
pytest.importorskip("pytestqt", reason="needs pytest-qt")

from microdepth.napari._reader import get_reader, read_folder
from microdepth.napari._widget import FINE_COLOUR, DepthWidget, frame_grid
from microdepth.predict import CSV_COLUMNS
from microdepth.samples import real_frame_paths

if TYPE_CHECKING:  # the type of the `small_model` fixture
    from conftest import SmallModel


def test_the_manifest_names_real_commands() -> None:
    import npe2

    manifest = npe2.PluginManifest.from_file(
        Path(__file__).parents[1] / "src" / "microdepth" / "napari" / "napari.yaml"
    )
    for command in manifest.contributions.commands or []:
        assert callable(command.exec) or command.python_name  # resolvable
        module, _, name = command.python_name.partition(":")
        assert getattr(__import__(module, fromlist=[name]), name)


def test_reader_opens_the_shipped_frames_and_an_otmr_folder(tmp_path: Path) -> None:
    folder = real_frame_paths()[0].parent
    reader = get_reader(str(folder))
    assert reader is read_folder
    ((data, kwargs, kind),) = reader(str(folder))
    assert kind == "image" and data.shape[0] == 6 and data.shape[1:3] == (256, 256)
    assert kwargs["metadata"]["files"] == [p.name for p in real_frame_paths()]
    assert kwargs["metadata"]["depth_um"] is None  # no labels shipped
    # an OTMR folder: frames in label order, the depths with them
    import cv2

    for k, name in enumerate(["b.png", "a.png"]):
        cv2.imwrite(str(tmp_path / name), np.full((20, 30), 40 * (k + 1), np.uint8))
    (tmp_path / "labels.txt").write_text("b.png 0 1.5\na.png 0 2.5\n")
    ((data, kwargs, _),) = read_folder(str(tmp_path))
    assert kwargs["metadata"]["depth_um"] == [1.5, 2.5]
    assert [int(data[i, 0, 0]) for i in range(2)] == [40, 80]
    assert get_reader(str(tmp_path / "labels.txt")) is None


def test_reader_shows_why_it_could_not_read_a_labels_file(tmp_path: Path) -> None:
    """A labels file with a decimal comma was dropped without a word: no depths, no message."""
    import cv2
    from napari.utils.notifications import notification_manager

    for k, name in enumerate(["a.png", "b.png"]):
        cv2.imwrite(str(tmp_path / name), np.full((20, 30), 40 * (k + 1), np.uint8))
    (tmp_path / "labels.txt").write_text("a.png 0 1.5\nb.png 0 2,5\n")
    before = len(notification_manager.records)
    ((data, kwargs, _),) = read_folder(str(tmp_path))
    shown = [n.message for n in notification_manager.records[before:] if n.type == "warning"]
    assert len(shown) == 1 and "\n" not in shown[0]
    assert "labels.txt line 2: depth '2,5' is not a plain number: decimal commas" in shown[0]
    assert kwargs["metadata"]["labels_problem"] == shown[0]
    assert kwargs["metadata"]["depth_um"] is None and data.shape[0] == 2  # the frames still open
    # a folder without a labels file opens with no message
    (tmp_path / "labels.txt").unlink()
    before = len(notification_manager.records)
    ((_, kwargs, _),) = read_folder(str(tmp_path))
    assert (
        len(notification_manager.records) == before and kwargs["metadata"]["labels_problem"] == ""
    )


def test_widget_estimates_the_frames_and_draws_their_grids(
    small_model: SmallModel, qtbot: object, tmp_path: Path
) -> None:
    from napari.components import ViewerModel

    viewer = ViewerModel()
    ((data, kwargs, _),) = read_folder(str(real_frame_paths()[0].parent))
    viewer.add_image(data, name="otmr", metadata=kwargs["metadata"])
    widget = DepthWidget(viewer)
    qtbot.addWidget(widget)  # type: ignore[attr-defined]
    widget.load(small_model.run)
    worker = widget.estimate("otmr")
    with qtbot.waitSignal(worker.finished, timeout=120_000):  # type: ignore[attr-defined]
        pass
    qtbot.waitUntil(lambda: "otmr grid" in viewer.layers, timeout=10_000)  # type: ignore[attr-defined]
    assert widget.progress.value() == 6 and len(widget.results) == 6
    shapes = viewer.layers["otmr grid"]
    first = widget.results[0]
    _, cells = frame_grid(widget.estimator, data[0])  # type: ignore[arg-type]
    np.testing.assert_allclose(first.cells, cells)
    assert first.prediction.found
    # fine cells tile the robot box, which is the estimator's own box mapped to the frame
    np.testing.assert_allclose(first.box, first.prediction.box, atol=2.0)
    # frame 0's fine cells as napari rasterises them: each covers its own pixels
    from napari.layers import Shapes

    n_coarse = 16
    fine = Shapes(shapes.data[n_coarse : n_coarse + 36], shape_type="rectangle")
    labels = fine.to_labels(labels_shape=data.shape[:3])[0]
    for j in range(36):
        r0, c0, r1, c1 = first.cells[j]
        inside = labels[int(r0) + 1 : int(np.ceil(r1)) - 1, int(c0) + 1 : int(np.ceil(c1)) - 1]
        assert inside.size and np.all(inside == j + 1), j
    colours = np.asarray(shapes.edge_color)
    assert np.allclose(colours[n_coarse], [0.0, 1.0, 1.0, 1.0])  # FINE_COLOUR, cyan
    assert FINE_COLOUR == "#00ffff"
    # the plot shows depth against frame: the line's blue is on the canvas
    widget.canvas.draw()
    pixels = np.asarray(widget.canvas.buffer_rgba())
    blue = (np.abs(pixels[..., :3].astype(int) - [31, 119, 180]).sum(-1) < 30).sum()
    assert blue > 50
    # and the CSV has predict's columns and opens again as the boxes
    out = widget.save_csv(tmp_path / "pred.csv")
    with open(out, newline="") as fh:  # type: ignore[arg-type]
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == CSV_COLUMNS and len(table) == 6
    assert table[0]["file"] == real_frame_paths()[0].name
    reader = get_reader(str(out))
    ((boxes, box_kwargs, kind),) = reader(str(out))  # type: ignore[misc]
    assert kind == "shapes" and len(boxes) == 6
    assert box_kwargs["features"]["status"] == [r.prediction.status for r in widget.results]


def _display_command() -> list[str]:
    """How to run a Qt program with a display: directly, or under a virtual X server."""
    if os.environ.get("DISPLAY"):
        return []
    if shutil.which("xvfb-run"):
        return ["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24"]
    pytest.skip("no display and no Xvfb (Debian package xvfb) for a real viewer's screenshot")


def _line_positions(mask: np.ndarray, axis: int, min_pixels: int) -> list[int]:
    """Centres of the runs of rows (axis 1) or columns (axis 0) holding a line of ``mask``."""
    full = np.flatnonzero(mask.sum(axis=axis) >= min_pixels)
    if full.size == 0:
        return []
    runs = np.split(full, np.flatnonzero(np.diff(full) > 1) + 1)
    return [int(r.mean()) for r in runs]


def test_a_real_viewer_shows_the_grid_on_screen(small_model: SmallModel, tmp_path: Path) -> None:
    """The canvas of a real napari viewer (under Xvfb here) shows the adaptive grid:
    toggling the grid layer changes the screenshot by cyan lines of the 6 x 6 fine
    cells and magenta lines of the coarse ones, nothing else."""
    script = Path(__file__).with_name("_napari_screenshot.py")
    out = tmp_path / "shot.npz"
    env = {**os.environ, "QT_QPA_PLATFORM": "xcb"}
    folder = str(real_frame_paths()[0].parent)
    cmd = [*_display_command(), sys.executable, str(script), folder, str(small_model.run), str(out)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    shots = np.load(out)
    on, off = (shots[k][..., :3].astype(int) for k in ("with_grid", "without_grid"))
    changed = np.abs(on - off).sum(-1) > 30
    cyan = changed & (on[..., 0] < 100) & (on[..., 1] > 150) & (on[..., 2] > 150)
    magenta = changed & (on[..., 0] > 150) & (on[..., 1] < 100) & (on[..., 2] > 150)
    yellow = changed & (on[..., 0] > 150) & (on[..., 1] > 150) & (on[..., 2] < 100)
    assert changed.sum() > 500
    # every changed pixel is a line of one of the three layer colours (edges blend a little)
    assert (cyan | magenta | yellow).sum() > 0.8 * changed.sum()
    # the fine cells' inner borders: 5 vertical and 5 horizontal cyan lines, evenly
    # spaced (one may lie under a coarse line drawn over it)
    rows, cols = np.nonzero(cyan)
    height = rows.max() - rows.min()
    width = cols.max() - cols.min()
    vertical = _line_positions(cyan, 0, int(0.5 * height))
    horizontal = _line_positions(cyan, 1, int(0.5 * width))
    assert len(vertical) >= 4 and len(horizontal) >= 4, (vertical, horizontal)
    for lines in (vertical, horizontal):
        gaps = np.diff(lines)
        assert gaps.max() - gaps.min() <= max(3, 0.15 * gaps.mean()), lines
    # the coarse grid reaches beyond the robot box, which the fine grid tiles
    assert magenta.sum() > 0 and np.nonzero(magenta)[1].max() > cols.max()
