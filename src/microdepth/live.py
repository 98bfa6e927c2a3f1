"""Live depth: frames from a source, as they arrive, to filtered depths; the focus lock.

`watch` takes each frame of a `microdepth.sources.FrameSource`, runs the
`microdepth.predict.DepthEstimator` on it, passes the depth and its sigma
through a `microdepth.tracking.DepthKalman` and hands on one `LiveRow` per
frame: printed as a line, appended to a CSV (flushed row by row, so a crash
or a Ctrl-C keeps every finished row) and given to a callback.

A frame the estimator refuses (``status`` other than ``ok``) or cannot use
(status ``bad_frame`` with the reason, also for a file the source could not
read) gives the filter no measurement: the filtered depth is then the
prediction from the earlier frames, with its growing sigma. Without a
per-frame ``sigma_um`` the checkpoint's validation RMSE stands in for it.

`FocusLock` closes the loop: from the same per-frame depths it moves a Z
stage (`ZStage`; `CoreZStage` for Micro-Manager's focus device) to hold the
robot at a target depth, and `lock` runs it over a source, one `LockRow` per
frame to a CSV.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from microdepth._errors import ConfigError, InputError, MicrodepthError
from microdepth.calibration import fallback_sigma
from microdepth.predict import DepthEstimator
from microdepth.sources import (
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
from microdepth.tracking import DepthKalman

__all__ = [
    "CSV_COLUMNS",
    "LOCK_COLUMNS",
    "CoreZStage",
    "FocusLock",
    "LiveRow",
    "LockRow",
    "WatchSummary",
    "ZStage",
    "format_lock_row",
    "format_row",
    "lock",
    "open_live_source",
    "watch",
]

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
    """What `watch` or `lock` did.

    ``n_bad_files``: frames the source could not read at all (a file that never
    decoded or stayed empty); ``stopped``: why a lock ended early, if it did.
    """

    n_frames: int = 0
    n_ok: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    csv_path: Path | None = None
    interrupted: bool = False
    seconds: float = 0.0
    n_bad_files: int = 0
    n_moves: int = 0
    stopped: str = ""


def _fmt(value: float, spec: str) -> str:
    return "" if not math.isfinite(value) else format(value, spec)


def _depth_text(depth: float, sigma: float) -> str:
    if math.isfinite(depth) and math.isfinite(sigma):
        return f"{depth:+8.3f} +- {sigma:.3f} um"
    return f"{depth:+8.3f} um" if math.isfinite(depth) else "       - um"


def format_row(row: LiveRow) -> str:
    """One line for a terminal: frame, time, depth +- sigma, status, filtered depth."""
    line = f"{row.frame:6d} {row.time_s:9.3f} s  {_depth_text(row.depth_um, row.sigma_um)}  "
    line += f"{row.status:<12}"
    if math.isfinite(row.filtered_depth_um):
        line += f" filtered {row.filtered_depth_um:+8.3f} +- {row.filtered_sigma_um:.3f} um"
    line += f"  {row.latency_ms:6.1f} ms  {row.name}"
    if row.detail:
        line += f"  ({row.detail})"
    return line


def _csv_value(row: object, key: str) -> str | int:
    value = getattr(row, key)
    if isinstance(value, float):
        return _fmt(value, ".3f" if key == "latency_ms" else ".6f")
    return value


class _CsvAppender:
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


def _measure(estimator: Any, frame: Frame) -> tuple[float, float, str, str]:
    """(depth, sigma, status, detail) of one frame; NaN depth for a frame that cannot be used."""
    if frame.problem:
        return math.nan, math.nan, "bad_frame", frame.problem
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


def warm_frame(size: int = 256) -> np.ndarray:
    """A (size, size) uint8 frame, a robot-like ring on a noisy background: predicted
    once before the first real frame, it compiles and loads the whole path."""
    rows, cols = np.mgrid[:size, :size]
    radius = np.hypot(rows - size / 2.0, cols - size / 2.0)
    ring = np.exp(-((radius - 0.15 * size) ** 2) / (2.0 * (0.03 * size) ** 2))
    noise = np.random.default_rng(0).normal(0.0, 2.0, (size, size))
    return np.clip(80.0 - 45.0 * ring + noise, 0, 255).astype(np.uint8)


def _warm_up(estimator: Any) -> None:
    size = int(getattr(estimator, "roi_size", 256) if getattr(estimator, "preprocess", True)
               else getattr(estimator, "image_size", 256))  # fmt: skip
    try:
        estimator.predict_detailed([warm_frame(max(size, 64))])
    except MicrodepthError:
        pass  # a refusal still ran the path up to it


def _model_name(estimator: Any) -> str:
    spec = getattr(getattr(estimator, "meta", None), "model", None)
    return str(getattr(spec, "name", type(estimator).__name__))


def open_live_source(
    spec: str | os.PathLike[str],
    *,
    fps: float | None = None,
    idle_timeout_s: float | None = None,
    new_only: bool = False,
    give_up_s: float | None = None,
) -> FrameSource:
    """`microdepth.sources.open_source` with the command line's options mapped per source.

    ``fps`` sets the frame times of a video or a TIFF stack; ``idle_timeout_s``
    when a folder or Micro-Manager is given up; ``new_only`` makes a folder
    skip the files already in it; ``give_up_s`` when a folder's file that does
    not decode is reported as bad. An option the source has no use for is a
    `ConfigError`, so that it is not silently ignored.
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
    if idle_timeout_s is not None:
        if kind not in (FolderSource, MicroManagerSource, MMCoreSource):
            raise ConfigError(f"{probe}: --idle-timeout applies to a folder, mmcore: or mm: only")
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


