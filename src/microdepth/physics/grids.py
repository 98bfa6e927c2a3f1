"""Robot localisation and the grids that focus measures are pooled on (paper, section II-B).

Grids are lists of cell boxes ``(row0, col0, row1, col1)``, half-open, in
pixels. Where cells overlap, a pixel is pooled into the first cell (in slot
order) that contains it. Two grids are built in:

``adaptive``
    ``fine x fine`` cells (default 6x6) on the robot's bounding box, then
    ``coarse x coarse`` cells (default 4x4) on the whole frame; the coarse
    cells therefore hold only background pixels, and a coarse cell that lies
    entirely inside the box has no pixels (its features are zero). 52 slots
    in a fixed order: fine cells row-major, then coarse cells row-major.
``uniform:N``
    ``N x N`` equal cells over the frame, row-major.

For pooling, grids are turned into a `microdepth.physics.focus.Partition` (blocks
between the sorted cell edges), which is how the focus measures see them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from microdepth._errors import ConfigError
from microdepth.physics.focus import Partition
from microdepth.physics.threshold import (
    LOCALISATION,
    LocalisationSettings,
    Threshold,
    rough_look,
    scale_box,
)

__all__ = [
    "AdaptiveGrid",
    "GridSpec",
    "Localisation",
    "adaptive_grid",
    "grid_partition",
    "localise",
    "parse_grid",
    "partition_from_cells",
    "uniform_cells",
]

_GRID_RE = re.compile(r"^(adaptive)(?::(\d+)x(\d+))?$|^uniform:(\d+)$")


@dataclass(frozen=True)
class GridSpec:
    """A grid by name: ``adaptive`` (fine/coarse sizes) or ``uniform`` (n)."""

    kind: str
    n: int = 0
    fine: int = 6
    coarse: int = 4

    @property
    def num_cells(self) -> int:
        if self.kind == "uniform":
            return self.n * self.n
        return self.fine * self.fine + self.coarse * self.coarse

    @property
    def name(self) -> str:
        if self.kind == "uniform":
            return f"uniform:{self.n}"
        if (self.fine, self.coarse) == (6, 4):
            return "adaptive"
        return f"adaptive:{self.fine}x{self.coarse}"


def parse_grid(grid: str | GridSpec) -> GridSpec:
    """Parse ``"adaptive"``, ``"adaptive:FxC"`` or ``"uniform:N"`` into a GridSpec.

    Examples
    --------
    >>> parse_grid("uniform:4").num_cells
    16
    >>> parse_grid("adaptive").num_cells
    52
    """
    if isinstance(grid, GridSpec):
        return grid
    m = _GRID_RE.match(str(grid).strip())
    if m is None:
        raise ConfigError(
            "grid: expected 'adaptive', 'adaptive:FxC' (fine x coarse) or 'uniform:N', "
            f"got {grid!r}"
        )
    if m.group(4) is not None:
        n = int(m.group(4))
        if n < 1:
            raise ConfigError(f"grid: uniform:N needs N >= 1, got {grid!r}")
        return GridSpec("uniform", n=n)
    fine = int(m.group(2)) if m.group(2) else 6
    coarse = int(m.group(3)) if m.group(3) else 4
    if fine < 1 or coarse < 1:
        raise ConfigError(f"grid: adaptive sizes must be >= 1, got {grid!r}")
    return GridSpec("adaptive", fine=fine, coarse=coarse)


@dataclass(frozen=True)
class Localisation:
    """Where the robot is in one frame.

    box : (row0, col0, row1, col1), the largest contour's bounding box
        expanded about its centre and clipped to the frame; the whole frame
        when nothing was found
    found : False when no robot stood out of the background
    contour_box : the bounding box before expansion (None when not found)
    threshold : the Otsu level on |I - background| in DN
    """

    box: tuple[int, int, int, int]
    found: bool
    contour_box: tuple[int, int, int, int] | None
    threshold: float


def localise(
    frame: np.ndarray,
    *,
    expand: float = 1.2,
    blur_sigma: float = LOCALISATION.blur_sigma,
    close_px: int = LOCALISATION.close_px,
    min_area_fraction: float = LOCALISATION.min_area_fraction,
    low_fraction: float = 0.4,
    working_size: int = LOCALISATION.working_size,
) -> Localisation:
    """Find the robot: Gaussian blur, Otsu on the deviation from the background, largest contour.

    The defaults of ``blur_sigma``, ``close_px``, ``min_area_fraction`` and
    ``working_size`` are those of `microdepth.physics.threshold.LOCALISATION`;
    ``blur_sigma`` and ``close_px`` are scaled to the working size
    (`microdepth.physics.threshold.LocalisationSettings`).

    Parameters
    ----------
    frame : (H, W) float in [0, 1] or uint8
    expand : float
        Factor by which the bounding box grows about its centre (1.2 in the paper).
    blur_sigma : float
        Gaussian blur before thresholding, in pixels.
    close_px : int
        Side of the morphological closing that joins the robot's parts (its
        balls, body and halos are separated by thin rings of background level).
    min_area_fraction : float
        The largest contour must cover at least this fraction of the frame.
    low_fraction : float
        Hysteresis: regions above this fraction of the Otsu level (and above
        the noise) that touch the Otsu mask join it, so the faint outer
        fringes of the halos belong to the robot.
    working_size : int
        Frames larger than this are shrunk by an integer factor (area
        averaging) before thresholding; the box is scaled back.

    Returns
    -------
    Localisation
    """
    arr = np.asarray(frame)
    if arr.ndim != 2:
        raise ValueError(f"frame: expected one (H, W) frame, got shape {arr.shape}")
    settings = LocalisationSettings(blur_sigma, close_px, min_area_fraction, working_size)
    h, w = arr.shape
    whole = (0, 0, h, w)
    # The box needs no pixel precision: work at about 128 px, which also
    # averages the noise down (and is several times faster).
    thr, f = rough_look(arr, settings)
    close_px = settings.closing_at(f)
    if not thr.significant:
        return Localisation(whole, False, None, thr.level)
    mask = _hysteresis(thr, low_fraction)
    if close_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        mask = cv2.morphologyEx(
            mask, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0
        )
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return Localisation(whole, False, None, thr.level)
    largest = max(contours, key=cv2.contourArea)
    if cv2.contourArea(largest) < settings.min_area_fraction * mask.size:
        return Localisation(whole, False, None, thr.level)
    c0, r0, bw, bh = cv2.boundingRect(largest)
    contour_box = scale_box((r0, c0, r0 + bh, c0 + bw), f, mask.shape, (h, w))
    return Localisation(expand_box(contour_box, expand, (h, w)), True, contour_box, thr.level)


def _hysteresis(thr: Threshold, low_fraction: float) -> np.ndarray:
    """Grow the Otsu mask into connected regions above a lower threshold."""
    if low_fraction >= 1.0:
        return thr.mask
    low = max(low_fraction * thr.level, 3.0 * thr.noise, 2.0)
    return hysteresis(thr.deviation, thr.mask, math.ceil(low))  # deviation >= low, integer DN


def hysteresis(deviation: np.ndarray, strong: np.ndarray, low: int) -> np.ndarray:
    """The 8-connected regions of ``deviation >= low`` that hold a pixel of ``strong``.

    ``deviation`` and ``strong`` (non-zero on the strong pixels) are (H, W)
    uint8; returns a (H, W) uint8 mask, 255 on the regions (a strong pixel
    below ``low`` belongs to none). OpenCV labels the components of
    ``deviation >= low``; those a strong pixel falls in are kept.
    """
    # OpenCV's 8-bit threshold is a strict '>'.
    _, weak = cv2.threshold(deviation, low - 1, 255, cv2.THRESH_BINARY)
    n, labels = cv2.connectedComponents(weak, connectivity=8, ltype=cv2.CV_16U)
    # Components of the weak mask that hold a pixel of the strong one.
    touched = cv2.calcHist([labels], [0], strong, [n], [0, n]).ravel()
    keep = np.where(touched > 0, np.uint8(255), np.uint8(0))
    keep[0] = 0
    if n <= 256:
        table = np.zeros(256, np.uint8)
        table[:n] = keep
        return cv2.LUT(labels.astype(np.uint8), table)
    return keep[np.asarray(labels, np.intp)]


def expand_box(
    box: tuple[int, int, int, int], factor: float, shape: tuple[int, int]
) -> tuple[int, int, int, int]:
    """Grow a box by ``factor`` about its centre and clip it to a frame of ``shape``."""
    r0, c0, r1, c1 = box
    cr, cc = (r0 + r1) / 2.0, (c0 + c1) / 2.0
    hh, hw = (r1 - r0) * factor / 2.0, (c1 - c0) * factor / 2.0
    return (
        max(0, int(np.floor(cr - hh))),
        max(0, int(np.floor(cc - hw))),
        min(shape[0], int(np.ceil(cr + hh))),
        min(shape[1], int(np.ceil(cc + hw))),
    )


def _split(start: int, stop: int, n: int) -> np.ndarray:
    """n + 1 integer edges splitting [start, stop) into n near-equal parts."""
    return np.floor(start + (stop - start) * np.arange(n + 1) / n + 0.5).astype(np.int64)


def _tile(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Cells of the tiling given by row and column edges, row-major, (n_r * n_c, 4)."""
    grid_r, grid_c = np.meshgrid(np.arange(len(rows) - 1), np.arange(len(cols) - 1), indexing="ij")
    rr, cc = grid_r.ravel(), grid_c.ravel()
    return np.stack((rows[rr], cols[cc], rows[rr + 1], cols[cc + 1]), axis=1)


