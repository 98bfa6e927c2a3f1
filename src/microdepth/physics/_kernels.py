"""The compiled CPU kernel (numba) of the pooled focus measures: one pass per frame.

`microdepth.physics.focus` owns the definitions and the torch implementation, which
is the reference; this kernel computes the same per-cell statistics on the
CPU in one pass over each frame, without the full-frame intermediate maps
that eager torch writes and reads back about forty times. Per frame it
builds the reflect-101 padded frame, the separable Gaussian (rows, then
columns, as in the torch code), and then, row by row, accumulates per
column the |LoG|, Tenengrad, Brenner and the largest squared gradient over
the current row segment, flushing them into the cells when the segment
ends; each pixel also goes into its cell's 256-bin histogram, from which the
entropy and the level moments come when the frame is done. Everything is on
the 0..255 intensity scale.

Compiled once per input dtype on first use and cached on disk by numba. The
kernel releases the GIL, so `pooled_features` spreads chunks of a batch over
``torch.get_num_threads()`` threads (`in_bands`), read at each call.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numba
import numpy as np
import torch

PAD = 5  # Gaussian radius (4) plus the Laplacian / Sobel ring
#: Statistics per cell, in this order, on the 0..255 scale. ``sum`` and
#: ``sum_sq`` are of float input centred on its first pixel (zero for uint8);
#: ``level_sum`` and ``level_sum_sq`` of the 8-bit levels.
STATS = (
    "log_sum",
    "tenengrad_sum",
    "brenner_sum",
    "pixels",
    "brenner_pixels",
    "sum",
    "sum_sq",
    "entropy",
    "level_sum",
    "level_sum_sq",
)

_N_LOG_N: dict[int, np.ndarray] = {}
_SCRATCH = threading.local()


def scratch(name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    """A per-thread array kept between calls (for one shape per name at a time).

    Large fresh arrays come from newly mapped memory, and its first touch
    (the kernel zero-fills each page) costs more here than the arithmetic.
    """
    arrays: dict[str, np.ndarray] | None = getattr(_SCRATCH, "arrays", None)
    if arrays is None:
        arrays = _SCRATCH.arrays = {}
    a = arrays.get(name)
    if a is None or a.shape != shape or a.dtype != dtype:
        a = arrays[name] = np.empty(shape, dtype)
    return a


# name -> (creating process, workers, pool)
_POOLS: dict[str, tuple[int, int, ThreadPoolExecutor]] = {}
_POOL_LOCK = threading.Lock()
_IN_POOL = threading.local()


def _mark_worker() -> None:
    _IN_POOL.yes = True


def thread_pool(
    name: str, workers: int, initializer: Callable[[], None] | None = None
) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads called ``name``.

    Made on first use, and made anew when a call asks for another number of
    workers (the old pool finishes what it was given, then its threads end)
    or comes from a forked child (a data-loading worker), where the parent's
    threads do not exist.
    """
    workers = max(1, int(workers))
    with _POOL_LOCK:
        held = _POOLS.get(name)
        if held is None or held[0] != os.getpid() or held[1] != workers:
            if held is not None and held[0] == os.getpid():
                held[2].shutdown(wait=False)
            pool = ThreadPoolExecutor(
                workers, thread_name_prefix=f"microdepth-{name}", initializer=initializer
            )
            held = _POOLS[name] = (os.getpid(), workers, pool)
        return held[2]


def _pool() -> ThreadPoolExecutor:
    """The worker threads for the kernel's chunks: ``torch.get_num_threads() - 1``
    (at least one) beside the calling thread, read at each call, so that a
    later ``torch.set_num_threads`` is followed."""
    return thread_pool("kernel", torch.get_num_threads() - 1, _mark_worker)


def in_bands(fn: Any, edges: list[int]) -> list[Any]:
    """``[fn(k, edges[k], edges[k + 1]) for each band k]``, the bands on the
    worker threads of `_pool` and the last on this one (serially inside a worker)."""
    calls = [(k, edges[k], edges[k + 1]) for k in range(len(edges) - 1)]
    if len(calls) == 1 or getattr(_IN_POOL, "yes", False):
        return [fn(*c) for c in calls]
    pool = _pool()
    futures = [pool.submit(fn, *c) for c in calls[:-1]]
    last = fn(*calls[-1])
    return [f.result() for f in futures] + [last]


def n_log2_n(n_max: int) -> np.ndarray:
    """Table of ``n * log2(n)`` for n = 0..n_max (0 for n = 0), kept per size."""
    table = _N_LOG_N.get(n_max)
    if table is None:
        n = np.arange(n_max + 1, dtype=np.float64)
        table = n * np.log2(np.maximum(n, 1.0))
        _N_LOG_N.clear()  # one frame size at a time in practice
        _N_LOG_N[n_max] = table
    return table