def _run(
    src: FrameSource,
    estimator: Any,
    step: Callable[[Frame, tuple[float, float, str, str], float], Any],
    summary: WatchSummary,
    *,
    writer: _CsvAppender | None,
    out: IO[str] | None,
    show: Callable[[Any], str],
    on_row: Callable[[Any], None] | None,
    max_frames: int | None,
) -> None:
    """The loop `watch` and `lock` share: measure each frame, ``step`` it into a
    row, then write, print and hand on the row; Ctrl-C ends it cleanly."""
    handlers: list[Callable[[Any], None]] = [writer.write] if writer is not None else []
    if on_row is not None:
        handlers.append(on_row)
    if out is not None:
        handlers.insert(1, lambda row: print(show(row), file=out, flush=True))
    start = time.perf_counter()
    try:
        with src:
            frames: Iterable[Frame] = src
            for frame in frames:
                arrived = time.perf_counter()
                measured = _measure(estimator, frame)
                row = step(frame, measured, arrived)
                summary.n_frames += 1
                summary.n_ok += row.status == "ok"
                summary.n_bad_files += bool(frame.problem)
                summary.statuses[row.status] = summary.statuses.get(row.status, 0) + 1
                for handle in handlers:
                    handle(row)
                if summary.stopped or summary.n_frames >= (max_frames or math.inf):
                    break
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        if writer is not None:
            writer.close()
        summary.seconds = time.perf_counter() - start


def _prepared(
    source: FrameSource | str | os.PathLike[str],
    estimator: Any,
    device: str,
    max_frames: int | None,
    log: IO[str] | None,
    label: str | None,
) -> tuple[FrameSource, Any]:
    """The source and the estimator, loaded and warmed up; the ready line on ``log``."""
    est = (
        estimator
        if hasattr(estimator, "predict_detailed")
        else DepthEstimator.from_checkpoint(estimator, device=device)
    )
    if max_frames is not None and int(max_frames) < 1:
        raise ConfigError(f"max_frames must be at least 1, got {max_frames!r}")
    src = source if isinstance(source, FrameSource) else open_source(source)
    _warm_up(est)
    if log is not None:
        spec = type(src).__name__ if isinstance(source, FrameSource) else os.fspath(source)
        what = label or spec
        print(f"watching {what} (model {_model_name(est)}, ready)", file=log, flush=True)
    return src, est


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
    log: IO[str] | None = None,
    label: str | None = None,
) -> WatchSummary:
    """Estimate and filter the depth of every frame of a source as it arrives.

    Parameters
    ----------
    source : FrameSource or str or path
        A source, or a spec for `microdepth.sources.open_source`.
    estimator : DepthEstimator or str or path
        A loaded estimator or a checkpoint; warmed up on `warm_frame` first.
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
    log, label : text stream, str, optional
        Where to print ``watching LABEL (model NAME, ready)`` once the model is
        warm, before the first frame is read (LABEL: default the spec).

    Returns
    -------
    WatchSummary
        Counts per status and of unreadable files; ``interrupted`` after a
        Ctrl-C, which ends the watch cleanly with every row so far written.
    """
    src, est = _prepared(source, estimator, device, max_frames, log, label)
    if track and kalman is None:
        kalman = DepthKalman(measurement_sigma_um=fallback_sigma(est.meta.uncertainty))
    if track and kalman is not None and kalman.measurement_sigma_um is None:
        kalman.measurement_sigma_um = fallback_sigma(est.meta.uncertainty)
    writer = _CsvAppender(Path(csv_path)) if csv_path is not None else None
    summary = WatchSummary(csv_path=writer.path if writer else None)
    last_t = [-math.inf]

    def step(frame: Frame, measured: tuple[float, float, str, str], arrived: float) -> LiveRow:
        depth, sigma, status, detail = measured
        fd = fs = math.nan
        if track and kalman is not None:
            t = max(float(frame.time_s), last_t[0])
            last_t[0] = t
            good = status == "ok" and math.isfinite(depth)
            if good and not math.isfinite(sigma) and kalman.measurement_sigma_um is None:
                raise ConfigError(
                    "the model gives no sigma_um and its checkpoint no validation "
                    "error: give the filter a measurement sigma (--sigma) or --no-track"
                )
            fd, fs = kalman.update(depth if good else math.nan, sigma, t)
        latency = (time.perf_counter() - arrived) * 1e3
        return LiveRow(
            frame.index, float(frame.time_s), frame.name, depth, sigma, status, fd, fs, latency,
            detail,
        )  # fmt: skip

    _run(
        src, est, step, summary, writer=writer, out=out, show=format_row, on_row=on_row,
        max_frames=max_frames,
    )  # fmt: skip
    return summary


