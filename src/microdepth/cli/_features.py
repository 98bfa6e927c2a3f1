"""``microdepth features``: physics features of frame files to a CSV table."""

from __future__ import annotations

import argparse
import sys

from microdepth.cli import print_failures
from microdepth.cli._args import MIN_IMAGE_SIZE, image_size
from microdepth.io import list_frames, write_csv
from microdepth.physics import feature_names, features_for_files


def add_grid_option(p: argparse.ArgumentParser) -> None:
    """Add ``--grid``: the grid spec `physics.grids.parse_grid` reads (shared with ``grid``)."""
    p.add_argument(
        "--grid", default="adaptive", help="adaptive (default), adaptive:FxC or uniform:N"
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "features",
        help="six focus measures per grid cell of each frame, as CSV",
        description=(
            "Compute the six focus measures on every grid cell of each frame and write one "
            "CSV row per frame: the file, then one c<cell>_<measure> column per cell and "
            "measure. Bad files are listed at the end and make the exit status non-zero."
        ),
    )
    p.add_argument(
        "paths", nargs="+", metavar="FRAME_OR_DIR", help="frame files or folders of frames"
    )
    add_grid_option(p)
    p.add_argument(
        "--measures",
        choices=("paper", "signed"),
        default="paper",
        help="paper (default: the six focus measures) or signed (those and contrast, curvature: "
        "two measures odd in z)",
    )
    p.add_argument(
        "--preprocess",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the preprocessing chain (Wiener, robot-centred ROI, resize) first (default: yes)",
    )
    p.add_argument(
        "--image-size",
        type=image_size,
        default=224,
        help=f"side after preprocessing, >= {MIN_IMAGE_SIZE} px (default 224)",
    )
    p.add_argument("--out", required=True, help="CSV file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = feature_names(args.grid, args.measures)
    paths = list_frames(args.paths)
    if not paths:
        print(
            "microdepth features: error: no frame files found in the given paths", file=sys.stderr
        )
        return 2
    table = features_for_files(
        paths,
        args.grid,
        preprocess=args.preprocess,
        out_size=args.image_size,
        progress=True,
        measures=args.measures,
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
        print_failures("bad file(s) skipped", table.failures)
        return 1
    return 0
