"""Watch: frames from a source, as they arrive, to filtered depths.

`watch` takes each frame of a `microdepth.live.sources.FrameSource`, runs the
`microdepth.predict.DepthEstimator` on it, passes the depth and its sigma
through a `microdepth.tracking.DepthKalman` and hands on one `LiveRow` per
frame: printed as a line, appended to a CSV (flushed row by row, so a crash
or a Ctrl-C keeps every finished row) and given to a callback.

A frame the estimator refuses (``status`` other than ``ok``) or cannot use
(status ``bad_frame`` with the reason, also for a file the source could not
read) gives the filter no measurement: the filtered depth is then the
prediction from the earlier frames, with its growing sigma. Without a
per-frame ``sigma_um`` the checkpoint's validation RMSE stands in for it.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np

from microdepth._errors import ConfigError, InputError, MicrodepthError
from microdepth._predictions import REFERENCE_COLUMNS
from microdepth.calibration import fallback_sigma
from microdepth.live._estimator import LiveEstimator, LivePrediction, measure
from microdepth.live.sources import (
    FolderSource,
    Frame,
    FrameSource,
    MicroManagerSource,
    MMCoreSource,
    TiffStackSource,
    VideoSource,
    open_source,
    source_kind,
)
from microdepth.predict import DepthEstimator, Streamed, StreamFrame
from microdepth.tracking import DepthKalman

#: Seconds a TIFF stack must stay unchanged before `open_live_source`'s
#: following of it ends (as a folder's default idle timeout).
TIFF_IDLE_TIMEOUT_S = 10.0

#: Columns of the CSV `watch` appends to, in order.
CSV_COLUMNS = (
    "frame",
    "time_s",
    "name",
    "depth_um",
    "sigma_um",
    "status",
    "filtered_depth_um",
    "filtered_sigma_um",
    "latency_ms",
)


@dataclass(frozen=True)
class LiveRow:
    """The result for one frame.

    ``depth_um`` and ``sigma_um`` are the estimator's for this frame alone
    (NaN for a bad frame); ``filtered_*`` the Kalman filter's after it (NaN
    when tracking is off, or before the first good frame). ``latency_ms``
    runs from the frame's arrival to its filtered depth. ``refined_*``,
    ``match_*`` and ``refined``: the estimator's z-stack reference match
    (`microdepth.reference`; NaN and None without a reference).
    """

    frame: int
    time_s: float
    name: str
    depth_um: float
    sigma_um: float
    status: str
    filtered_depth_um: float
    filtered_sigma_um: float
    latency_ms: float
    detail: str = ""
    refined_depth_um: float = math.nan
    refined_sigma_um: float = math.nan
    match_chi2: float = math.nan
    match_r2: float = math.nan
    refined: bool | None = None


RowT = TypeVar("RowT", bound=LiveRow)


@dataclass
class WatchSummary:
    """What `watch` or `lock` did.

    ``n_bad_frames``: every ``bad_frame`` row, a frame the source could not
    read or one the estimator could not use; ``n_bad_files``: those of them the
    source could not read at all (a file that never decoded or stayed empty);
    ``stopped``: why a lock ended early, if it did.
    """

    n_frames: int = 0
    n_ok: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    csv_path: Path | None = None
    interrupted: bool = False
    seconds: float = 0.0
    n_bad_files: int = 0
    n_bad_frames: int = 0
    n_moves: int = 0
    stopped: str = ""


def _fmt(value: float, spec: str) -> str:
    return "" if not math.isfinite(value) else format(value, spec)


def depth_text(depth: float, sigma: float) -> str:
    if math.isfinite(depth) and math.isfinite(sigma):
        return f"{depth:+8.3f} +- {sigma:.3f} um"
    return f"{depth:+8.3f} um" if math.isfinite(depth) else "       - um"


def format_row(row: LiveRow) -> str:
    """One line for a terminal: frame, time, depth +- sigma, status, filtered depth."""
    line = f"{row.frame:6d} {row.time_s:9.3f} s  {depth_text(row.depth_um, row.sigma_um)}  "
    line += f"{row.status:<12}"
    if math.isfinite(row.filtered_depth_um):
        line += f" filtered {row.filtered_depth_um:+8.3f} +- {row.filtered_sigma_um:.3f} um"
    line += f"  {row.latency_ms:6.1f} ms  {row.name}"
    if row.detail:
        line += f"  ({row.detail})"
    return line


def _csv_value(row: object, key: str) -> str | int:
    value = getattr(row, key)
    if isinstance(value, bool) or value is None:
        return "" if value is None else int(value)
    if isinstance(value, float):
        return _fmt(value, ".3f" if key == "latency_ms" else ".6f")
    return value


class CsvAppender:
    """Append rows to a CSV, flushing each; checks an existing file's header."""

    def __init__(self, path: Path, columns: tuple[str, ...] = CSV_COLUMNS) -> None:
        self.path = path
        self.columns = columns
        path.parent.mkdir(parents=True, exist_ok=True)
        fresh = not path.exists() or path.stat().st_size == 0
        if not fresh:
            with open(path, newline="") as fh:
                header = next(csv.reader(fh), [])
            if tuple(header) != columns:
                raise InputError(
                    f"{path}: exists with other columns ({', '.join(header) or 'none'}); "
                    f"expected {', '.join(columns)}: give another --csv file"
                )
        self._fh: IO[str] = open(path, "a", newline="")  # held open across rows
        self._writer = csv.writer(self._fh)
        if fresh:
            self._writer.writerow(columns)
            self._fh.flush()

    def write(self, row: object) -> None:
        self._writer.writerow([_csv_value(row, k) for k in self.columns])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def csv_columns(base: tuple[str, ...], estimator: LiveEstimator) -> tuple[str, ...]:
    """``base`` and, for an estimator with a z-stack reference, `REFERENCE_COLUMNS`."""
    return base + (REFERENCE_COLUMNS if estimator.reference is not None else ())