def uniform_cells(shape: tuple[int, int], n: int) -> np.ndarray:
    """(n * n, 4) cells of an n x n uniform grid over a frame of ``shape``."""
    return _tile(_split(0, shape[0], n), _split(0, shape[1], n))


@dataclass(frozen=True)
class AdaptiveGrid:
    """The adaptive grid of one frame.

    box : (row0, col0, row1, col1), the expanded robot box the fine cells tile
    cells : (fine**2 + coarse**2, 4) int64, fine cells then coarse cells
    found : False when the robot was not found and the box is the whole frame
    """

    box: tuple[int, int, int, int]
    cells: np.ndarray
    found: bool


def adaptive_cells(
    box: tuple[int, int, int, int], shape: tuple[int, int], fine: int = 6, coarse: int = 4
) -> np.ndarray:
    """Cells of the adaptive grid for a robot box: fine on the box, then coarse on the frame."""
    r0, c0, r1, c1 = box
    fine_cells = _tile(_split(r0, r1, fine), _split(c0, c1, fine))
    return np.concatenate((fine_cells, uniform_cells(shape, coarse)))


def adaptive_grid(
    frame: np.ndarray, *, fine: int = 6, coarse: int = 4, expand: float = 1.2
) -> AdaptiveGrid:
    """Localise the robot in one (H, W) frame and build its adaptive grid.

    Examples
    --------
    >>> g = adaptive_grid(np.full((64, 64), 0.3, np.float32))
    >>> g.found, g.box, g.cells.shape
    (False, (0, 0, 64, 64), (52, 4))
    """
    loc = localise(frame, expand=expand)
    shape = (int(np.shape(frame)[0]), int(np.shape(frame)[1]))
    return AdaptiveGrid(loc.box, adaptive_cells(loc.box, shape, fine, coarse), loc.found)


