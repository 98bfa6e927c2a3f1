"""The six focus measures, as per-pixel maps and pooled per cell, batched in torch.

Every measure is computed on the whole frame once and pooled over the cells of
a *partition*, so cell borders see their real neighbours and the same code
serves one frame in a control loop and a batch of hundreds in training, on
CPU and CUDA alike. There is no Python loop over images or cells.

A partition splits each frame into rectangular *blocks* by sorted row edges
``(B, R + 1)`` and column edges ``(B, C + 1)``; ``block_cell`` ``(B, R, C)``
names the cell each block belongs to (``num_cells`` for none). Grids
(`microdepth.physics.grids`) build partitions from cell boxes; `whole_frame_partition`
gives the one-cell partition. Sums are pooled per block through integral
images, maxima and histograms through one scatter over the pixels.

Definitions (docs/design.md): intensities in [0, 255] (a float frame in [0, 1] is
scaled by 255); borders reflected without repeating the edge pixel (OpenCV's
reflect-101); Gaussian 9 taps, sigma 1, normalised; Laplacian the 5-point
stencil; Sobel 3x3. The Gaussian's taps come from
`microdepth.physics.gaussian.gaussian_taps` (also this module's name).

==============  ==============================================  =====================
name            per-pixel map                                   pooled per cell
==============  ==============================================  =====================
entropy         -                                               -sum p log2 p, 256 bins
log             Laplacian of the Gaussian-smoothed frame        mean of |response|
tenengrad       Gx^2 + Gy^2                                     mean
brenner         (I[r, c+2] - I[r, c])^2, c < W - 2              mean over defined px
gray_variance   -                                               population variance
max_gradient    sqrt(Gx^2 + Gy^2)                               max
==============  ==============================================  =====================
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from microdepth.physics import _kernels
from microdepth.physics.gaussian import gaussian_taps as gaussian_taps
from microdepth.physics.gaussian import separable_filter as separable_filter

#: Metric names in feature order (the last axis of every feature tensor).
METRICS = ("entropy", "log", "tenengrad", "brenner", "gray_variance", "max_gradient")
NUM_METRICS = len(METRICS)

_GAUSS_SIGMA = 1.0
_GAUSS_RADIUS = 4
_PAD = _GAUSS_RADIUS + 1  # Gaussian radius plus one for the Laplacian / Sobel ring
_SCALE = 255.0
#: The smoothing's taps, float64: as Python floats for the torch code, as an array for the kernel.
_TAP_VALUES: list[float] = gaussian_taps(_GAUSS_SIGMA, _GAUSS_RADIUS).tolist()
_TAPS = np.array(_TAP_VALUES, np.float64)
_TAPS.flags.writeable = False


class FocusMaps(NamedTuple):
    """Per-pixel maps on the [0, 1] intensity scale, each (B, H, W).

    ``brenner`` has its last two columns zero (undefined there); multiply by
    255 (``log``, ``gradient``) or 255**2 (``tenengrad``, ``brenner``) for the
    docs/design.md scale.
    """

    log: torch.Tensor
    tenengrad: torch.Tensor
    brenner: torch.Tensor
    gradient: torch.Tensor


class Partition(NamedTuple):
    """Cells of each frame as unions of rectangular blocks.

    row_edges : (B, R + 1) int64, non-decreasing, first 0, last H.
    col_edges : (B, C + 1) int64, non-decreasing, first 0, last W.
    block_cell : (B, R, C) int64, cell index of each block, ``num_cells`` for none.
    num_cells : int
    """

    row_edges: torch.Tensor
    col_edges: torch.Tensor
    block_cell: torch.Tensor
    num_cells: int


def as_float_frames(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Normalise input frames to a (B, H, W) float32 tensor in [0, 1].

    Accepts (B, H, W) or (B, 1, H, W) uint8 (scaled by 1/255) or float (taken
    as [0, 1]) arrays or tensors.
    """
    t = check_frames(frames)
    if t.dtype == torch.uint8:
        return t.to(torch.float32).mul_(1.0 / 255.0)
    if not t.is_floating_point():
        raise TypeError(f"frames: expected uint8 or float, got {t.dtype}")
    return t.to(torch.float32)


