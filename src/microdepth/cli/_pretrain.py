"""``microdepth pretrain``: rebuild the shipped simulator-pretrained start."""

from __future__ import annotations

import argparse

from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.pretrained import package_folder
from microdepth.train import PretrainSettings, pretrain


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    s = PretrainSettings()
    p = subparsers.add_parser(
        "pretrain",
        help="rebuild the simulator-pretrained start that --weights pretrained and calibrate use",
        description=(
            f"Render {s.n} domain-randomised frames (procedural and named robots, wide optics, "
            f"aberrations, LED spectra, cameras, JPEG; depths {s.z_range_um[0]:g} .. "
            f"{s.z_range_um[1]:g} um) into --data unless it holds them, train the CPU default "
            f"model on them for {s.minutes:g} minutes, and write the weights to --dest."
        ),
    )
    p.add_argument("--data", default="data/pretrain", help="simulated set (default data/pretrain)")
    p.add_argument("--out", default="runs/pretrained", help="run folder (default runs/pretrained)")
    p.add_argument(
        "--dest", default=str(package_folder()),
        help="file or folder for generalist.safetensors (default: the installed package's)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    threads = start_threads(args.threads)
    path = pretrain(args.data, args.out, args.dest, threads=threads, progress=not args.no_progress)
    print(f"pretrained start: {path}")
    return 0
