"""``microdepth predict``: depths of frame files into a CSV (see `microdepth.predict`)."""

from __future__ import annotations

import argparse
import sys


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict",
        help="predict depths of frames, folders or TIFF stacks into a CSV",
        description=(
            "Predict the depth of every frame (files, folders of frames, multi-page TIFF "
            "stacks) with a checkpoint; write file, frame index, depth_um and the robot box "
            "in frame pixels to a CSV. Bad files are listed at the end and make the exit "
            "status non-zero; good rows are kept. --onnx PATH also exports the model."
        ),
    )
    p.add_argument("inputs", nargs="*", metavar="FRAME_OR_DIR_OR_TIFF")
    p.add_argument("--checkpoint", required=True, help="run folder or .safetensors file")
    p.add_argument("--out", help="CSV to write (default: print to stdout)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--onnx", help="also export the model to this .onnx file")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import csv

    from microdepth._errors import ConfigError
    from microdepth.predict import CSV_COLUMNS, DepthEstimator, export_onnx, predict_files

    if not args.inputs and not args.onnx:
        raise ConfigError("give frames, folders or TIFF stacks to predict (or --onnx PATH)")
    if args.onnx:
        path = export_onnx(args.checkpoint, args.onnx)
        print(f"exported {path}", file=sys.stderr)
        if not args.inputs:
            return 0
    estimator = DepthEstimator.from_checkpoint(args.checkpoint, device=args.device)
    table = predict_files(
        estimator, args.inputs, batch_size=args.batch_size, progress=not args.no_progress
    )
    if args.out:
        table.write_csv(args.out)
        print(f"{len(table.rows)} frame(s) -> {args.out}", file=sys.stderr)
    else:
        writer = csv.DictWriter(sys.stdout, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(table.rows)
    if table.failed:
        print(f"{len(table.failed)} file(s) failed:", file=sys.stderr)
        for name, problem in table.failed:
            print(f"  {name}: {problem}", file=sys.stderr)
        return 1
    return 0
