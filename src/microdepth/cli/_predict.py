"""``microdepth predict``: depths of frame files into a CSV (see `microdepth.predict`)."""

from __future__ import annotations

import argparse
import sys

from microdepth._errors import ConfigError
from microdepth.cli import print_failures
from microdepth.cli._args import add_device_option, nonnegative_float, positive_float, positive_int
from microdepth.cli._paths import check_output_file
from microdepth.cli._reference import add_reference_option, load_reference
from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.export import export_onnx
from microdepth.predict import DepthEstimator, predict_files


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict",
        help="predict depths of frames, folders or TIFF stacks into a CSV",
        description=(
            "Predict the depth of every frame (files, folders of frames, multi-page TIFF "
            "stacks) with a checkpoint; write file, frame index, depth_um, sigma_um, status "
            "(ok, no_robot, multiple, cut_by_edge, out_of_range) and the robot box in frame "
            "pixels to a CSV. --track filters the depths over the frames in the order given "
            "(a constant-velocity Kalman filter). Bad files are listed at the end and make "
            "the exit status non-zero; good rows are kept. --onnx PATH also exports the model."
        ),
    )
    p.add_argument(
        "inputs",
        nargs="*",
        metavar="FRAME_OR_DIR_OR_TIFF",
        help="frame files, folders of frames or multi-page TIFF stacks",
    )
    p.add_argument("--checkpoint", required=True, help="run folder or .safetensors file")
    p.add_argument("--out", help="CSV to write (default: print to stdout)")
    p.add_argument(
        "--batch-size", type=positive_int, default=32, help="frames per forward pass (default 32)"
    )
    add_device_option(p)
    add_threads_option(p)
    p.add_argument("--onnx", help="also export the model to this .onnx file")
    p.add_argument(
        "--track",
        action="store_true",
        help="Kalman-filter the depths over the frames, in the order given (adds time_s, "
        "filtered_depth_um, filtered_sigma_um)",
    )
    p.add_argument(
        "--fps", type=positive_float, default=None, help="frame rate for --track (default 1)"
    )
    p.add_argument(
        "--process-noise",
        type=nonnegative_float,
        default=10.0,
        help="--track: acceleration noise density q in um^2/s^3 (default 10; larger follows "
        "fast moves more closely, smaller smooths more)",
    )
    p.add_argument(
        "--no-checks",
        action="store_true",
        help="skip the frame checks (no_robot, multiple, cut_by_edge); out_of_range stays",
    )
    add_reference_option(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.inputs and not args.onnx:
        raise ConfigError("give frames, folders or TIFF stacks to predict (or --onnx PATH)")
    for option, path in (("--out", args.out), ("--onnx", args.onnx)):
        if path:
            check_output_file(path, option)
    start_threads(args.threads)
    if args.onnx:
        path = export_onnx(args.checkpoint, args.onnx)
        print(f"exported {path}", file=sys.stderr)
        if not args.inputs:
            return 0
    if args.fps is not None and not args.track:
        print("note: --fps is for --track; ignored without it", file=sys.stderr)
    reference = load_reference(args)
    estimator = DepthEstimator.from_checkpoint(
        args.checkpoint, device=args.device, check_frames=not args.no_checks, reference=reference
    )
    table = predict_files(
        estimator,
        args.inputs,
        batch_size=args.batch_size,
        progress=not args.no_progress,
        track=args.track,
        fps=1.0 if args.fps is None else args.fps,
        process_noise=args.process_noise,
    )
    if args.out:
        table.write_csv(args.out)
        print(f"{len(table.rows)} frame(s) -> {args.out}", file=sys.stderr)
    else:
        table.write(sys.stdout)
    refused = sum(r["status"] != "ok" for r in table.rows)
    if refused:
        print(f"{refused} frame(s) with a status other than ok", file=sys.stderr)
    if table.failed:
        where = [(failure.where, failure.problem) for failure in table.failed]
        print_failures("file(s) or page(s) failed", where)
        return 1
    return 0
