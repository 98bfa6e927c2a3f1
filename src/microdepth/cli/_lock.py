"""``microdepth lock``: hold a robot at a target depth by moving the Z stage (see
`microdepth.live.FocusLock`); without ``--source``, on the simulated microscope."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from microdepth._errors import ConfigError
from microdepth.cli._args import (
    IncreasingPair,
    Number,
    add_device_option,
    finite_float,
    fraction,
    int_at_least,
    nonnegative_float,
    nonnegative_int,
    nonzero_float,
    positive_float,
    positive_int,
)
from microdepth.cli._reference import add_reference_option, load_reference
from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.live import DEFAULT_DEAD_FRAMES, CoreZStage, FocusLock, lock
from microdepth.live.microscope import TIME_TAG, Drift, SimulatedMicroscope
from microdepth.live.sources import MMCoreSource, open_source, source_kind
from microdepth.predict import DepthEstimator
from microdepth.simulate import create_robot
from microdepth.simulate._render import MIN_SIZE
from microdepth.tracking import DepthKalman

#: Robot size factors the simulated microscope takes.
ROBOT_SCALE = Number(integer=False, low=0.0, high=3.0, low_open=True)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "lock",
        help="focus lock: move the Z stage to hold the robot at a target depth",
        description=(
            "Estimate the depth of every frame and move the Z stage so that the robot stays "
            "at --target: a PI controller on the Kalman-filtered depth, with gain and rate "
            "limits, that never moves on a frame whose status is not ok and stops after "
            "--max-missing such frames. --source mmcore:CONFIG drives the camera and focus "
            "device of a Micro-Manager configuration (pymmcore-plus); without it the lock "
            "runs on the simulated microscope (a robot drifting by --drift um/s). --csv "
            "logs every frame: time, depth, sigma, status, stage position and command."
        ),
    )
    p.add_argument("--checkpoint", required=True, help="run folder or .safetensors file")
    p.add_argument("--target", type=finite_float, default=0.0, help="depth to hold, um (default 0)")
    p.add_argument("--source", help="mmcore:[CONFIG] (default: the simulated microscope)")
    p.add_argument("--csv", help="CSV file to append one row per frame to")
    add_reference_option(p)
    _add_control_options(p)
    _add_simulator_options(p.add_argument_group("simulated microscope (without --source)"))
    add_device_option(p)
    add_threads_option(p)
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    p.set_defaults(func=run)


def _add_control_options(p: argparse.ArgumentParser) -> None:
    """The lock's controller and filter options: gains, limits, delay, frames."""
    p.add_argument(
        "--gain",
        type=fraction,
        help="proportional gain, (0, 1] (0.6 with stage positions in the frames, 0.3 without)",
    )
    p.add_argument(
        "--integral-gain", type=nonnegative_float, default=0.2, help="integral gain, 1/s (0.2)"
    )
    p.add_argument(
        "--max-step", type=positive_float, default=1.0, help="largest move per frame, um (1)"
    )
    p.add_argument(
        "--stage-limits",
        type=finite_float,
        nargs=2,
        action=IncreasingPair,
        metavar=("LO", "HI"),
        help="stage range, um, LO < HI",
    )
    p.add_argument(
        "--depth-per-stage",
        type=nonzero_float,
        default=1.0,
        help="depth change per um of stage motion (1; -1 for a drive moving the other way)",
    )
    p.add_argument(
        "--dead-frames",
        type=nonnegative_int,
        help="loop delay in frames, used only for a source without stage positions in its "
        f"frames (default {DEFAULT_DEAD_FRAMES}; with them the delay is inferred)",
    )
    p.add_argument(
        "--max-missing", type=positive_int, default=25, help="stop after N unusable frames"
    )
    p.add_argument(
        "--process-noise", type=nonnegative_float, default=2.0, help="Kalman q, um^2/s^3 (2)"
    )
    p.add_argument(
        "--frames", type=positive_int, default=200, help="stop after this many frames (200)"
    )
    p.add_argument("--off", action="store_true", help="run the loop without moving (reference)")