# --------------------------------------------------------------------------- focus lock

#: Columns of the CSV `lock` appends to, in order.
LOCK_COLUMNS = (
    "frame", "time_s", "name", "depth_um", "sigma_um", "status", "filtered_depth_um",
    "filtered_sigma_um", "stage_um", "command_um", "action", "latency_ms",
)  # fmt: skip


class ZStage(Protocol):
    """A Z stage the focus lock moves: positions in um."""

    def get_position_um(self) -> float: ...

    def set_position_um(self, z_um: float) -> None: ...


class CoreZStage:
    """The focus device of a Micro-Manager core (``CMMCorePlus``) as a `ZStage`.

    Parameters
    ----------
    core : CMMCorePlus
    label : str, optional
        The stage device (default: the core's focus device).
    """

    def __init__(self, core: Any, label: str | None = None) -> None:
        self.core = core
        self.label = label or core.getFocusDevice()
        if not self.label:
            raise ConfigError("the Micro-Manager core has no focus device to move; give one")

    def get_position_um(self) -> float:
        return float(self.core.getPosition(self.label))

    def set_position_um(self, z_um: float) -> None:
        self.core.setPosition(self.label, float(z_um))
        self.core.waitForDevice(self.label)


@dataclass(frozen=True)
class LockRow(LiveRow):
    """One frame of a focus lock: the `LiveRow` fields and what the lock did.

    ``filtered_depth_um``: the lock's filtered depth at ``stage_um``, the stage
    position the frame was taken at; ``command_um``: the position sent after
    it (NaN: none); ``action``: ``move``, ``rate_limit``, ``limit`` (moved;
    the step or the position clipped), ``hold`` (on target), ``no_track``,
    ``off`` (lock disabled), ``skip: STATUS`` (not ``ok``: no move) or
    ``stop`` (the lock gave up). The three lock fields are keyword-only.
    """

    stage_um: float = field(kw_only=True)
    command_um: float = field(kw_only=True)
    action: str = field(kw_only=True)


def format_lock_row(row: LockRow) -> str:
    """One line for a terminal: frame, time, depth +- sigma, status, stage, action."""
    line = f"{row.frame:6d} {row.time_s:9.3f} s  {_depth_text(row.depth_um, row.sigma_um)}  "
    line += f"{row.status:<12} stage {row.stage_um:+9.3f} um"
    if math.isfinite(row.command_um):
        line += f" -> {row.command_um:+9.3f} um"
    return line + f"  {row.action}  {row.latency_ms:6.1f} ms"


