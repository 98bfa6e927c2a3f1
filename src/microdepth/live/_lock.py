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
from microdepth.live._estimator import LiveEstimator, LivePrediction, measure
from microdepth.live._watch import (
    CsvAppender,
    LiveRow,
    WatchSummary,
    csv_columns,
    depth_text,
    run_rows,
    start_live,
)
from microdepth.live.sources import (
    Frame,
    FrameSource,
)
from microdepth.predict import Streamed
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
    it (NaN: none); ``action``: ``move``, ``rate_limit`` (moved; the step
    clipped), ``limit`` (the command clipped at a stage limit, moved or
    not: the stage is at the limit), ``hold`` (on target), ``no_track``,
    ``off`` (lock disabled), ``skip: STATUS`` (not ``ok``: no move) or
    ``stop`` (the lock gave up). The three lock fields are keyword-only.
    """

    stage_um: float = field(kw_only=True)
    command_um: float = field(kw_only=True)
    action: str = field(kw_only=True)


def format_lock_row(row: LockRow) -> str:
    """One line for a terminal: frame, time, depth +- sigma, status, stage, action."""
    line = f"{row.frame:6d} {row.time_s:9.3f} s  {depth_text(row.depth_um, row.sigma_um)}  "
    line += f"{row.status:<12} stage {row.stage_um:+9.3f} um"
    if math.isfinite(row.command_um):
        line += f" -> {row.command_um:+9.3f} um"
    return line + f"  {row.action}  {row.latency_ms:6.1f} ms"


#: Loop delay assumed for frames without a recorded stage position, frames:
#: the middle of 0..3, where the default gains hold for every delay 0..3.
DEFAULT_DEAD_FRAMES = 2
#: Default proportional gains: with recorded stage positions (the model is
#: exact for any delay) and without them (with `DEFAULT_DEAD_FRAMES`, stable
#: for a true delay of 0..3 frames; docs/microscope.md has the figures).
GAIN, BLIND_GAIN = 0.6, 0.3
#: Commands remembered until a frame shows them (older ones are dropped).
_MAX_PENDING = 32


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
    never taken for robot motion.

    The loop delay. A move sent after frame k first shows in frame
    ``k + D + 1``. When the source records the stage position of each
    exposure (`Frame.stage_um`), ``z`` is that and the model is exact
    whatever ``D`` is; a command is in flight until a frame's stage shows it
    (within ``stage_tolerance_um``), and ``D`` is inferred from those frames
    (`delay_frames`: the median of the last 8 observed). Without recorded
    positions ``z`` is taken to be the command sent ``dead_frames + 1``
    frames before (default `DEFAULT_DEAD_FRAMES`); the default gains keep
    the loop stable for a true delay of 0..3 frames either way
    (docs/microscope.md has the figures).

    The error acted on is the filtered ``w`` extrapolated to the frame the
    next move reaches, at the last command ``c`` (moves in flight counted, a
    Smith predictor): ``e = w(t + (D + 1) dt) + g (c - z_ref) - target``. The
    step is ``-(gain e + integral_gain sum(e dt)) / g``, clipped to
    ``max_step_um``, and the command to ``limits_um`` (the integral then
    holds; such a frame's action is ``limit``, moved or not). It never moves
    on a frame whose status is not ``ok`` (or that the filter gated out) and
    stops (`stopped` says why) after ``max_missing`` such frames in a row, or
    after ``max_missing`` frames in a row pinned at a limit.

    Parameters
    ----------
    stage : ZStage
    target_um : float
        Depth to hold, um.
    gain : float, optional
        Proportional gain, (0, 1]: 1 corrects the predicted error at once,
        less averages the estimates' noise over about ``1 / gain`` frames.
        Default `GAIN` (0.6) on frames with a recorded stage position,
        `BLIND_GAIN` (0.3) on frames without one.
    integral_gain : float
        Integral gain, 1/s (0: a P controller).
    max_step_um : float
        Largest stage move per frame, um.
    limits_um : (float, float), optional
        Stage range the commands stay in.
    depth_per_stage : float
        ``g``.
    dead_frames : int, optional
        ``D`` for frames without a recorded stage position (default
        `DEFAULT_DEAD_FRAMES`); with recorded positions only the guess
        until the first move is seen.
    max_missing : int
        Frames in a row without a usable depth (or pinned at a limit) after
        which the lock stops.
    kalman : DepthKalman, optional
        The filter of ``w`` (default ``DepthKalman(2.0)``).
    enabled : bool
        False runs the same loop without ever moving (for comparison).
    stage_tolerance_um : float
        How close a recorded stage position must be to a command to show it, um.
    """

    def __init__(
        self,
        stage: ZStage,
        *,
        target_um: float = 0.0,
        gain: float | None = None,
        integral_gain: float = 0.2,
        max_step_um: float = 1.0,
        limits_um: tuple[float, float] | None = None,
        depth_per_stage: float = 1.0,
        dead_frames: int | None = None,
        max_missing: int = 25,
        kalman: DepthKalman | None = None,
        enabled: bool = True,
        stage_tolerance_um: float = 0.01,
    ) -> None:
        dead_frames = DEFAULT_DEAD_FRAMES if dead_frames is None else dead_frames
        checks = (
            (math.isfinite(target_um), "target_um", "a finite depth"),
            (gain is None or 0 < gain <= 1, "gain", "in (0, 1]"),
            (math.isfinite(integral_gain) and integral_gain >= 0, "integral_gain", ">= 0"),
            (math.isfinite(max_step_um) and max_step_um > 0, "max_step_um", "> 0"),
            (math.isfinite(depth_per_stage) and depth_per_stage != 0, "depth_per_stage", "!= 0"),
            (int(dead_frames) >= 0, "dead_frames", ">= 0"),
            (int(max_missing) >= 1, "max_missing", ">= 1"),
            (math.isfinite(stage_tolerance_um) and stage_tolerance_um > 0,
             "stage_tolerance_um", "> 0"),
        )  # fmt: skip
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
        self.stage_tolerance_um = float(stage_tolerance_um)
        self.kalman = kalman if kalman is not None else DepthKalman(2.0)
        self.enabled = bool(enabled)
        self.command_um = float(stage.get_position_um())
        self.stopped = ""
        self.n_frames = 0
        self._ref_um: float | None = None
        self._integral = 0.0
        self._missing = self._pinned = 0
        self._last_t: float | None = None
        self._dt = deque([0.05], maxlen=16)
        # the commands after the last dead_frames + 1 frames, oldest first (no recorded stage)
        self._commands: deque[float] = deque([self.command_um] * (self.dead_frames + 1))
        # (frames stepped when sent, position) of moves no frame has shown yet
        self._in_flight: deque[tuple[int, float]] = deque(maxlen=_MAX_PENDING)
        self._shown_um: float | None = None
        self._delays: deque[int] = deque(maxlen=8)

    @property
    def delay_frames(self) -> int:
        """The loop delay ``D`` acted on, frames: inferred from the frames' stage
        positions once a move has been seen to land, else ``dead_frames``."""
        return round(float(np.median(self._delays))) if self._delays else self.dead_frames

    @property
    def delay_inferred(self) -> bool:
        """Whether `delay_frames` comes from frames that showed a move."""
        return bool(self._delays)

    def _exposure_stage(self, frame: Frame) -> float:
        """The stage position frame was exposed at: recorded, else the assumed command."""
        if not math.isfinite(frame.stage_um):
            return self._commands[0]
        z = float(frame.stage_um)
        if self._shown_um is not None and abs(z - self._shown_um) <= self.stage_tolerance_um:
            return z  # the stage the last frame showed: nothing new has landed
        for i in range(len(self._in_flight) - 1, -1, -1):
            sent, command = self._in_flight[i]
            if abs(z - command) <= self.stage_tolerance_um:
                self._delays.append(self.n_frames - sent - 1)
                for _ in range(i + 1):
                    self._in_flight.popleft()
                break
        self._shown_um = z
        return z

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
        blind = not math.isfinite(frame.stage_um)
        action, command = self._decide(t, usable, status, ref, blind)
        self._pinned = self._pinned + 1 if action == "limit" else 0
        if self._pinned >= self.max_missing and not self.stopped:
            self.stopped = f"the stage pinned at a limit for {self._pinned} frames in a row"
        if math.isfinite(command):
            self._in_flight.append((self.n_frames, command))
        self._commands.append(self.command_um)
        self._commands.popleft()
        self.n_frames += 1
        return fd, w_sigma, z_k, command, action

    def _decide(
        self, t: float, usable: bool, status: str, ref: float, blind: bool
    ) -> tuple[str, float]:
        if not usable:
            if self._missing >= self.max_missing:
                self.stopped = f"no usable depth for {self.max_missing} frames in a row"
                return "stop", math.nan
            return f"skip: {status}", math.nan
        if not self.kalman.initialised:
            return "no_track", math.nan
        dt = float(np.median(self._dt))
        w_ahead, _ = self.kalman.predict(t + (self.delay_frames + 1) * dt)
        g = self.depth_per_stage
        error = w_ahead + g * (self.command_um - ref) - self.target_um
        gain = self.gain if self.gain is not None else BLIND_GAIN if blind else GAIN
        wanted = -(gain * error + self.integral_gain * (self._integral + error * dt)) / g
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
            return ("limit" if action == "limit" else "hold"), math.nan
        self.stage.set_position_um(command)
        self.command_um = command
        return action, command