def _add_simulator_options(sim: argparse._ArgumentGroup) -> None:
    """The simulated microscope's options (used without --source)."""
    sim.add_argument("--robot", default="dumbbell", help="robot to simulate (dumbbell)")
    sim.add_argument(
        "--robot-scale",
        type=ROBOT_SCALE,
        default=1.0,
        help="robot size factor, in (0, 3] (1; at 3 the dumbbell spans about 26 um, twice "
        "the 256 px frame: beyond that the rendering takes minutes and runs out of memory)",
    )
    sim.add_argument(
        "--size",
        type=int_at_least(MIN_SIZE),
        default=256,
        help=f"frame side, >= {MIN_SIZE} px (256)",
    )
    sim.add_argument("--fps", type=positive_float, default=20.0, help="simulated frame rate (20)")
    sim.add_argument("--start-depth", type=finite_float, help="robot depth at the start (--target)")
    sim.add_argument("--drift", type=finite_float, default=1.0, help="z drift ramp, um/s (1)")
    sim.add_argument(
        "--walk", type=nonnegative_float, default=0.2, help="z random walk, um/sqrt(s) (0.2)"
    )
    sim.add_argument(
        "--xy-walk", type=nonnegative_float, default=0.05, help="lateral walk, um/sqrt(s)"
    )
    sim.add_argument("--realtime", action="store_true", help="pace frames by the wall clock")
    sim.add_argument(
        "--seed", type=nonnegative_int, default=0, help="seed of the camera noise and drift"
    )


def _simulated(args: argparse.Namespace) -> tuple[object, object, tuple[float, float]]:
    """A simulated microscope installed in a core: (core, source, stage limits)."""
    limits = tuple(args.stage_limits) if args.stage_limits else (-100.0, 100.0)
    start = args.target if args.start_depth is None else args.start_depth
    scope = SimulatedMicroscope(
        create_robot(args.robot, scale=args.robot_scale),
        rng=np.random.default_rng(args.seed),
        size=args.size,
        drift=Drift(args.drift, args.walk, (0.0, 0.0), args.xy_walk),
        interval_s=1.0 / args.fps,
        realtime=args.realtime,
        stage_um=start,
        stage_limits_um=(float(limits[0]), float(limits[1])),
    )
    core = scope.install()
    return core, MMCoreSource(core, time_tag=TIME_TAG), scope.stage_limits_um


def run(args: argparse.Namespace) -> int:
    start_threads(args.threads)
    estimator = DepthEstimator.from_checkpoint(
        args.checkpoint, device=args.device, reference=load_reference(args)
    )
    limits: tuple[float, float] | None
    if args.source is None:
        core, source, limits = _simulated(args)
        label = f"the simulated microscope ({args.robot}, drift {args.drift:g} um/s)"
    elif source_kind(args.source) is MMCoreSource:
        source = open_source(args.source)
        core, label = source.core, args.source  # type: ignore[attr-defined]
        limits = (args.stage_limits[0], args.stage_limits[1]) if args.stage_limits else None
    else:
        raise ConfigError(f"--source {args.source}: the lock needs mmcore:[CONFIG] (a Z stage)")
    focus_lock = FocusLock(
        CoreZStage(core),
        target_um=args.target,
        gain=args.gain,
        integral_gain=args.integral_gain,
        max_step_um=args.max_step,
        limits_um=limits,
        depth_per_stage=args.depth_per_stage,
        dead_frames=args.dead_frames,
        max_missing=args.max_missing,
        kalman=DepthKalman(args.process_noise),
        enabled=not args.off,
    )
    summary = lock(
        source,  # type: ignore[arg-type]
        estimator,
        focus_lock,
        csv_path=args.csv,
        out=None if args.quiet else sys.stdout,
        max_frames=args.frames,
        log=sys.stderr,
        label=label,
    )
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary.statuses.items())) or "none"
    where = f" -> {summary.csv_path}" if summary.csv_path else ""
    end = f" (stopped: {summary.stopped})" if summary.stopped else ""
    end += " (interrupted)" if summary.interrupted else ""
    delay = "" if summary.delay_frames is None else f", loop delay {summary.delay_frames} frame(s)"
    print(
        f"{summary.n_frames} frame(s), {summary.n_moves} move(s), {summary.n_limit} at a limit "
        f"in {summary.seconds:.1f} s{delay}: {counts}{where}{end}",
        file=sys.stderr,
    )
    if summary.failure:
        print(f"microdepth lock: failed: {summary.failure}", file=sys.stderr)
    return 1 if summary.failure else 0
