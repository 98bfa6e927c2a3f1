"""The napari plugin: a reader for OTMR folders and prediction CSVs, and a depth widget.

Installed with ``pip install 'microdepth[napari]'`` (napari's npe2 manifest,
``napari.yaml``, is found through the ``napari.manifest`` entry point).
`microdepth.napari._reader.get_reader` opens a folder of frames (with its
``labels.txt`` depths when there is one) as an image stack, and a CSV written
by ``microdepth predict`` (or by the widget) as the robot boxes;
`microdepth.napari._widget.DepthWidget` estimates every frame of an image
layer off the GUI thread, adds the robot boxes and adaptive grids as a
shapes layer and plots depth +- sigma and status against the frame index.
The napari and Qt imports stay inside those two modules.
"""