def _as_long(values: np.ndarray | torch.Tensor, device: torch.device | str) -> torch.Tensor:
    if isinstance(values, torch.Tensor):
        return values.to(device=device, dtype=torch.int64)
    arr = np.asarray(values)
    if arr.dtype == np.int64 and arr.flags.c_contiguous and str(device) == "cpu":
        return torch.from_numpy(arr)  # no copy
    return torch.as_tensor(np.array(values, dtype=np.int64), device=device)


def grid_partition(
    spec: GridSpec | str,
    shape: tuple[int, int],
    boxes: np.ndarray | torch.Tensor | None = None,
    *,
    batch: int | None = None,
    device: torch.device | str = "cpu",
) -> Partition:
    """Partition of a batch of frames for a grid, built from the robot boxes directly.

    Parameters
    ----------
    spec : GridSpec or str
    shape : (H, W)
    boxes : (B, 4) robot boxes, needed for the adaptive grid
    batch : int, for uniform grids when ``boxes`` is not given
    device : torch device of the result

    Returns
    -------
    Partition equivalent to ``partition_from_cells`` of the grid's cells,
    built without comparing cells against each other.
    """
    spec = parse_grid(spec)
    h, w = shape
    if spec.kind == "uniform":
        if batch is None:
            if boxes is None:
                raise ValueError("grid_partition: give boxes or batch for a uniform grid")
            batch = len(boxes)
        n = spec.n
        rows = _as_long(_split(0, h, n), device).expand(batch, n + 1)
        cols = _as_long(_split(0, w, n), device).expand(batch, n + 1)
        cell = torch.arange(n * n, device=device).view(1, n, n).expand(batch, n, n)
        return Partition(rows, cols, cell, n * n)
    if boxes is None:
        raise ValueError("grid_partition: the adaptive grid needs the robot boxes (B, 4)")
    return _adaptive_partition(spec, shape, boxes, device)