def warm_frame(size: int = 256) -> np.ndarray:
    """A (size, size) uint8 frame, a robot-like ring on a noisy background: predicted
    once before the first real frame, it compiles and loads the whole path."""
    rows, cols = np.mgrid[:size, :size]
    radius = np.hypot(rows - size / 2.0, cols - size / 2.0)
    ring = np.exp(-((radius - 0.15 * size) ** 2) / (2.0 * (0.03 * size) ** 2))
    noise = np.random.default_rng(0).normal(0.0, 2.0, (size, size))
    return np.clip(80.0 - 45.0 * ring + noise, 0, 255).astype(np.uint8)


def _warm_up(estimator: LiveEstimator) -> None:
    """Predict `warm_frame` once (a refusal still ran the path up to it)."""
    size = estimator.roi_size if estimator.preprocess else estimator.image_size
    try:
        for _ in estimator.stream([StreamFrame(warm_frame(max(int(size), 64)), "warm-up frame")]):
            pass
    except MicrodepthError:
        pass  # a refusal still ran the path up to it


def open_live_source(
    spec: str | os.PathLike[str],
    *,
    fps: float | None = None,
    idle_timeout_s: float | None = None,
    new_only: bool = False,
    give_up_s: float | None = None,
) -> FrameSource:
    """`microdepth.live.sources.open_source` with the command line's options mapped per source.

    ``fps`` sets the frame times of a video or a TIFF stack; ``idle_timeout_s``
    when a folder, Micro-Manager or a growing TIFF stack is given up (0 or
    None: never for a folder or Micro-Manager; a TIFF stack is followed by
    default with the folder's `TIFF_IDLE_TIMEOUT_S`, 0 following it until
    Ctrl-C); ``new_only`` makes a folder skip the files already in it;
    ``give_up_s`` when a folder's file that does not decode is reported as
    bad. An option the source has no use for is a `ConfigError`, so that it
    is not silently ignored.
    """
    probe = os.fspath(spec)
    kind = source_kind(probe)
    options: dict[str, Any] = {}
    if fps is not None:
        if not (math.isfinite(fps) and fps > 0):
            raise ConfigError(f"fps must be a positive number of frames per second, got {fps!r}")
        if kind is VideoSource:
            options["fps"] = fps
        elif kind is TiffStackSource:
            options["interval_s"] = 1.0 / fps
        else:
            raise ConfigError(f"{probe}: --fps applies to a video or a TIFF stack only")
    if kind is TiffStackSource and idle_timeout_s is None:
        idle_timeout_s = TIFF_IDLE_TIMEOUT_S
    if idle_timeout_s is not None:
        if kind not in (FolderSource, MicroManagerSource, MMCoreSource, TiffStackSource):
            raise ConfigError(
                f"{probe}: --idle-timeout applies to a folder, a TIFF stack, mmcore: or mm: only"
            )
        options["idle_timeout_s"] = idle_timeout_s if idle_timeout_s > 0 else None
    if new_only or give_up_s is not None:
        if kind is not FolderSource:
            flag = "--new-only" if new_only else "--give-up"
            raise ConfigError(f"{probe}: {flag} applies to a folder only")
        if new_only:
            options["existing"] = False
        if give_up_s is not None:
            options["give_up_s"] = give_up_s
    return open_source(spec, **options)


