"""Screenshot of a real napari viewer with the depth widget's layers, for tests/test_napari.py.

Run as a script in its own process (the Qt platform is chosen once per
process): ``python _napari_screenshot.py FOLDER RUN OUT.npz``. It opens the
frames of FOLDER with the plugin's reader, estimates them with the widget
and the checkpoint RUN, and saves two canvas screenshots of frame 0, with
and without the grid layer, as ``with_grid`` and ``without_grid``.
"""

from __future__ import annotations

import sys

import napari
import numpy as np
from qtpy.QtCore import QEventLoop, QTimer

from microdepth.napari._reader import read_folder
from microdepth.napari._widget import DepthWidget


def main(folder: str, run: str, out: str) -> None:
    viewer = napari.Viewer(show=True)
    ((data, kwargs, _),) = read_folder(folder)
    viewer.add_image(data, name="frames", metadata=kwargs["metadata"])
    widget = DepthWidget(viewer)
    viewer.window.add_dock_widget(widget)
    widget.load(run)
    loop = QEventLoop()
    worker = widget.estimate("frames")
    worker.finished.connect(loop.quit)
    QTimer.singleShot(300_000, loop.quit)  # never hang a test run
    loop.exec_()
    while "frames grid" not in viewer.layers:  # added when the worker's signal is handled
        loop.processEvents()
    viewer.dims.set_point(0, 0)
    viewer.reset_view()
    with_grid = viewer.screenshot(canvas_only=True, flash=False)
    viewer.layers["frames grid"].visible = False
    without_grid = viewer.screenshot(canvas_only=True, flash=False)
    np.savez(out, with_grid=with_grid, without_grid=without_grid)
    viewer.close()


if __name__ == "__main__":
    main(*sys.argv[1:4])