def check_frames(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """(B, H, W) view of (B, H, W) or (B, 1, H, W) frames, shape checked, dtype kept."""
    t = torch.from_numpy(np.ascontiguousarray(frames)) if isinstance(frames, np.ndarray) else frames
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"frames: expected a torch.Tensor or numpy.ndarray, got {type(frames)}")
    if t.ndim == 4:
        if t.shape[1] != 1:
            raise ValueError(
                f"frames: expected (B, 1, H, W) with one channel, got {tuple(t.shape)}"
            )
        t = t[:, 0]
    if t.ndim != 3:
        raise ValueError(
            f"frames: expected (B, H, W) or (B, 1, H, W), got {t.ndim}-D shape {tuple(t.shape)}"
        )
    if t.shape[-2] < 2 or t.shape[-1] < 3:
        raise ValueError(f"frames: need frames of at least 2x3 pixels, got {tuple(t.shape[-2:])}")
    return t


def focus_maps(frames: torch.Tensor) -> FocusMaps:
    """Per-pixel maps of the LoG, Tenengrad, Brenner and gradient-magnitude measures.

    Computed on the 0..255 scale in float32 with the operations in the order
    of the compiled kernel (`microdepth.physics._kernels`), so that the two agree to
    the last bits before the maps are brought back to the [0, 1] scale: the
    LoG cancels most of the smoothed intensity, and a different rounding of
    the smoothed frame would show in it. Out-of-place operations only, so a
    traced or exported graph records every step.

    Parameters
    ----------
    frames : (B, H, W) float32 tensor in [0, 1]

    Returns
    -------
    FocusMaps of four (B, H, W) tensors on the [0, 1] scale.
    """
    h, w = frames.shape[1:]
    if h <= _PAD or w <= _PAD:
        raise ValueError(f"frames: need more than {_PAD} pixels per side, got {(h, w)}")
    p = F.pad(frames[:, None] * _SCALE, (_PAD, _PAD, _PAD, _PAD), mode="reflect")[:, 0]
    t = _TAP_VALUES
    r = _GAUSS_RADIUS
    # Separable Gaussian over the padded frame; the result keeps a one-pixel
    # ring, which equals reflect-101 padding of the smoothed frame because the
    # kernel is symmetric. Rows first: slices along rows are contiguous blocks.
    vert = p[:, r : h + r + 2] * t[r]
    for k in range(1, r + 1):
        vert = vert + (p[:, r - k : h + r + 2 - k] + p[:, r + k : h + r + 2 + k]) * t[r + k]
    smooth = vert[:, :, r : w + r + 2] * t[r]
    for k in range(1, r + 1):
        side = vert[:, :, r - k : w + r + 2 - k] + vert[:, :, r + k : w + r + 2 + k]
        smooth = smooth + side * t[r + k]
    centre = smooth[:, 1:-1, 1:-1]
    lap = smooth[:, :-2, 1:-1] + smooth[:, 2:, 1:-1] + smooth[:, 1:-1, :-2] + smooth[:, 1:-1, 2:]
    lap = (lap - centre * 4.0).abs()

    q = p[:, r : h + r + 2, r : w + r + 2]  # frame with a one-pixel reflect-101 ring
    dcol = q[:, :, 2:] - q[:, :, :-2]
    gx = dcol[:, :-2] + dcol[:, 1:-1] * 2.0 + dcol[:, 2:]
    srow = q[:, :, :-2] + q[:, :, 1:-1] * 2.0 + q[:, :, 2:]
    gy = srow[:, 2:] - srow[:, :-2]
    ten = gx * gx + gy * gy
    diff = q[:, 1:-1, 3:-1] - q[:, 1:-1, 1:-3]  # I[r, c+2] - I[r, c] for c < W - 2
    brenner = F.pad(diff * diff, (0, 2))
    scale2 = _SCALE * _SCALE
    return FocusMaps(lap / _SCALE, ten / scale2, brenner / scale2, ten.sqrt() / _SCALE)


def whole_frame_partition(
    batch: int, height: int, width: int, device: torch.device | str = "cpu"
) -> Partition:
    """The one-cell partition: every pixel in cell 0."""
    rows = torch.tensor([0, height], dtype=torch.int64, device=device).expand(batch, 2)
    cols = torch.tensor([0, width], dtype=torch.int64, device=device).expand(batch, 2)
    cell = torch.zeros((batch, 1, 1), dtype=torch.int64, device=device)
    return Partition(rows, cols, cell, 1)


def _segment_index(edges: torch.Tensor, length: int) -> torch.Tensor:
    """(B, length) index of the segment [edges[k], edges[k+1]) holding each position."""
    pos = torch.arange(length, device=edges.device)
    return (pos[None, :, None] >= edges[:, None, 1:-1]).sum(-1)