def _arrivals(src: FrameSource, arrived: deque[tuple[Frame, float]]) -> Iterator[StreamFrame]:
    """The source's frames for the stream, each noted with its arrival time in
    ``arrived``; times never negative, never back in time."""
    last_t = 0.0
    for frame in src:
        arrived.append((frame, time.perf_counter()))
        last_t = max(float(frame.time_s), last_t)
        yield StreamFrame(frame.image, frame.name, last_t, frame.problem)


def run_rows(
    src: FrameSource,
    estimator: LiveEstimator,
    step: Callable[[Frame, Streamed[LivePrediction], float], RowT],
    summary: WatchSummary,
    *,
    kalman: DepthKalman | None = None,
    writer: CsvAppender | None,
    out: IO[str] | None,
    show: Callable[[RowT], str],
    on_row: Callable[[RowT], None] | None,
    max_frames: int | None,
) -> None:
    """The loop `watch` and `lock` share: the source's frames one at a time through
    the estimator's stream (filtered by ``kalman`` when given), ``step`` each into a
    row, then write, print and hand on the row; Ctrl-C ends it cleanly."""
    handlers: list[Callable[[RowT], None]] = [writer.write] if writer is not None else []
    if on_row is not None:
        handlers.append(on_row)
    if out is not None:
        handlers.insert(1, lambda row: print(show(row), file=out, flush=True))
    start = time.perf_counter()
    arrived: deque[tuple[Frame, float]] = deque()
    results = estimator.stream(_arrivals(src, arrived), batch_size=1, kalman=kalman)
    try:
        with src:
            for streamed in results:
                frame, t_arrived = arrived.popleft()
                row = step(frame, streamed, t_arrived)
                summary.n_frames += 1
                summary.n_ok += row.status == "ok"
                summary.n_bad_files += bool(frame.problem)
                summary.n_bad_frames += row.status == "bad_frame"
                summary.statuses[row.status] = summary.statuses.get(row.status, 0) + 1
                for handle in handlers:
                    handle(row)
                if summary.stopped or summary.n_frames >= (max_frames or math.inf):
                    break
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        results.close()  # stops reading the source
        if writer is not None:
            writer.close()
        summary.seconds = time.perf_counter() - start


