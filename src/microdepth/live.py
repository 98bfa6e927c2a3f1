"""Live depth: frames from a source, as they arrive, to filtered depths.

`watch` takes each frame of a `microdepth.sources.FrameSource`, runs the
`microdepth.predict.DepthEstimator` on it, passes the depth and its sigma
through a `microdepth.tracking.DepthKalman` and hands on one `LiveRow` per
frame: printed as a line, appended to a CSV (flushed row by row, so a crash
or a Ctrl-C keeps every finished row) and given to a callback.

A frame the estimator refuses (``status`` other than ``ok``: no robot, two
robots, cut by the edge, out of the trained range) or cannot use (a bad
frame) gives the filter no measurement: the filtered depth is then the
prediction from the earlier frames, with its growing sigma.

When the estimator reports no per-frame ``sigma_um``, the model's validation
RMSE from its checkpoint stands in for it (the same for every frame).
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from microdepth._errors import ConfigError, InputError, MicrodepthError
from microdepth.sources import (
    FolderSource,
    Frame,
    FrameSource,
    MicroManagerSource,
    TiffStackSource,
    VideoSource,
    open_source,
)
from microdepth.tracking import DepthKalman

__all__ = ["CSV_COLUMNS", "LiveRow", "WatchSummary", "format_row", "open_live_source", "watch"]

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
    runs from the frame's arrival to its filtered depth.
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


@dataclass
class WatchSummary:
    """What `watch` did."""

    n_frames: int = 0
    n_ok: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    csv_path: Path | None = None
    interrupted: bool = False
    seconds: float = 0.0


def _fmt(value: float, spec: str) -> str:
    return "" if not math.isfinite(value) else format(value, spec)


def format_row(row: LiveRow) -> str:
    """One line for a terminal: frame, time, depth +- sigma, status, filtered depth."""
    depth = (
        f"{row.depth_um:+8.3f} +- {row.sigma_um:.3f} um"
        if math.isfinite(row.depth_um) and math.isfinite(row.sigma_um)
        else f"{row.depth_um:+8.3f} um"
        if math.isfinite(row.depth_um)
        else "       - um"
    )
    line = f"{row.frame:6d} {row.time_s:9.3f} s  {depth}  {row.status:<12}"
    if math.isfinite(row.filtered_depth_um):
        line += f" filtered {row.filtered_depth_um:+8.3f} +- {row.filtered_sigma_um:.3f} um"
    line += f"  {row.latency_ms:6.1f} ms  {row.name}"
    if row.detail:
        line += f"  ({row.detail})"
    return line


def _csv_value(row: LiveRow, key: str) -> str | int:
    value = getattr(row, key)
    if key in ("depth_um", "sigma_um", "filtered_depth_um", "filtered_sigma_um"):
        return _fmt(value, ".6f")
    if key == "time_s":
        return f"{value:.6f}"
    if key == "latency_ms":
        return f"{value:.3f}"
    return value


class _CsvAppender:
    """Append rows to a CSV, flushing each; checks an existing file's header."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        fresh = not path.exists() or path.stat().st_size == 0
        if not fresh:
            with open(path, newline="") as fh:
                header = next(csv.reader(fh), [])
            if tuple(header) != CSV_COLUMNS:
                raise InputError(
                    f"{path}: exists with other columns ({', '.join(header) or 'none'}); "
                    f"expected {', '.join(CSV_COLUMNS)}: give another --csv file"
                )
        self._fh: IO[str] = open(path, "a", newline="")  # held open across rows
        self._writer = csv.writer(self._fh)
        if fresh:
            self._writer.writerow(CSV_COLUMNS)
            self._fh.flush()

    def write(self, row: LiveRow) -> None:
        self._writer.writerow([_csv_value(row, k) for k in CSV_COLUMNS])
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def _measure(estimator: Any, frame: Frame) -> tuple[float, float, str, str]:
    """(depth, sigma, status, detail) of one frame; NaN depth for a frame that cannot be used."""
    try:
        pred = estimator.predict_detailed([frame.image])[0]
    except MicrodepthError as exc:
        problem = getattr(exc, "problem", None) or str(exc)
        return math.nan, math.nan, "bad_frame", str(problem)
    depth = float(pred.depth_um)
    sigma = getattr(pred, "sigma_um", None)
    sigma = math.nan if sigma is None else float(sigma)
    status = getattr(pred, "status", None)
    if status is None:
        status = "ok" if getattr(pred, "found", True) else "no_robot"
    return depth, sigma, str(status), str(getattr(pred, "detail", "") or "")


