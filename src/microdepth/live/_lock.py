"""The focus lock: per-frame depths to Z-stage moves that hold a robot at a target.

`FocusLock` closes the loop: from the per-frame depths of `watch`'s machinery
it moves a Z stage (`ZStage`; `CoreZStage` for Micro-Manager's focus device)
to hold the robot at a target depth, and `lock` runs it over a source, one
`LockRow` per frame to a CSV.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from microdepth._errors import ConfigError
from microdepth.calibration import fallback_sigma
from microdepth.live._watch import (
    LiveRow,
    WatchSummary,
    _CsvAppender,
    _depth_text,
    _prepared,
    _run,
)
from microdepth.live.sources import (
    Frame,
    FrameSource,
)
from microdepth.tracking import DepthKalman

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