def start_live(
    source: FrameSource | str | os.PathLike[str],
    estimator: LiveEstimator | str | os.PathLike[str],
    device: str,
    max_frames: int | None,
    log: IO[str] | None,
    label: str | None,
) -> tuple[FrameSource, LiveEstimator]:
    """The source and the estimator, loaded and warmed up; the ready line on ``log``."""
    est: LiveEstimator = (
        DepthEstimator.from_checkpoint(estimator, device=device)
        if isinstance(estimator, str | os.PathLike)
        else estimator
    )
    if max_frames is not None and int(max_frames) < 1:
        raise ConfigError(f"max_frames must be at least 1, got {max_frames!r}")
    src = source if isinstance(source, FrameSource) else open_source(source)
    if log is not None and isinstance(src, FolderSource) and src.on_note is None:
        src.on_note = lambda text: print(text, file=log, flush=True)
    _warm_up(est)
    if log is not None:
        spec = type(src).__name__ if isinstance(source, FrameSource) else os.fspath(source)
        what = label or spec
        print(f"watching {what} (model {est.meta.model.name}, ready)", file=log, flush=True)
    return src, est


def watch(
    source: FrameSource | str | os.PathLike[str],
    estimator: LiveEstimator | str | os.PathLike[str],
    *,
    track: bool = True,
    kalman: DepthKalman | None = None,
    csv_path: str | os.PathLike[str] | None = None,
    out: IO[str] | None = None,
    on_row: Callable[[LiveRow], None] | None = None,
    max_frames: int | None = None,
    device: str = "auto",
    log: IO[str] | None = None,
    label: str | None = None,
) -> WatchSummary:
    """Estimate and filter the depth of every frame of a source as it arrives.

    Parameters
    ----------
    source : FrameSource or str or path
        A source, or a spec for `microdepth.live.sources.open_source`.
    estimator : DepthEstimator or str or path
        A loaded estimator or a checkpoint; warmed up on `warm_frame` first.
    track : bool
        Run the Kalman filter; False leaves the ``filtered_*`` fields NaN.
    kalman : DepthKalman, optional
        The filter (default ``DepthKalman()``). One without a
        ``measurement_sigma_um`` is given the checkpoint's validation RMSE,
        used for frames whose prediction has no sigma.
    csv_path : path, optional
        CSV to append one row per frame to (`CSV_COLUMNS`, and `REFERENCE_COLUMNS`
        when the estimator has a reference; the header is written to a new file
        and checked on an existing one).
    out : text stream, optional
        Where to print one line per frame (`format_row`).
    on_row : callable, optional
        Called with each `LiveRow`.
    max_frames : int, optional
        Stop after this many frames.
    device : str
        For loading a checkpoint.
    log, label : text stream, str, optional
        Where to print ``watching LABEL (model NAME, ready)`` once the model is
        warm, before the first frame is read (LABEL: default the spec).

    Returns
    -------
    WatchSummary
        Counts per status and of unreadable files; ``interrupted`` after a
        Ctrl-C, which ends the watch cleanly with every row so far written.
    """
    src, est = start_live(source, estimator, device, max_frames, log, label)
    if track and kalman is None:
        kalman = DepthKalman(measurement_sigma_um=fallback_sigma(est.meta.uncertainty))
    if track and kalman is not None and kalman.measurement_sigma_um is None:
        kalman.measurement_sigma_um = fallback_sigma(est.meta.uncertainty)
    columns = csv_columns(CSV_COLUMNS, est)
    writer = CsvAppender(Path(csv_path), columns) if csv_path is not None else None
    summary = WatchSummary(csv_path=writer.path if writer else None)

    def step(frame: Frame, out: Streamed[LivePrediction], arrived: float) -> LiveRow:
        depth, sigma, status, detail, match = measure(out)
        t = float(out.frame.time_s or 0.0)  # the source's, never negative nor back in time
        latency = (time.perf_counter() - arrived) * 1e3
        return LiveRow(
            frame.index, t, frame.name, depth, sigma, status, out.filtered_depth_um,
            out.filtered_sigma_um, latency, detail, *match,
        )  # fmt: skip

    run_rows(
        src, est, step, summary, kalman=kalman if track else None, writer=writer, out=out,
        show=format_row, on_row=on_row, max_frames=max_frames,
    )  # fmt: skip
    return summary


# --------------------------------------------------------------------------- focus lock