def open_live_source(
    spec: str | os.PathLike[str],
    *,
    fps: float | None = None,
    idle_timeout_s: float | None = None,
    new_only: bool = False,
) -> FrameSource:
    """`microdepth.sources.open_source` with the command line's options mapped per source.

    ``fps`` sets the frame times of a video or a TIFF stack; ``idle_timeout_s``
    when a folder or Micro-Manager is given up; ``new_only`` makes a folder
    skip the files already in it. An option the source has no use for is a
    `ConfigError`, so that it is not silently ignored.
    """
    probe = os.fspath(spec)
    is_mm = probe.lower() == "mm" or probe.lower().startswith("mm:")
    is_dir = not is_mm and Path(probe).is_dir()
    suffix = Path(probe).suffix.lower()
    kind = (
        MicroManagerSource
        if is_mm
        else FolderSource
        if is_dir
        else TiffStackSource
        if suffix in (".tif", ".tiff")
        else VideoSource
    )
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
    if idle_timeout_s is not None:
        if kind not in (FolderSource, MicroManagerSource):
            raise ConfigError(f"{probe}: --idle-timeout applies to a folder or mm: only")
        options["idle_timeout_s"] = idle_timeout_s if idle_timeout_s > 0 else None
    if new_only:
        if kind is not FolderSource:
            raise ConfigError(f"{probe}: --new-only applies to a folder only")
        options["existing"] = False
    return open_source(spec, **options)


def watch(
    source: FrameSource | str | os.PathLike[str],
    estimator: Any,
    *,
    track: bool = True,
    kalman: DepthKalman | None = None,
    csv_path: str | os.PathLike[str] | None = None,
    out: IO[str] | None = None,
    on_row: Callable[[LiveRow], None] | None = None,
    max_frames: int | None = None,
    device: str = "auto",
) -> WatchSummary:
    """Estimate and filter the depth of every frame of a source as it arrives.

    Parameters
    ----------
    source : FrameSource or str or path
        A source, or a spec for `microdepth.sources.open_source`.
    estimator : DepthEstimator or str or path
        A loaded estimator, or a checkpoint (run folder or ``.safetensors``).
    track : bool
        Run the Kalman filter; False leaves the ``filtered_*`` fields NaN.
    kalman : DepthKalman, optional
        The filter (default ``DepthKalman()``). One without a
        ``measurement_sigma_um`` is given the checkpoint's validation RMSE,
        used for frames whose prediction has no sigma.
    csv_path : path, optional
        CSV to append one row per frame to (`CSV_COLUMNS`; the header is
        written to a new file and checked on an existing one).
    out : text stream, optional
        Where to print one line per frame (`format_row`).
    on_row : callable, optional
        Called with each `LiveRow`.
    max_frames : int, optional
        Stop after this many frames.
    device : str
        For loading a checkpoint.

    Returns
    -------
    WatchSummary
        Counts per status; ``interrupted`` after a Ctrl-C, which ends the
        watch cleanly with every row so far written.
    """
    from microdepth.predict import DepthEstimator

    est = (
        estimator
        if hasattr(estimator, "predict_detailed")
        else DepthEstimator.from_checkpoint(estimator, device=device)
    )
    if max_frames is not None and int(max_frames) < 1:
        raise ConfigError(f"max_frames must be at least 1, got {max_frames!r}")
    if track and kalman is None:
        kalman = DepthKalman(measurement_sigma_um=est._fallback_sigma())
    if track and kalman is not None and kalman.measurement_sigma_um is None:
        kalman.measurement_sigma_um = est._fallback_sigma()
    src = source if isinstance(source, FrameSource) else open_source(source)
    writer = _CsvAppender(Path(csv_path)) if csv_path is not None else None
    summary = WatchSummary(csv_path=writer.path if writer else None)
    start = time.perf_counter()
    last_t = -math.inf
    try:
        with src:
            frames: Iterable[Frame] = src
            for frame in frames:
                arrived = time.perf_counter()
                depth, sigma, status, detail = _measure(est, frame)
                fd = fs = math.nan
                if track and kalman is not None:
                    t = max(float(frame.time_s), last_t)
                    last_t = t
                    good = status == "ok" and math.isfinite(depth)
                    if good and not math.isfinite(sigma) and kalman.measurement_sigma_um is None:
                        raise ConfigError(
                            "the model gives no sigma_um and its checkpoint no validation "
                            "error: give the filter a measurement sigma (--sigma) or --no-track"
                        )
                    fd, fs = kalman.update(depth if good else math.nan, sigma, t)
                row = LiveRow(
                    frame.index,
                    float(frame.time_s),
                    frame.name,
                    depth,
                    sigma,
                    status,
                    fd,
                    fs,
                    (time.perf_counter() - arrived) * 1e3,
                    detail,
                )
                summary.n_frames += 1
                summary.n_ok += status == "ok"
                summary.statuses[status] = summary.statuses.get(status, 0) + 1
                if writer is not None:
                    writer.write(row)
                if out is not None:
                    print(format_row(row), file=out, flush=True)
                if on_row is not None:
                    on_row(row)
                if max_frames is not None and summary.n_frames >= int(max_frames):
                    break
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        if writer is not None:
            writer.close()
        summary.seconds = time.perf_counter() - start
    return summary