def _jit(fn: Any = None, *, fast: bool = True, inline: bool = False) -> Any:
    """numba.njit with this module's options; ``fast=False`` keeps IEEE float
    semantics (no reassociation, no fused multiply-add) for bit-exact code;
    ``inline`` puts a small function's body into its callers (numba's IR
    inlining), so that loops calling it can vectorise."""
    if fn is None:
        return lambda f: _jit(f, fast=fast, inline=inline)
    return numba.njit(
        cache=True,
        nogil=True,
        boundscheck=False,
        error_model="numpy",
        inline="always" if inline else "never",
        fastmath={"reassoc", "contract", "nsz", "nnan", "ninf", "arcp"} if fast else False,
    )(fn)


@_jit
def _reflect_any(i: int, n: int) -> int:
    """Reflect-101 index for any offset (repeated reflection for short axes)."""
    if n == 1:
        return 0
    while i < 0 or i >= n:
        i = -i if i < 0 else 2 * n - 2 - i
    return i


@_jit(inline=True)
def _round_half_even(y: Any) -> Any:
    """np.rint of a float32 (OpenCV's cvRound), without branches, so loops vectorise."""
    f = np.floor(y)
    d = y - f
    up = (d > np.float32(0.5)) | ((d == np.float32(0.5)) & ((np.int32(f) & 1) == 1))
    return f + np.float32(up)