class FocusLock:
    """Hold the robot at a target depth by moving the Z stage: a PI controller on
    the Kalman-filtered depth (docs/microscope.md explains it and its tuning).

    What it assumes. A frame's depth is ``d = w(t) + g (z - z_ref)``: ``z`` the
    stage position at the exposure, ``g`` = ``depth_per_stage`` (+1 when a
    stage move of +1 um moves the focal plane +1 um along the light, the
    simulator's convention; -1 for a drive the other way), ``z_ref`` the stage
    at the first frame, and ``w`` what changes only as the robot drifts. The
    lock filters ``w`` (`DepthKalman`, constant velocity: a drift ramp is
    followed without lag) from ``d - g (z - z_ref)``, so its own moves are
    never taken for robot motion; ``z`` is `Frame.stage_um` when the source
    records it, else the command of ``dead_frames + 1`` frames before.
    Frame k's estimate exists only after frame k was taken, and with a camera
    acquiring continuously ``dead_frames`` more frames are exposed by then: a
    move sent after frame k first shows in frame ``k + dead_frames + 1``. The
    error acted on is therefore the filtered depth extrapolated to that frame
    and taken at the last command ``c`` (moves in flight counted, a Smith
    predictor): ``e = w(t + (dead_frames + 1) dt) + g (c - z_ref) - target``.
    The step is ``-(gain e + integral_gain sum(e dt)) / g``, clipped to
    ``max_step_um``, and the command to ``limits_um`` (the integral then holds).
    It never moves on a frame whose status is not ``ok`` (or that the filter
    gated out) and stops after ``max_missing`` such frames in a row.

    Parameters
    ----------
    stage : ZStage
    target_um : float
        Depth to hold, um.
    gain : float
        Proportional gain, (0, 1]: 1 corrects the predicted error at once,
        less averages the estimates' noise over about ``1 / gain`` frames.
    integral_gain : float
        Integral gain, 1/s (0: a P controller).
    max_step_um : float
        Largest stage move per frame, um.
    limits_um : (float, float), optional
        Stage range the commands stay in.
    depth_per_stage, dead_frames : float, int
        ``g``; the frames exposed between a frame and the move it causes.
    max_missing : int
        Frames in a row without a usable depth after which the lock stops.
    kalman : DepthKalman, optional
        The filter of ``w`` (default ``DepthKalman(2.0)``).
    enabled : bool
        False runs the same loop without ever moving (for comparison).
    """

    def __init__(
        self,
        stage: ZStage,
        *,
        target_um: float = 0.0,
        gain: float = 0.6,
        integral_gain: float = 0.2,
        max_step_um: float = 1.0,
        limits_um: tuple[float, float] | None = None,
        depth_per_stage: float = 1.0,
        dead_frames: int = 1,
        max_missing: int = 25,
        kalman: DepthKalman | None = None,
        enabled: bool = True,
    ) -> None:
        checks = (
            (math.isfinite(target_um), "target_um", "a finite depth"),
            (0 < gain <= 1, "gain", "in (0, 1]"),
            (math.isfinite(integral_gain) and integral_gain >= 0, "integral_gain", ">= 0"),
            (math.isfinite(max_step_um) and max_step_um > 0, "max_step_um", "> 0"),
            (math.isfinite(depth_per_stage) and depth_per_stage != 0, "depth_per_stage", "!= 0"),
            (int(dead_frames) >= 0, "dead_frames", ">= 0"),
            (int(max_missing) >= 1, "max_missing", ">= 1"),
        )
        for ok, name, expected in checks:
            if not ok:
                raise ConfigError(f"FocusLock: {name} must be {expected}, got {locals()[name]!r}")
        if limits_um is not None and not float(limits_um[0]) < float(limits_um[1]):
            raise ConfigError(f"FocusLock: limits_um needs LO < HI, got {limits_um!r}")
        self.stage = stage
        self.target_um, self.gain, self.integral_gain = target_um, gain, integral_gain
        self.max_step_um, self.depth_per_stage = max_step_um, depth_per_stage
        self.limits_um = None if limits_um is None else (float(limits_um[0]), float(limits_um[1]))
        self.dead_frames, self.max_missing = int(dead_frames), int(max_missing)
        self.kalman = kalman if kalman is not None else DepthKalman(2.0)
        self.enabled = bool(enabled)
        self.command_um = float(stage.get_position_um())
        self._ref_um: float | None = None
        self._integral = 0.0
        self._missing = 0
        self._last_t: float | None = None
        self._dt = deque([0.05], maxlen=16)
        self._commands: deque[float] = deque([self.command_um] * (self.dead_frames + 2))

    def _exposure_stage(self, frame: Frame) -> float:
        return frame.stage_um if math.isfinite(frame.stage_um) else self._commands[0]

    def step(
        self, frame: Frame, depth_um: float, sigma_um: float, status: str
    ) -> tuple[float, float, float, float, str]:
        """Take one frame's depth; move the stage if it should.

        Returns
        -------
        (filtered_depth_um, filtered_sigma_um, stage_um, command_um, action)
            The filtered depth at the frame's stage position, the stage the
            frame was taken at, the position sent (NaN: none) and what was done.
        """
        t = float(frame.time_s) if self._last_t is None else max(float(frame.time_s), self._last_t)
        if self._last_t is not None and t > self._last_t:
            self._dt.append(t - self._last_t)
        self._last_t = t
        z_k = self._exposure_stage(frame)
        ref = self._ref_um = z_k if self._ref_um is None else self._ref_um
        g = self.depth_per_stage
        good = status == "ok" and math.isfinite(depth_um)
        w, w_sigma = self.kalman.update(
            depth_um - g * (z_k - ref) if good else math.nan, sigma_um, t
        )
        fd = w + g * (z_k - ref)
        usable = good and not self.kalman.rejected
        self._missing = 0 if usable else self._missing + 1
        action, command = self._decide(t, usable, status, ref)
        self._commands.append(self.command_um)
        self._commands.popleft()
        return fd, w_sigma, z_k, command, action

    def _decide(self, t: float, usable: bool, status: str, ref: float) -> tuple[str, float]:
        if not usable:
            stop = self._missing >= self.max_missing
            return ("stop" if stop else f"skip: {status}"), math.nan
        if not self.kalman.initialised:
            return "no_track", math.nan
        dt = float(np.median(self._dt))
        w_ahead, _ = self.kalman.predict(t + (self.dead_frames + 1) * dt)
        g = self.depth_per_stage
        error = w_ahead + g * (self.command_um - ref) - self.target_um
        wanted = -(self.gain * error + self.integral_gain * (self._integral + error * dt)) / g
        step = float(np.clip(wanted, -self.max_step_um, self.max_step_um))
        command = self.command_um + step
        action = "rate_limit" if step != wanted else "move"
        if self.limits_um is not None:
            lo, hi = self.limits_um
            if not lo <= command <= hi:
                command, action = min(max(command, lo), hi), "limit"
        if action != "limit":
            self._integral += error * dt  # held while the command is clipped (no wind-up)
        if not self.enabled:
            return "off", math.nan
        if abs(command - self.command_um) < 1e-3:
            return "hold", math.nan
        self.stage.set_position_um(command)
        self.command_um = command
        return action, command


