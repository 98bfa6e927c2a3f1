"""``microdepth models``: every registered model with its size and cost."""

from __future__ import annotations

import argparse

from microdepth import _json
from microdepth.cli._args import image_size
from microdepth.cost import model_table


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "models",
        help="list the registered models with parameters and GFLOPs",
        description=(
            "List every registered model with its parameter count (millions) and "
            "GFLOPs at the given input size. GFLOPs are multiply-accumulates per frame "
            "as thop counts them, the convention of the paper's Table I."
        ),
    )
    parser.add_argument(
        "--image-size", type=image_size, default=224, help="input side in px (default 224)"
    )
    parser.add_argument("--grid", default="adaptive", help="physics grid (default adaptive)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rows = model_table(image_size=args.image_size, grid=args.grid)
    if args.json:
        print(_json.dumps({"image_size": args.image_size, "grid": args.grid, "models": rows}))
        return 0
    print(f"{'model':<18} {'params (M)':>10} {'GFLOPs':>7}  notes")
    for row in rows:
        if row.get("error"):
            print(f"{row['name']:<18} {'-':>10} {'-':>7}  unavailable: {row['error']}")
            continue
        print(f"{row['name']:<18} {row['params_m']:>10.2f} {row['gflops']:>7.2f}  {row['notes']}")
    print(
        f"\nat {args.image_size}x{args.image_size}; GFLOPs = thop multiply-accumulates / 1e9 "
        "(focus maps and grid pooling are not layers thop counts)"
    )
    return 0