def _row_segments(
    maps: torch.Tensor, flat_rows: torch.Tensor, n_segments: int, reduce: str
) -> torch.Tensor:
    """Reduce (B, H, W) maps over row segments: (B, S, W).

    ``flat_rows`` (B * H,) holds ``b * S + segment`` per row, so one
    vectorised index operation serves the whole batch.
    """
    b, h, w = maps.shape
    src = maps.reshape(b * h, w)
    out = maps.new_zeros((b * n_segments, w))
    if reduce == "sum":
        out.index_add_(0, flat_rows, src)
    else:
        with warnings.catch_warnings():  # flagged beta, stable in use here
            warnings.filterwarnings("ignore", message="index_reduce")
            out.index_reduce_(0, flat_rows, src, "amax", include_self=True)
    return out.view(b, n_segments, w)


def _col_sums(per_row: torch.Tensor, col_edges: torch.Tensor) -> torch.Tensor:
    """Sum (B, M, R, W) over column segments: (B, M, R, C) (small tensors, float64)."""
    b, m, r, _ = per_row.shape
    cols = F.pad(per_row.to(torch.float64).cumsum(dim=3), (1, 0))
    idx = col_edges[:, None, None, :].expand(b, m, r, col_edges.shape[1])
    at = cols.gather(3, idx)
    return at[..., 1:] - at[..., :-1]


def tracing() -> bool:
    """True while torch traces or exports a model (its graph needs torch operations)."""
    return bool(torch.jit.is_tracing() or torch.onnx.is_in_onnx_export())


#: Implementations `focus_features` can run on.
ENGINES = ("auto", "torch", "fused")

#: Frames per chunk on the CPU: small enough that a chunk's maps stay in cache.
CPU_CHUNK = 4


def focus_features(
    frames: torch.Tensor | np.ndarray,
    partition: Partition | None = None,
    *,
    engine: str = "auto",
) -> torch.Tensor:
    """The six focus measures pooled over the cells of a partition.

    Parameters
    ----------
    frames : (B, H, W) or (B, 1, H, W) uint8 or float-in-[0, 1] tensor or array
    partition : Partition, optional
        Cells to pool over; the whole frame (one cell) when omitted.
    engine : {"auto", "torch", "fused"}
        ``"torch"`` runs the batched torch code on the frames' device;
        ``"fused"`` the one-pass compiled CPU kernel (`microdepth.physics._kernels`);
        ``"auto"`` takes the kernel for CPU input, torch otherwise (and while
        a model is traced or exported to ONNX). Both give the same features
        (to float rounding).

    Returns
    -------
    (B, N, 6) float32 tensor, metrics in `METRICS` order, on the docs/design.md
    scale (intensities 0..255). A cell with no pixels gives zeros.

    Examples
    --------
    >>> f = focus_features(torch.full((1, 32, 32), 0.5))
    >>> f.shape, float(f.abs().max())
    (torch.Size([1, 1, 6]), 0.0)
    """
    raw = (
        frames
        if isinstance(frames, torch.Tensor)
        else torch.from_numpy(np.ascontiguousarray(frames))
    )
    if raw.ndim == 4:
        raw = raw[:, 0] if raw.shape[1] == 1 else raw
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {ENGINES}, got {engine!r}")
    fused = engine == "fused" or (engine == "auto" and raw.device.type == "cpu" and not tracing())
    if fused and raw.device.type != "cpu":
        raise ValueError(f"engine='fused' runs on the CPU; frames are on {raw.device}")
    levels = raw if raw.dtype == torch.uint8 else None
    # uint8 frames go to the kernel as they are; everything else as float32 in [0, 1]
    x = check_frames(raw) if fused and levels is not None else as_float_frames(raw)
    b, h, w = x.shape
    if partition is None:
        partition = whole_frame_partition(b, h, w, x.device)
    if partition.row_edges.shape[0] != b or partition.block_cell.shape[0] != b:
        raise ValueError(f"partition: built for {partition.row_edges.shape[0]} frames, got {b}")
    if fused:
        return _fused_features(x, partition)
    chunk = b if x.device.type != "cpu" else CPU_CHUNK
    if b <= chunk:
        return _focus_features(x, levels, partition)
    parts = []
    for start in range(0, b, chunk):
        sl = slice(start, start + chunk)
        sub = Partition(
            partition.row_edges[sl],
            partition.col_edges[sl],
            partition.block_cell[sl],
            partition.num_cells,
        )
        parts.append(_focus_features(x[sl], None if levels is None else levels[sl], sub))
    return torch.cat(parts)