def _split_t(start: torch.Tensor, stop: torch.Tensor, n: int) -> torch.Tensor:
    """Torch twin of `_split` for a batch: starts and stops (..., ) -> (..., n + 1) edges."""
    k = torch.arange(n + 1, device=start.device, dtype=torch.float64) / n
    span = (stop - start).to(torch.float64)
    return torch.floor(start[..., None] + span[..., None] * k + 0.5).to(torch.int64)


def _adaptive_partition(
    spec: GridSpec,
    shape: tuple[int, int],
    boxes: np.ndarray | torch.Tensor,
    device: torch.device | str,
) -> Partition:
    """The adaptive partition in batched torch operations (rows and columns
    side by side), which also serve traced and exported models (the boxes
    stay an input of the graph) and boxes on an accelerator."""
    h, w = shape
    bx = _as_long(boxes, device)
    if bx.ndim != 2 or bx.shape[1] != 4:
        raise ValueError(f"boxes: expected (B, 4) robot boxes, got shape {tuple(bx.shape)}")
    b = bx.shape[0]
    fine, coarse = spec.fine, spec.coarse
    lo, hi = bx[:, :2], bx[:, 2:]  # (B, 2): the box's first and past-the-end row, column
    f_edges = _split_t(lo, hi, fine)  # (B, 2, fine + 1)
    c_edges = _as_long(np.stack((_split(0, h, coarse), _split(0, w, coarse))), device)
    c_edges = c_edges.expand(b, 2, coarse + 1)
    edges = torch.sort(torch.cat((f_edges, c_edges), 2), dim=2).values  # (B, 2, n + 1)
    start = edges[:, :, :-1]  # first row (column) of each block

    def bins(edges: torch.Tensor) -> torch.Tensor:  # the segment of ``edges`` each start is in
        return (start[..., None] >= edges[:, :, None, 1:-1]).sum(-1)

    inside = (start >= lo[:, :, None]) & (start < hi[:, :, None])  # (B, 2, n)
    f_bin, c_bin = bins(f_edges), bins(c_edges)
    fine_id = f_bin[:, 0, :, None] * fine + f_bin[:, 1, None, :]
    coarse_id = fine * fine + c_bin[:, 0, :, None] * coarse + c_bin[:, 1, None, :]
    cell = torch.where(inside[:, 0, :, None] & inside[:, 1, None, :], fine_id, coarse_id)
    return Partition(edges[:, 0].contiguous(), edges[:, 1].contiguous(), cell, spec.num_cells)


def partition_from_cells(
    cells: np.ndarray | torch.Tensor, shape: tuple[int, int], *, device: torch.device | str = "cpu"
) -> Partition:
    """Partition for arbitrary cell boxes (B, N, 4) or (N, 4).

    Each pixel is pooled into the first cell that holds it.

    General but heavier than `grid_partition` (it compares every block with
    every cell); pixels in no cell are pooled nowhere.
    """
    c = _as_long(cells, device)
    if c.ndim == 2:
        c = c[None]
    if c.ndim != 3 or c.shape[-1] != 4:
        raise ValueError(f"cells: expected (B, N, 4) or (N, 4) boxes, got shape {tuple(c.shape)}")
    b, n, _ = c.shape
    h, w = shape
    lo = torch.zeros((b, 1), dtype=torch.int64, device=device)
    rows = torch.sort(
        torch.cat((lo, c[:, :, [0, 2]].reshape(b, -1).clamp(0, h), lo + h), 1), 1
    ).values
    cols = torch.sort(
        torch.cat((lo, c[:, :, [1, 3]].reshape(b, -1).clamp(0, w), lo + w), 1), 1
    ).values
    rs, cs = rows[:, :-1], cols[:, :-1]
    in_r = (rs[:, None, :] >= c[:, :, 0:1]) & (rs[:, None, :] < c[:, :, 2:3])  # (B, N, R)
    in_c = (cs[:, None, :] >= c[:, :, 1:2]) & (cs[:, None, :] < c[:, :, 3:4])  # (B, N, C)
    inside = in_r[:, :, :, None] & in_c[:, :, None, :]  # (B, N, R, C)
    first = torch.where(
        inside.any(1), inside.to(torch.int8).argmax(1), torch.full_like(rs[:, :1, None], n)
    )
    return Partition(rows, cols, first.expand(b, rs.shape[1], cs.shape[1]).contiguous(), n)