@_jit
def _pool_kernel(
    frames: np.ndarray,
    is_u8: bool,
    taps: np.ndarray,
    row_edges: np.ndarray,
    col_edges: np.ndarray,
    block_cell: np.ndarray,
    stats: np.ndarray,
    sq_max: np.ndarray,
    n_log_n: np.ndarray,
    pad: np.ndarray,
    vert: np.ndarray,
    smooth: np.ndarray,
) -> None:
    """Accumulate per-cell statistics of (B, H, W) uint8 (``is_u8``) or float-in-[0, 1] frames.

    stats (B, slots, len(STATS)) float64 and sq_max (B, slots) float32
    (largest Gx^2 + Gy^2) must be zero on entry; ``slots`` is the number of
    cells plus one for blocks that belong to no cell. ``n_log_n`` is
    `n_log2_n` of at least H * W: the entropy of a cell of N pixels whose
    levels occur n_k times is log2 N - sum(n_k log2 n_k) / N. ``pad``
    (H + 10, W + 10), ``vert`` (H + 2, W + 10) and ``smooth`` (H + 2, W + 2)
    float32 are scratch.
    """
    n_frames, h, w = frames.shape
    scale = np.float32(1.0) if is_u8 else np.float32(255.0)
    hp, wp = h + 2 * PAD, w + 2 * PAD
    a_log = np.zeros(w, np.float32)
    a_ten = np.zeros(w, np.float32)
    a_bren = np.zeros(w, np.float32)
    a_max = np.zeros(w, np.float32)
    a_s1 = np.zeros(w, np.float64)  # float input only: centred sum and sum of squares
    a_s2 = np.zeros(w, np.float64)
    lv = np.empty(w, np.int32)
    sq = np.empty(w, np.float32)
    offset = np.empty(w, np.int64)
    t0 = np.float32(taps[4])
    t1 = np.float32(taps[5])
    t2 = np.float32(taps[6])
    t3 = np.float32(taps[7])
    t4 = np.float32(taps[8])
    n_cb = block_cell.shape[2]
    slots = stats.shape[1]
    hist = np.zeros((slots, 256), np.int32)
    hist_flat = hist.reshape(-1)
    for b in range(n_frames):
        f = frames[b]
        for i in range(hp):
            src = _reflect_any(i - PAD, h)
            for j in range(PAD):
                pad[i, j] = np.float32(f[src, PAD - j]) * scale
                pad[i, w + PAD + j] = np.float32(f[src, w - 2 - j]) * scale
            for j in range(w):
                pad[i, j + PAD] = np.float32(f[src, j]) * scale
        # Separable Gaussian, rows then columns; keeps a one-pixel ring, which
        # equals reflect-101 padding of the smoothed frame (symmetric kernel).
        for i in range(h + 2):
            for j in range(wp):
                vert[i, j] = (
                    t0 * pad[i + 4, j]
                    + t1 * (pad[i + 3, j] + pad[i + 5, j])
                    + t2 * (pad[i + 2, j] + pad[i + 6, j])
                    + t3 * (pad[i + 1, j] + pad[i + 7, j])
                    + t4 * (pad[i, j] + pad[i + 8, j])
                )
        for i in range(h + 2):
            for j in range(w + 2):
                smooth[i, j] = (
                    t0 * vert[i, j + 4]
                    + t1 * (vert[i, j + 3] + vert[i, j + 5])
                    + t2 * (vert[i, j + 2] + vert[i, j + 6])
                    + t3 * (vert[i, j + 1] + vert[i, j + 7])
                    + t4 * (vert[i, j] + vert[i, j + 8])
                )
        x0 = np.float64(f[0, 0])
        seg = 0
        while row_edges[b, seg + 1] <= 0:  # skip empty leading row segments
            seg += 1
        seg_start = 0
        seg_end = row_edges[b, seg + 1]
        for r in range(h):
            if r == seg_start:  # column -> histogram offset of its cell in this row segment
                j = 0
                for c in range(w):
                    while c >= col_edges[b, j + 1]:
                        j += 1
                    offset[c] = block_cell[b, seg, j] * 256
            pr = r + PAD
            for c in range(w):
                a_log[c] += abs(
                    smooth[r, c + 1]
                    + smooth[r + 2, c + 1]
                    + smooth[r + 1, c]
                    + smooth[r + 1, c + 2]
                    - np.float32(4.0) * smooth[r + 1, c + 1]
                )
            for c in range(w):
                q = c + PAD - 1
                gx = (
                    (pad[pr - 1, q + 2] - pad[pr - 1, q])
                    + np.float32(2.0) * (pad[pr, q + 2] - pad[pr, q])
                    + (pad[pr + 1, q + 2] - pad[pr + 1, q])
                )
                gy = (
                    pad[pr + 1, q] + np.float32(2.0) * pad[pr + 1, q + 1] + pad[pr + 1, q + 2]
                ) - (pad[pr - 1, q] + np.float32(2.0) * pad[pr - 1, q + 1] + pad[pr - 1, q + 2])
                sq[c] = gx * gx + gy * gy
            for c in range(w):
                a_ten[c] += sq[c]
                a_max[c] = sq[c] if sq[c] > a_max[c] else a_max[c]
            for c in range(w):
                d = pad[pr, c + PAD + 2] - pad[pr, c + PAD]
                a_bren[c] += d * d
            if is_u8:
                for c in range(w):
                    hist_flat[offset[c] + np.int64(f[r, c])] += 1
            else:
                for c in range(w):
                    lv[c] = np.int32(
                        min(
                            max(_round_half_even(pad[pr, c + PAD]), np.float32(0.0)),
                            np.float32(255.0),
                        )
                    )
                    dv = np.float64(f[r, c]) - x0
                    a_s1[c] += dv
                    a_s2[c] += dv * dv
                for c in range(w):
                    hist_flat[offset[c] + lv[c]] += 1
            if r + 1 < seg_end:
                continue
            rows = seg_end - seg_start
            for jj in range(n_cb):  # flush the row segment into the cells of its blocks
                cell = block_cell[b, seg, jj]
                c0 = col_edges[b, jj]
                c1 = col_edges[b, jj + 1]
                cb = max(c0, min(c1, w - 2))
                s_log = 0.0
                s_ten = 0.0
                s_bren = 0.0
                m = np.float32(0.0)
                # unsigned indices: no negative-index wrap, so the sums vectorise
                for c in range(np.uint64(c0), np.uint64(c1)):
                    s_log += a_log[c]
                    s_ten += a_ten[c]
                    m = a_max[c] if a_max[c] > m else m
                for c in range(np.uint64(c0), np.uint64(cb)):
                    s_bren += a_bren[c]
                if not is_u8:  # moments of the float values
                    s1 = 0.0
                    s2 = 0.0
                    for c in range(np.uint64(c0), np.uint64(c1)):
                        s1 += a_s1[c]
                        s2 += a_s2[c]
                    stats[b, cell, 5] += s1
                    stats[b, cell, 6] += s2
                stats[b, cell, 0] += s_log
                stats[b, cell, 1] += s_ten
                stats[b, cell, 2] += s_bren
                stats[b, cell, 3] += rows * (c1 - c0)
                stats[b, cell, 4] += rows * (cb - c0)
                if m > sq_max[b, cell]:
                    sq_max[b, cell] = m
            for c in range(w):
                a_log[c] = 0.0
                a_ten[c] = 0.0
                a_bren[c] = 0.0
                a_s1[c] = 0.0
                a_s2[c] = 0.0
                a_max[c] = 0.0
            # the next non-empty row segment (equal edges make empty ones)
            while seg + 1 < row_edges.shape[1] - 1 and row_edges[b, seg + 1] <= r + 1:
                seg += 1
            seg_start = r + 1
            seg_end = row_edges[b, seg + 1]
        for cell in range(slots):  # entropy and level moments, then a clean histogram
            n_all = 0
            n_bins = 0
            s_nlogn = 0.0
            s_k = 0.0
            s_kk = 0.0
            for k in range(256):
                n = hist[cell, k]
                if n:
                    n_all += n
                    n_bins += 1
                    s_nlogn += n_log_n[n]
                    s_k += np.float64(n) * k
                    s_kk += np.float64(n) * (k * k)
                    hist[cell, k] = 0
            if n_bins > 1:  # one level alone has exactly zero entropy
                stats[b, cell, 7] = np.log2(np.float64(n_all)) - s_nlogn / n_all
            if n_all:
                stats[b, cell, 8] = s_k
                stats[b, cell, 9] = s_kk