def _block_areas(row_edges: torch.Tensor, col_edges: torch.Tensor, width: int) -> torch.Tensor:
    """Pixel counts of each block, ``(B, 2, R * C)`` float64: all its pixels, and
    those whose Brenner difference is defined (two columns to the right inside
    a frame ``width`` wide). ``row_edges`` (B, R + 1), ``col_edges`` (B, C + 1)."""
    b = row_edges.shape[0]
    heights = (row_edges[:, 1:] - row_edges[:, :-1]).to(torch.float64)  # (B, R)
    widths = (col_edges[:, 1:] - col_edges[:, :-1]).to(torch.float64)  # (B, C)
    last = width - 2
    defined = (col_edges[:, 1:].clamp(max=last) - col_edges[:, :-1].clamp(max=last)).to(
        torch.float64
    )
    areas = (heights[:, :, None] * widths[:, None, :], heights[:, :, None] * defined[:, None, :])
    return torch.stack([a.reshape(b, -1) for a in areas], dim=1)


class _Blocks(NamedTuple):
    """Where each pixel and block of a batch goes, for pooling: a `Partition` on a device.

    ``rseg`` (B, H) and ``cseg`` (B, W): the row and column block of each
    pixel; ``flat_rows`` (B * H,): ``frame * R + row block`` of each row;
    ``flat_cells`` (B * R * C,): ``frame * slots + cell`` of each block,
    frame-major, where ``slots = num_cells + 1`` (the last slot collects the
    blocks of no cell).
    """

    row_edges: torch.Tensor
    col_edges: torch.Tensor
    rseg: torch.Tensor
    cseg: torch.Tensor
    flat_rows: torch.Tensor
    flat_cells: torch.Tensor
    n_rb: int
    n_cb: int
    slots: int
    n_cells: int


def _blocks(partition: Partition, shape: tuple[int, int, int], dev: torch.device) -> _Blocks:
    """The `_Blocks` of a partition of (B, H, W) frames ``shape``, on ``dev``."""
    b, h, w = shape
    row_edges = partition.row_edges.to(dev)
    col_edges = partition.col_edges.to(dev)
    block_cell = partition.block_cell.to(dev)
    n_rb, n_cb = block_cell.shape[1], block_cell.shape[2]
    slots = partition.num_cells + 1
    frame_ids = torch.arange(b, device=dev)[:, None]
    rseg = _segment_index(row_edges, h)  # (B, H)
    cseg = _segment_index(col_edges, w)  # (B, W)
    flat_rows = (rseg + frame_ids * n_rb).reshape(-1)
    flat_cells = (block_cell.reshape(b, n_rb * n_cb) + frame_ids * slots).reshape(-1)
    return _Blocks(
        row_edges, col_edges, rseg, cseg, flat_rows, flat_cells, n_rb, n_cb, slots, slots - 1
    )


def _cell_histograms(lv: torch.Tensor, blk: _Blocks) -> torch.Tensor:
    """Normalised 256-bin histograms of each cell, ``(B, n_cells, 256)`` float64.

    ``lv`` (B, H, W) int32 gray levels 0-255. One histogram per block (a
    single bincount), then summed into cells.
    """
    b = lv.shape[0]
    n_rb, n_cb = blk.n_rb, blk.n_cb
    frame_ids = torch.arange(b, device=lv.device)[:, None]
    row_off = ((frame_ids * n_rb + blk.rseg) * (n_cb * 256)).to(torch.int32)  # (B, H)
    col_off = (blk.cseg * 256).to(torch.int32)  # (B, W)
    bins = (row_off[:, :, None] + col_off[:, None, :]).add_(lv)
    block_hist = torch.bincount(bins.reshape(-1), minlength=b * n_rb * n_cb * 256)
    block_hist = block_hist.view(b * n_rb * n_cb, 256).to(torch.float64)
    hist = block_hist.new_zeros((b * blk.slots, 256)).index_add_(0, blk.flat_cells, block_hist)
    hist = hist.view(b, blk.slots, 256)[:, : blk.n_cells]
    return hist / hist.sum(-1, keepdim=True).clamp(min=1.0)


