"""``microdepth watch``: live depth of frames as they arrive (see `microdepth.live`)."""

from __future__ import annotations

import argparse
import sys

from microdepth.cli._args import add_device_option, nonnegative_float, positive_float, positive_int
from microdepth.cli._paths import check_csv_to_append
from microdepth.cli._reference import add_reference_option, load_reference
from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.live import open_live_source, watch
from microdepth.predict import DepthEstimator
from microdepth.tracking import DepthKalman


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "watch",
        help="depth, sigma and status of frames as they arrive (folder, video, TIFF, mmcore:, mm:)",
        description=(
            "Estimate the depth of every frame of SOURCE as it arrives and print depth, sigma, "
            "status and the Kalman-filtered depth per frame. SOURCE is a folder a camera "
            "writes frames into (watched until --idle-timeout or Ctrl-C), a video file, a "
            "multi-page TIFF, mmcore:[CONFIG] for Micro-Manager's core (needs pymmcore-plus: "
            "the current camera of a configuration file) or mm:[PORT] for the Micro-Manager "
            "application (needs pycromanager). A frame that cannot be read or used (a file of a "
            "folder that never decodes, say) gets a bad_frame row; their count is printed at "
            "the end and makes the exit status 1. "
            "--csv appends one row per frame, flushed as it is written."
        ),
    )
    p.add_argument(
        "source", metavar="SOURCE", help="folder, video, .tif stack, mmcore:[CONFIG] or mm:[PORT]"
    )
    p.add_argument("--checkpoint", required=True, help="run folder or .safetensors file")
    p.add_argument("--csv", help="CSV file to append rows to (created with a header)")
    add_reference_option(p)
    p.add_argument("--no-track", action="store_true", help="no temporal filtering")
    p.add_argument(
        "--process-noise",
        type=nonnegative_float,
        default=10.0,
        help="Kalman acceleration noise density q in um^2/s^3 (default 10; larger follows "
        "fast moves more closely, smaller smooths more)",
    )
    p.add_argument(
        "--sigma",
        type=positive_float,
        help="measurement sigma in um for models without one (default: the checkpoint's "
        "validation RMSE)",
    )
    p.add_argument(
        "--gate",
        type=positive_float,
        help="reject depths more than this many sigmas from the prediction (default: off)",
    )
    p.add_argument("--fps", type=positive_float, help="frame rate of a video or TIFF stack")
    p.add_argument(
        "--idle-timeout",
        type=nonnegative_float,
        help="folder, TIFF stack, mmcore: or mm: stop after this many seconds without a new "
        "frame (a TIFF stack: unchanged; default 10; 0 waits for Ctrl-C)",
    )
    p.add_argument(
        "--give-up",
        type=positive_float,
        metavar="S",
        help="folder: a file still undecodable or empty S seconds after its last change is a "
        "bad_frame (default 2)",
    )
    p.add_argument("--new-only", action="store_true", help="folder: skip the files already there")
    p.add_argument("--max-frames", type=positive_int, help="stop after this many frames")
    add_device_option(p)
    add_threads_option(p)
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.csv:
        check_csv_to_append(args.csv)
    start_threads(args.threads)
    kalman = None
    if not args.no_track:
        kalman = DepthKalman(args.process_noise, measurement_sigma_um=args.sigma, gate=args.gate)
    estimator = DepthEstimator.from_checkpoint(
        args.checkpoint, device=args.device, reference=load_reference(args)
    )
    source = open_live_source(
        args.source,
        fps=args.fps,
        idle_timeout_s=args.idle_timeout,
        new_only=args.new_only,
        give_up_s=args.give_up,
    )
    summary = watch(
        source,
        estimator,
        track=not args.no_track,
        kalman=kalman,
        csv_path=args.csv,
        out=None if args.quiet else sys.stdout,
        max_frames=args.max_frames,
        log=sys.stderr,
        label=args.source,
    )
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary.statuses.items())) or "none"
    end = " (interrupted)" if summary.interrupted else ""
    where = f" -> {summary.csv_path}" if summary.csv_path else ""
    bad = f"; {summary.n_bad_frames} bad frame(s), {summary.n_bad_files} unreadable file(s)"
    print(
        f"{summary.n_frames} frame(s) in {summary.seconds:.1f} s: {counts}{bad}{where}{end}",
        file=sys.stderr,
    )
    return 1 if summary.n_bad_frames else 0
