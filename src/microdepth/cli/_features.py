"""``microdepth features``: physics features of frame files to a CSV table."""

from __future__ import annotations

import argparse
import sys

from microdepth.io import list_frames, write_csv
from microdepth.physics import feature_names, features_for_files


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "features",
        help="six focus measures per grid cell of each frame, as CSV",
        description="Write one row per frame: `file`, then c{cell:02d}_{metric} columns.",
    )
    p.add_argument(
        "paths", nargs="+", metavar="FRAME_OR_DIR", help="frame files or folders of frames"
    )
    p.add_argument(
        "--grid", default="adaptive", help="adaptive (default), adaptive:FxC or uniform:N"
    )
    p.add_argument(
        "--preprocess",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the preprocessing chain (Wiener, robot-centred ROI, resize) first (default: yes)",
    )
    p.add_argument(
        "--image-size", type=int, default=224, help="side after preprocessing (default 224)"
    )
    p.add_argument("--out", required=True, help="CSV file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = feature_names(args.grid)
    paths = list_frames(args.paths)
    if not paths:
        print(
            "microdepth features: error: no frame files found in the given paths", file=sys.stderr
        )
        return 2
    table = features_for_files(
        paths, args.grid, preprocess=args.preprocess, out_size=args.image_size, progress=True
    )
    rows = (
        [str(p), *(float(v) for v in f.ravel())]
        for p, f in zip(table.files, table.features, strict=True)
    )
    write_csv(args.out, ["file", *names], rows)
    print(f"wrote {len(table.files)} row(s) x {len(names)} features to {args.out}")
    missed = [str(p) for p, found in zip(table.files, table.found, strict=True) if not found]
    if missed:
        listed = ", ".join(missed)
        print(f"note: no robot found in {len(missed)} frame(s), whole-frame box used: {listed}")
    if table.failures:
        print(f"{len(table.failures)} bad file(s) skipped:", file=sys.stderr)
        for path, problem in table.failures:
            print(f"  {path}: {problem}", file=sys.stderr)
        return 1
    return 0