def _cell_sums(
    maps: FocusMaps, x: torch.Tensor, levels: torch.Tensor | None, blk: _Blocks
) -> torch.Tensor:
    """Per-cell sums, ``(B, n_cells, K)`` float64: of the LoG, Tenengrad and
    Brenner maps, (for float frames) of the centred intensity and its square,
    then the cell's pixel count and its count of defined Brenner pixels.

    Rows through one vectorised index_add per map, columns on the small
    per-row-block result. The gray-level moments come exactly from the
    histograms when the frames are 8-bit; otherwise the intensity is centred
    on the first pixel and summed in float64 so the variance keeps its digits
    and a constant frame gives exactly zero.
    """
    b, _, w = x.shape
    n_rb, n_cb = blk.n_rb, blk.n_cb
    summed = [maps.log, maps.tenengrad, maps.brenner]
    per_row = [_row_segments(m, blk.flat_rows, n_rb, "sum").to(torch.float64) for m in summed]
    if levels is None:
        centred = (x - x[:, :1, :1]).to(torch.float64)
        per_row += [
            _row_segments(m, blk.flat_rows, n_rb, "sum") for m in (centred, centred * centred)
        ]
    n_sums = len(per_row)
    sums = _col_sums(torch.stack(per_row, dim=1), blk.col_edges)  # (B, n_sums, R, C)
    per_block = torch.cat(
        (sums.reshape(b, n_sums, n_rb * n_cb), _block_areas(blk.row_edges, blk.col_edges, w)), 1
    )
    per_cell = per_block.new_zeros((b * blk.slots, n_sums + 2))
    per_cell.index_add_(0, blk.flat_cells, per_block.transpose(1, 2).reshape(-1, n_sums + 2))
    return per_cell.view(b, blk.slots, n_sums + 2)[:, : blk.n_cells]


def _cell_maxima(gradient: torch.Tensor, blk: _Blocks) -> torch.Tensor:
    """Maximum of a (B, H, W) map over each cell, ``(B, n_cells)``: rows as in
    `_cell_sums`, then the small per-row-block maxima to blocks and cells."""
    b, _, w = gradient.shape
    row_max = _row_segments(gradient, blk.flat_rows, blk.n_rb, "amax")  # (B, R, W)
    block_max = row_max.new_zeros((b, blk.n_rb, blk.n_cb))
    block_max.scatter_reduce_(2, blk.cseg[:, None, :].expand(b, blk.n_rb, w), row_max, "amax")
    cell_max = block_max.new_zeros((b * blk.slots,))
    cell_max.scatter_reduce_(0, blk.flat_cells, block_max.reshape(-1), "amax")
    return cell_max.view(b, blk.slots)[:, : blk.n_cells]


def _focus_features(
    x: torch.Tensor, levels: torch.Tensor | None, partition: Partition
) -> torch.Tensor:
    """`focus_features` in torch of (B, H, W) float32 frames in [0, 1] (``levels``:
    the same frames' uint8 values, when they were 8-bit): (B, N, 6) float32."""
    b, h, w = x.shape
    blk = _blocks(partition, (b, h, w), x.device)
    maps = focus_maps(x)
    per_cell = _cell_sums(maps, x, levels, blk)
    s_log, s_ten, s_bren = per_cell[..., 0], per_cell[..., 1], per_cell[..., 2]
    count, count_b = per_cell[..., -2], per_cell[..., -1]
    safe = count.clamp(min=1.0)
    cell_max = _cell_maxima(maps.gradient, blk)

    if levels is None:
        lv = torch.round(x * _SCALE).clamp_(0, 255).to(torch.int32)
    else:
        lv = levels.reshape(b, h, w).to(torch.int32)
    prob = _cell_histograms(lv, blk)
    entropy = -(prob * torch.log2(torch.where(prob > 0, prob, torch.ones_like(prob)))).sum(-1)

    if levels is None:
        mean_i = per_cell[..., 3] / safe
        variance = (per_cell[..., 4] / safe - mean_i * mean_i).clamp(min=0.0)
    else:  # exact moments of the 8-bit values, on the [0, 1] scale
        v = torch.arange(256, dtype=torch.float64, device=x.device) / _SCALE
        mean_i = prob @ v
        variance = (prob @ (v * v) - mean_i * mean_i).clamp(min=0.0)

    scale2 = _SCALE * _SCALE
    features = torch.stack(
        (
            entropy,
            s_log / safe * _SCALE,
            s_ten / safe * scale2,
            s_bren / count_b.clamp(min=1.0) * scale2,
            variance * scale2,
            cell_max.to(torch.float64) * _SCALE,
        ),
        dim=-1,
    )
    return features.masked_fill((count == 0)[..., None], 0.0).to(torch.float32)


def _fused_features(x: torch.Tensor, partition: Partition) -> torch.Tensor:
    """`focus_features` through the compiled one-pass CPU kernel."""
    h, w = x.shape[1:]
    if h <= _PAD or w <= _PAD:
        raise ValueError(f"frames: need more than {_PAD} pixels per side, got {(h, w)}")
    features = _kernels.pooled_features(
        x.detach().contiguous().numpy(),
        _TAPS,
        partition.row_edges.cpu().numpy(),
        partition.col_edges.cpu().numpy(),
        partition.block_cell.cpu().numpy(),
        partition.num_cells,
    )
    return torch.from_numpy(features)
