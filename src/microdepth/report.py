"""Figures and written reports: what people would rather look at than read.

matplotlib runs on the non-interactive Agg backend, so figures are written
to PNG files on machines without a screen.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["grid_overlay_for_file", "plot_grid_overlay"]

FINE_COLOUR = "#00e5ff"
COARSE_COLOUR = "#ffb000"
BOX_COLOUR = "#ff2d55"


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_grid_overlay(
    frame: np.ndarray,
    cells: np.ndarray,
    box: tuple[int, int, int, int],
    path: str | os.PathLike[str],
    *,
    num_fine: int = 36,
    found: bool = True,
    title: str | None = None,
) -> Path:
    """Draw the robot box and the grid cells over a frame (the paper's Fig. 4).

    Parameters
    ----------
    frame : (H, W) array, gray
    cells : (N, 4) cell boxes (row0, col0, row1, col1); the first
        ``num_fine`` are fine cells (drawn in cyan), the rest coarse (amber)
    box : robot box, drawn in red
    path : output PNG
    found : whether the robot was found (said in the title when not)

    Returns
    -------
    The path written.
    """
    plt = _pyplot()
    from matplotlib.patches import Rectangle

    h, w = frame.shape
    fig, ax = plt.subplots(figsize=(5, 5 * h / w), dpi=150)
    ax.imshow(frame, cmap="gray", interpolation="nearest")
    for k, (r0, c0, r1, c1) in enumerate(np.asarray(cells)):
        fine = k < num_fine
        ax.add_patch(
            Rectangle(
                (c0 - 0.5, r0 - 0.5),
                c1 - c0,
                r1 - r0,
                fill=False,
                lw=0.6 if fine else 1.0,
                ec=FINE_COLOUR if fine else COARSE_COLOUR,
                ls="-" if fine else "--",
            )
        )
    r0, c0, r1, c1 = box
    ax.add_patch(
        Rectangle((c0 - 0.5, r0 - 0.5), c1 - c0, r1 - r0, fill=False, lw=1.6, ec=BOX_COLOUR)
    )
    label = title or ""
    if not found:
        label = (label + "  " if label else "") + "(no robot found: whole frame)"
    ax.set_title(label, fontsize=8)
    ax.set_axis_off()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight", pad_inches=0.02)
    plt.close(fig)
    return out


def grid_overlay_for_file(
    path: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    grid: str = "adaptive",
    preprocess: bool = True,
) -> tuple[Path, bool]:
    """Read a frame file, build its grid and draw the overlay.

    With ``preprocess`` the frame goes through the preprocessing chain first
    (robot-centred ROI, 224x224), as the model sees it.

    Returns
    -------
    (path written, whether the robot was found)
    """
    from microdepth.grids import adaptive_grid, parse_grid, uniform_cells
    from microdepth.io import read_frame
    from microdepth.preprocess import preprocess_frame

    frame = read_frame(path)
    if preprocess:
        frame = preprocess_frame(frame, source=path).image
    spec = parse_grid(grid)
    h, w = frame.shape
    if spec.kind == "adaptive":
        g = adaptive_grid(frame, fine=spec.fine, coarse=spec.coarse)
        cells, box, found, n_fine = g.cells, g.box, g.found, spec.fine**2
    else:
        cells, box, found, n_fine = uniform_cells((h, w), spec.n), (0, 0, h, w), True, spec.n**2
    title = f"{Path(path).name}  grid {spec.name}"
    return plot_grid_overlay(
        frame, cells, box, out, num_fine=n_fine, found=found, title=title
    ), found
