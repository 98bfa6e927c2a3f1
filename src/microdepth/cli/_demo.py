"""``microdepth demo``: the main job on the built-in default data."""

from __future__ import annotations

import argparse

from microdepth.experiments import run_demo


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the main job on the built-in data",
        description=(
            "Run the main job on the built-in data: the physics features (features.csv) and "
            "grid overlays of the six real sample frames, then a small version of the paper's "
            "experiment on one simulated robot (ResNet-18 with and without the physics branch "
            "and the physics branch alone, both splits; a few minutes on two CPU cores) with "
            "its report.md, all in --out."
        ),
    )
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    result = run_demo(args.out)
    for name, path in result.files.items():
        print(f"{name:>24}: {path}")
    for note in result.notes:
        print(f"note: {note}")
    return 0