@dataclass
class LockSummary(WatchSummary):
    """What `lock` did: `WatchSummary`'s counts and how the lock fared.

    ``n_limit``: frames whose action was ``limit``; ``pinned``: the last
    decision was ``limit`` (the run ended with the stage held at a limit);
    ``delay_frames``: the loop delay the lock inferred from the frames'
    stage positions (None: none inferred, ``dead_frames`` was used).
    """

    n_limit: int = 0
    pinned: bool = False
    delay_frames: int | None = None

    @property
    def failure(self) -> str:
        """Why the lock never held the robot or lost it, one line ("" when it held)."""
        if self.stopped:
            return f"lost the robot: {self.stopped}"
        if self.n_ok == 0:
            return f"never held the robot: no frame of {self.n_frames} gave an ok depth"
        if self.pinned:
            return "lost the robot: the run ended with the stage pinned at a limit"
        return ""


def check_target(target_um: float, estimator: LiveEstimator) -> None:
    """Refuse a target outside the depth range the estimator was trained on
    (``estimator.depth_range_um``; nothing to check when it has none)."""
    span = estimator.depth_range_um
    if span is not None and not float(span[0]) <= target_um <= float(span[1]):
        raise ConfigError(
            f"target {target_um:g} um lies outside the depths the model was trained on "
            f"({float(span[0]):g} .. {float(span[1]):g} um): it cannot measure there; "
            "give a target inside that range"
        )


