"""``microdepth grid``: draw the robot box and grid cells over a frame."""

from __future__ import annotations

import argparse

from microdepth.cli._features import add_grid_option
from microdepth.report import grid_overlay_for_file


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "grid",
        help="draw the adaptive (or uniform) grid over a frame, as PNG",
        description="Fine cells in cyan, coarse cells in amber (dashed), the robot box in red.",
    )
    p.add_argument("frame", metavar="FRAME", help="frame file")
    add_grid_option(p)
    p.add_argument(
        "--preprocess",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="draw on the preprocessed 224x224 ROI the model sees (default: yes)",
    )
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out, found = grid_overlay_for_file(
        args.frame, args.out, grid=args.grid, preprocess=args.preprocess
    )
    print(f"wrote {out}" + ("" if found else " (no robot found: the box is the whole frame)"))
    return 0