def lock(
    source: FrameSource | str | os.PathLike[str],
    estimator: Any,
    focus_lock: FocusLock,
    *,
    csv_path: str | os.PathLike[str] | None = None,
    out: IO[str] | None = None,
    on_row: Callable[[LockRow], None] | None = None,
    max_frames: int | None = None,
    device: str = "auto",
    log: IO[str] | None = None,
    label: str | None = None,
) -> WatchSummary:
    """Run a focus lock over a source: estimate each frame, let `FocusLock` move the stage.

    Parameters are those of `watch` (``csv_path`` gets `LOCK_COLUMNS`), with
    the lock in place of the filter. The run ends with the source, at
    ``max_frames``, on Ctrl-C, or when the lock stops (``summary.stopped``).
    """
    src, est = _prepared(source, estimator, device, max_frames, log, label)
    if focus_lock.kalman.measurement_sigma_um is None:
        focus_lock.kalman.measurement_sigma_um = fallback_sigma(est.meta.uncertainty)
    writer = _CsvAppender(Path(csv_path), LOCK_COLUMNS) if csv_path is not None else None
    summary = WatchSummary(csv_path=writer.path if writer else None)

    def step(frame: Frame, measured: tuple[float, float, str, str], arrived: float) -> LockRow:
        depth, sigma, status, detail = measured
        fd, fs, stage, command, action = focus_lock.step(frame, depth, sigma, status)
        summary.n_moves += math.isfinite(command)
        if action == "stop":
            summary.stopped = f"no usable depth for {focus_lock.max_missing} frames in a row"
        latency = (time.perf_counter() - arrived) * 1e3
        return LockRow(
            frame.index, float(frame.time_s), frame.name, depth, sigma, status, fd, fs, latency,
            detail, stage_um=stage, command_um=command, action=action,
        )  # fmt: skip

    _run(
        src, est, step, summary, writer=writer, out=out, show=format_lock_row, on_row=on_row,
        max_frames=max_frames,
    )  # fmt: skip
    return summary
