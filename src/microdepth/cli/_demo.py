"""``microdepth demo``: the main job on the built-in default data."""

from __future__ import annotations

import argparse

from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.experiments import run_demo


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the main job on the built-in data",
        description=(
            "Run the main job on the built-in data: train the default CPU model (accurate "
            "recipe, resnet-small at 64 px) on simulated z-scans of one robot, measure "
            "it on scans of other poses and optics (heldout/pred_vs_true.png, R^2), predict the "
            "six real sample frames (real_depths.csv) and write their physics features and grid "
            "overlays; a fixed number of epochs, about 3 minutes on two quiet CPU cores (longer "
            "when the machine is busy, with the same result), all in --out."
        ),
    )
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    add_threads_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    result = run_demo(args.out, threads=start_threads(args.threads))
    for name, path in result.files.items():
        print(f"{name:>24}: {path}")
    print(f"held-out R^2: {result.heldout_r2:.4f}")
    for note in result.notes:
        print(f"note: {note}")
    return 0
