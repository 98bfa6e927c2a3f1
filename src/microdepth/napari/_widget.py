"""napari widget: the depth of every frame of an image layer, its robot box and grid.

`DepthWidget` loads a checkpoint (`microdepth.predict.DepthEstimator`),
estimates every frame of the chosen image layer (one frame, a time series or
a z-stack: the leading axis is the frame index) through
`DepthEstimator.stream` on a worker thread (napari's ``thread_worker``) with
a progress bar (a frame that cannot be used gets status ``error`` and the
others go on), then adds a shapes layer with each
frame's robot box and adaptive grid (`microdepth.physics.grids.adaptive_grid` on the
network image, mapped back to the frame through the ROI the preprocessing
cut: a cell edge at network pixel ``x`` lies at ``roi0 + x * roi_side /
image_size`` in the frame), plots depth +- sigma and status against the
frame index in a matplotlib canvas docked in the widget, and saves the
predictions as a CSV in the layout of ``microdepth predict`` (which the
reader opens again).
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.figure import Figure
from napari.layers import Image
from napari.qt.threading import thread_worker
from qtpy.QtWidgets import (
    QComboBox,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QProgressBar,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from microdepth._errors import InputError, MicrodepthError
from microdepth.io import write_csv
from microdepth.physics.grids import adaptive_grid
from microdepth.predict import CSV_COLUMNS, DepthEstimator, FramePrediction

__all__ = ["DepthWidget", "FrameResult", "frame_grid", "frames_of"]

#: Edge colours of the shapes layer: the robot box, the fine cells, the coarse cells.
BOX_COLOUR, FINE_COLOUR, COARSE_COLOUR = "#ffd700", "#00ffff", "#ff00ff"
#: Number of fine cells of the adaptive grid (6 x 6); the coarse ones follow.
_FINE = 36


@dataclass(frozen=True)
class FrameResult:
    """One frame's prediction and its grid in frame pixels.

    ``cells`` is (52, 4) float64 (row0, col0, row1, col1): the 36 fine cells,
    then the 16 coarse ones; ``box`` the expanded robot box they tile.
    """

    index: int
    prediction: FramePrediction
    box: tuple[float, float, float, float]
    cells: np.ndarray


def frames_of(data: Any, rgb: bool) -> list[np.ndarray]:
    """The frames of an image layer's data: (H, W) is one frame, (N, H, W) N frames
    (RGB layers: one more trailing axis); anything else is an `InputError`."""
    arr = np.asarray(data)
    ndim = arr.ndim - (1 if rgb else 0)
    if ndim == 2:
        return [arr]
    if ndim == 3:
        return list(arr)
    raise InputError(f"image layer of shape {arr.shape}: expected (H, W) or (N, H, W) frames")


def frame_grid(
    estimator: DepthEstimator, frame: np.ndarray
) -> tuple[tuple[float, float, float, float], np.ndarray]:
    """The robot box and adaptive grid of the network image, in frame pixels.

    The grid is built on the image the model sees (``estimator.prepare``);
    each edge is mapped back through the ROI: ``roi0 + x * roi_side / S``.
    """
    image, (r0, c0, r1, c1) = estimator.prepare(frame)
    grid = adaptive_grid(image)
    size = image.shape[0]
    scale = np.array([(r1 - r0) / size, (c1 - c0) / size] * 2)
    offset = np.array([r0, c0, r0, c0], float)
    cells = offset + np.asarray(grid.cells, float) * scale
    box = offset + np.asarray(grid.box, float) * scale
    return (float(box[0]), float(box[1]), float(box[2]), float(box[3])), cells


def _rectangle(k: int | None, cell: Sequence[float]) -> np.ndarray:
    r0, c0, r1, c1 = cell
    corners = np.array([[r0, c0], [r0, c1], [r1, c1], [r1, c0]], float)
    return corners if k is None else np.column_stack([np.full(4, float(k)), corners])


class DepthWidget(QWidget):
    """Estimate the depth of every frame of an image layer; show boxes, grids and a plot.

    Parameters
    ----------
    napari_viewer : napari.viewer.Viewer
        The viewer (a ``ViewerModel`` is enough: only its layers are used).
    """

    def __init__(self, napari_viewer: Any) -> None:
        super().__init__()
        self.viewer = napari_viewer
        self.estimator: DepthEstimator | None = None
        self.results: list[FrameResult] = []
        self.worker: Any = None
        self._files: list[str] = []
        self.checkpoint = QLineEdit()
        self.checkpoint.setPlaceholderText("run folder or .safetensors")
        load = QPushButton("Load")
        load.clicked.connect(self._on_load)
        self.layer_box = QComboBox()
        self.run_button = QPushButton("Estimate every frame")
        self.run_button.clicked.connect(lambda: self.estimate())
        self.progress = QProgressBar()
        self.save_button = QPushButton("Save CSV")
        self.save_button.clicked.connect(self._on_save)
        self.message = QLabel("")
        self.figure = Figure(figsize=(4, 2.6), tight_layout=True)
        self.canvas = FigureCanvasQTAgg(self.figure)
        row = QHBoxLayout()
        row.addWidget(self.checkpoint)
        row.addWidget(load)
        layout = QVBoxLayout(self)
        for item in (row, self.layer_box, self.run_button, self.progress, self.canvas):
            layout.addLayout(item) if isinstance(item, QHBoxLayout) else layout.addWidget(item)
        layout.addWidget(self.save_button)
        layout.addWidget(self.message)
        self.viewer.layers.events.inserted.connect(self._refresh_layers)
        self.viewer.layers.events.removed.connect(self._refresh_layers)
        self._refresh_layers()

    def _on_load(self) -> None:
        self.load()

    def _on_save(self) -> None:
        self.save_csv()

    def _refresh_layers(self, *_: Any) -> None:
        names = [layer.name for layer in self.viewer.layers if isinstance(layer, Image)]
        current = self.layer_box.currentText()
        self.layer_box.clear()
        self.layer_box.addItems(names)
        if current in names:
            self.layer_box.setCurrentText(current)

    def load(self, path: str | os.PathLike[str] | None = None) -> DepthEstimator:
        """Load a checkpoint (default: the one typed in the widget)."""
        text = os.fspath(path) if path is not None else self.checkpoint.text().strip()
        self.checkpoint.setText(text)
        self.estimator = DepthEstimator.from_checkpoint(text)
        name = self.estimator.meta.model.name
        self.message.setText(f"loaded {name} from {Path(text).name}")
        return self.estimator

    def estimate(self, layer_name: str | None = None) -> Any:
        """Start estimating every frame of an image layer on a worker thread.

        Returns the napari worker; `results` fills as frames are done, and the
        layers and the plot appear when it finishes.
        """
        if self.estimator is None:
            self.load()
        name = layer_name or self.layer_box.currentText()
        layer = self.viewer.layers[name]
        frames = frames_of(layer.data, bool(getattr(layer, "rgb", False)))
        files = (layer.metadata or {}).get("files") or []
        self._files = [str(f) for f in files] if len(files) == len(frames) else []
        self.results = []
        self.progress.setRange(0, len(frames))
        self.progress.setValue(0)
        estimator = self.estimator
        assert estimator is not None  # loaded above

        @thread_worker
        def work() -> Iterator[FrameResult]:
            for out in estimator.stream(frames, batch_size=1):
                pred = out.prediction or FramePrediction.unusable(out.problem)
                try:
                    box, cells = frame_grid(estimator, frames[out.index])
                except MicrodepthError:
                    box, cells = (0.0, 0.0, 0.0, 0.0), np.zeros((0, 4))
                yield FrameResult(out.index, pred, box, cells)

        self.worker = work()
        self.worker.yielded.connect(self._one_done)
        self.worker.finished.connect(lambda: self._all_done(name, len(frames)))
        self.worker.errored.connect(lambda exc: self.message.setText(f"error: {exc}"))
        self.run_button.setEnabled(False)
        self.worker.start()
        return self.worker

    def _one_done(self, result: FrameResult) -> None:
        self.results.append(result)
        self.progress.setValue(len(self.results))

    def _all_done(self, image_name: str, n_frames: int) -> None:
        self.run_button.setEnabled(True)
        self.add_layers(image_name, stacked=n_frames > 1)
        self.plot()
        ok = sum(r.prediction.ok for r in self.results)
        self.message.setText(f"{len(self.results)} frame(s), {ok} ok")

    def add_layers(self, image_name: str, *, stacked: bool) -> Any:
        """Add (or replace) the shapes layer of robot boxes and grids: coarse cells
        first, fine cells above them, the box on top."""
        shapes, colours, widths = [], [], []
        for r in self.results:
            k = r.index if stacked else None
            order = [*range(_FINE, len(r.cells)), *range(min(_FINE, len(r.cells)))]
            for j in order:
                shapes.append(_rectangle(k, r.cells[j]))
                colours.append(FINE_COLOUR if j < _FINE else COARSE_COLOUR)
                widths.append(1.0)
            if r.prediction.found:
                shapes.append(_rectangle(k, r.box))
                colours.append(BOX_COLOUR)
                widths.append(2.0)
        name = f"{image_name} grid"
        if name in self.viewer.layers:
            self.viewer.layers.remove(name)
        return self.viewer.add_shapes(
            shapes, shape_type="rectangle", edge_color=colours, edge_width=widths,
            face_color="transparent", name=name,
        )  # fmt: skip

    def plot(self) -> None:
        """Depth +- sigma against the frame index; refused frames in red with their status."""
        self.figure.clear()
        ax = self.figure.add_subplot(1, 1, 1)
        index = np.array([r.index for r in self.results])
        depth = np.array([r.prediction.depth_um for r in self.results])
        sigma = np.array([r.prediction.sigma_um for r in self.results])
        ok = np.array([r.prediction.ok for r in self.results], bool)
        ax.errorbar(index[ok], depth[ok], yerr=sigma[ok], fmt="o-", color="tab:blue",
                    ms=3, lw=1, label="ok")  # fmt: skip
        if (~ok).any():
            ax.errorbar(index[~ok], depth[~ok], yerr=sigma[~ok], fmt="x", color="tab:red",
                        label="refused")  # fmt: skip
            for k in np.flatnonzero(~ok):
                status = self.results[k].prediction.status
                ax.annotate(status, (index[k], depth[k]), fontsize=7, color="tab:red")
        ax.set_xlabel("frame")
        ax.set_ylabel("depth (um)")
        ax.legend(fontsize=7)
        self.canvas.draw()

    def save_csv(self, path: str | os.PathLike[str] | None = None) -> Path | None:
        """Write the predictions in the layout of ``microdepth predict``."""
        if path is None:
            path, _ = QFileDialog.getSaveFileName(self, "Save predictions", "", "CSV (*.csv)")
            if not path:
                return None
        rows = []
        for r in self.results:
            p = r.prediction
            name = self._files[r.index] if self._files else f"frame{r.index}"
            rows.append([name, 0, p.depth_um, p.sigma_um, p.status,
                         int(p.found), *p.box])  # fmt: skip
        out = write_csv(path, CSV_COLUMNS, rows)
        self.message.setText(f"saved {len(rows)} row(s) to {out}")
        return out