@_jit(fast=False)
def _finish_kernel(stats: np.ndarray, sq_max: np.ndarray, is_u8: bool, out: np.ndarray) -> None:
    """The six features (B, cells, 6) float32 from the per-cell statistics."""
    for b in range(out.shape[0]):
        for cell in range(out.shape[1]):
            st = stats[b, cell]
            count = st[3]
            if count == 0:
                for m in range(6):
                    out[b, cell, m] = 0.0
                continue
            if is_u8:  # exact moments of the 8-bit levels
                mean = st[8] / count
                variance = max(st[9] / count - mean * mean, 0.0)
            else:  # moments of the float values, centred on the first pixel
                mean = st[5] / count
                variance = max(st[6] / count - mean * mean, 0.0) * (255.0 * 255.0)
            out[b, cell, 0] = max(st[7], 0.0)
            out[b, cell, 1] = st[0] / count
            out[b, cell, 2] = st[1] / count
            out[b, cell, 3] = st[2] / max(st[4], 1.0)
            out[b, cell, 4] = variance
            out[b, cell, 5] = np.sqrt(np.float64(sq_max[b, cell]))


def pooled_features(
    frames: np.ndarray,
    taps: np.ndarray,
    row_edges: np.ndarray,
    col_edges: np.ndarray,
    block_cell: np.ndarray,
    num_cells: int,
    threads: int | None = None,
) -> np.ndarray:
    """(B, num_cells, 6) float32 focus features, in `microdepth.physics.focus.METRICS` order.

    The per-cell statistics (`_pool_kernel`), then per cell the means, the
    variance, the entropy and the largest gradient (`_finish_kernel`); a cell
    with no pixels gives zeros.

    Measured speed (``benchmarks/bench_physics.py``, 2026-12-17, Intel Xeon
    @ 2.60 GHz, 2 logical CPUs shared with other jobs, one core, 256 frames
    of 224x224, median of 6 runs): the whole physics branch at 646 frames/s
    with this kernel, 144 frames/s with the torch engine (4.9x, the runs'
    ratios 3.9-6.6x); the 52 x 6 features alone 14x.

    Parameters
    ----------
    frames : (B, H, W) uint8, or float32 in [0, 1]
    taps : (9,) float64 Gaussian taps
    row_edges, col_edges, block_cell : int64 arrays of a `microdepth.physics.focus.Partition`
    num_cells : int
    threads : int, optional
        Chunks of the batch run on this many threads (`in_bands`); by
        default ``torch.get_num_threads()``.
    """
    b = frames.shape[0]
    slots = num_cells + 1
    stats = np.zeros((b, slots, len(STATS)), np.float64)
    sq_max = np.zeros((b, slots), np.float32)
    table = n_log2_n(int(frames.shape[1]) * int(frames.shape[2]))
    args = [np.ascontiguousarray(a, np.int64) for a in (row_edges, col_edges, block_cell)]
    frames = np.ascontiguousarray(frames)
    is_u8 = frames.dtype == np.uint8
    if not is_u8 and frames.dtype != np.float32:
        raise TypeError(f"frames: expected uint8 or float32, got {frames.dtype}")
    taps = np.ascontiguousarray(taps, np.float64)
    threads = max(1, min(torch.get_num_threads() if threads is None else threads, b))
    h, w = frames.shape[1:]

    def run(_: int, start: int, stop: int) -> None:  # frames [start, stop), this thread's scratch
        sl = slice(start, stop)
        _pool_kernel(
            frames[sl],
            is_u8,
            taps,
            *(a[sl] for a in args),
            stats[sl],
            sq_max[sl],
            table,
            scratch("pool_pad", (h + 2 * PAD, w + 2 * PAD), np.float32),
            scratch("pool_vert", (h + 2, w + 2 * PAD), np.float32),
            scratch("pool_smooth", (h + 2, w + 2), np.float32),
        )

    in_bands(run, [b * k // threads for k in range(threads + 1)])
    out = np.empty((b, num_cells, 6), np.float32)
    _finish_kernel(stats, sq_max, is_u8, out)
    return out
