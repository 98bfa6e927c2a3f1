"""napari reader: OTMR folders (frames + labels.txt) and microdepth prediction CSVs.

`get_reader` answers napari for a path: a folder of frames (the depths of
its ``labels.txt`` in the layer's metadata when it has one) opens as one
image layer, (N, H, W) or (N, H, W, 3); a CSV with the columns of
``microdepth predict`` (``microdepth.predict.CSV_COLUMNS``, also what
the depth widget saves) opens as a shapes layer of the robot boxes, one per
row on the row's frame, with depth, sigma and status as its features.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from napari.utils.notifications import show_warning

from microdepth._errors import InputError, MicrodepthError
from microdepth.io import list_frames, read_dataset, read_image, stack_frames

__all__ = ["LayerData", "get_reader", "read_folder", "read_predictions"]

#: napari's layer data tuple: (data, keyword arguments, layer type).
LayerData = tuple[Any, dict[str, Any], str]
_BOX = ("box_row0", "box_col0", "box_row1", "box_col1")


def get_reader(path: str | os.PathLike[str] | list[str]) -> Callable[..., list[LayerData]] | None:
    """The reader for ``path``, or None when it is neither a frame folder nor a
    prediction CSV (napari then asks other plugins)."""
    target = Path(path[0] if isinstance(path, list) else path)
    if target.is_dir() and list_frames([target]):
        return read_folder
    if target.suffix.lower() == ".csv" and target.is_file():
        with open(target, newline="") as fh:
            header = next(csv.reader(fh), [])
        if {"depth_um", *_BOX} <= set(header):
            return read_predictions
    return None


def _labelled(folder: Path) -> tuple[list[Path], list[float] | None, str]:
    """(frame files, their depths or None, the labels' problem or "") of a folder.

    A folder without a ``.txt`` has no labels: its frames in name order. One
    whose labels file cannot be read (a depth with a decimal comma, say)
    gives its frames the same way, with the problem in one line naming the
    file and the line.
    """
    if not any(q.suffix.lower() == ".txt" and not q.name.startswith(".") for q in folder.iterdir()):
        return list_frames([folder]), None, ""
    try:
        index = read_dataset(folder)
    except MicrodepthError as exc:
        problems = getattr(exc, "problems", None) or [str(exc)]
        text = f"{folder}: labels not read, frames opened without depths: {'; '.join(problems)}"
        return list_frames([folder]), None, text
    return list(index.paths), [float(d) for d in index.depth_um], ""


def read_folder(path: str | os.PathLike[str] | list[str]) -> list[LayerData]:
    """Frames of a folder as one image layer, in recording order.

    An OTMR folder (frames and a labels file) gives its frames in label order
    and the depths in ``metadata["depth_um"]``; any other folder of frames
    gives them in name order (``depth_um`` None). A labels file that cannot
    be read is shown as a napari warning, one line naming the file and line,
    and kept in ``metadata["labels_problem"]``; the frames still open.
    ``metadata["files"]`` names each frame.
    """
    folder = Path(path[0] if isinstance(path, list) else path)
    files, depths, problem = _labelled(folder)
    if problem:
        show_warning(problem)
    if not files:
        raise InputError(f"{folder}: no frame files to open")
    stack = stack_frames([read_image(p) for p in files], source=folder)
    meta = {"files": [p.name for p in files], "depth_um": depths, "source": str(folder)}
    meta["labels_problem"] = problem
    rgb = stack.ndim == 4 and stack.shape[-1] in (3, 4)
    return [(stack, {"name": folder.name, "metadata": meta, "rgb": rgb}, "image")]


def read_predictions(path: str | os.PathLike[str] | list[str]) -> list[LayerData]:
    """A prediction CSV as a shapes layer: each row's robot box on its frame.

    The frame of a row is its position among the CSV's files (then its
    ``frame`` column within a TIFF stack), so the boxes line up with the
    frames of the folder the CSV was made from, opened by `read_folder`.
    """
    table = Path(path[0] if isinstance(path, list) else path)
    with open(table, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise InputError(f"{table}: no prediction rows")
    order: dict[tuple[str, str], int] = {}
    shapes: list[np.ndarray] = []
    features: dict[str, list[Any]] = {"depth_um": [], "sigma_um": [], "status": [], "file": []}
    for n, row in enumerate(rows, start=2):
        try:
            r0, c0, r1, c1 = (float(row[k]) for k in _BOX)
            depth = float(row["depth_um"]) if row["depth_um"] not in ("", "nan") else math.nan
        except (KeyError, ValueError):
            raise InputError(f"{table}: line {n} has no readable box and depth") from None
        k = order.setdefault((row.get("file", ""), row.get("frame", "0")), len(order))
        shapes.append(np.array([[k, r0, c0], [k, r0, c1], [k, r1, c1], [k, r1, c0]], float))
        sigma = row.get("sigma_um", "")
        features["depth_um"].append(depth)
        features["sigma_um"].append(float(sigma) if sigma not in ("", "nan") else math.nan)
        features["status"].append(row.get("status", ""))
        features["file"].append(row.get("file", ""))
    kwargs = {
        "name": table.stem,
        "shape_type": "rectangle",
        "edge_color": "yellow",
        "face_color": "transparent",
        "edge_width": 2,
        "features": features,
        "text": {"string": "{depth_um:.2f} um {status}", "color": "yellow", "anchor": "upper_left"},
        "metadata": {"source": str(table)},
    }
    return [(shapes, kwargs, "shapes")]