def lock(
    source: FrameSource | str | os.PathLike[str],
    estimator: LiveEstimator | str | os.PathLike[str],
    focus_lock: FocusLock,
    *,
    csv_path: str | os.PathLike[str] | None = None,
    out: IO[str] | None = None,
    on_row: Callable[[LockRow], None] | None = None,
    max_frames: int | None = None,
    device: str = "auto",
    log: IO[str] | None = None,
    label: str | None = None,
) -> LockSummary:
    """Run a focus lock over a source: estimate each frame, let `FocusLock` move the stage.

    Parameters are those of `watch` (``csv_path`` gets `LOCK_COLUMNS`, and the
    reference columns with a reference), with the lock in place of the filter.
    With a z-stack reference, a frame's refined depth and sigma are the lock's
    measurement when it was refined, the network's otherwise. A target outside
    the estimator's trained depth range is refused (`check_target`, a
    `ConfigError`) before any frame is read. The run ends with the source, at
    ``max_frames``, on Ctrl-C, or when the lock stops (``summary.stopped``);
    ``summary.failure`` says whether it held the robot.
    """
    src, est = start_live(source, estimator, device, max_frames, log, label)
    try:
        check_target(focus_lock.target_um, est)
    except ConfigError:
        src.close()
        raise
    if focus_lock.kalman.measurement_sigma_um is None:
        focus_lock.kalman.measurement_sigma_um = fallback_sigma(est.meta.uncertainty)
    columns = csv_columns(LOCK_COLUMNS, est)
    writer = CsvAppender(Path(csv_path), columns) if csv_path is not None else None
    summary = LockSummary(csv_path=writer.path if writer else None)

    def step(frame: Frame, out: Streamed[LivePrediction], arrived: float) -> LockRow:
        depth, sigma, status, detail, match = measure(out)
        # a refined depth (a good match against the reference) is the better measurement
        z_in, sigma_in = (match[0], match[1]) if match[4] else (depth, sigma)
        fd, fs, stage, command, action = focus_lock.step(frame, z_in, sigma_in, status)
        summary.n_moves += math.isfinite(command)
        summary.n_limit += action == "limit"
        if action in ("move", "rate_limit", "limit", "hold"):
            summary.pinned = action == "limit"
        summary.stopped = focus_lock.stopped
        summary.delay_frames = focus_lock.delay_frames if focus_lock.delay_inferred else None
        latency = (time.perf_counter() - arrived) * 1e3
        return LockRow(
            frame.index, float(frame.time_s), frame.name, depth, sigma, status, fd, fs, latency,
            detail, *match, stage_um=stage, command_um=command, action=action,
        )  # fmt: skip

    run_rows(
        src, est, step, summary, writer=writer, out=out, show=format_lock_row, on_row=on_row,
        max_frames=max_frames,
    )  # fmt: skip
    return summary
