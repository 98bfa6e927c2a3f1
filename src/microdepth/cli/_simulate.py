"""``microdepth simulate``: render a synthetic z-scan dataset in the OTMR layout."""

from __future__ import annotations

import argparse

from microdepth.cli._args import (
    IncreasingPair,
    finite_float,
    int_at_least,
    nonnegative_int,
    positive_float,
    positive_int,
)
from microdepth.simulate import list_robots, simulate_dataset
from microdepth.simulate._render import MIN_SIZE


def add_optics_options(p: argparse.ArgumentParser) -> None:
    """Add the options of a simulated setup, shared by ``simulate`` and ``limit``.

    They are ``--robot``, ``--z-range``, ``--size``, ``--preset``, ``--device``
    (of the optics) and ``--quiet``.
    """
    p.add_argument("--robot", default="spring", help=f"robot type: {', '.join(list_robots())}")
    p.add_argument(
        "--z-range", type=finite_float, nargs=2, action=IncreasingPair, default=(-8.0, 8.0),
        metavar=("LO", "HI"), help="depth range in um, LO < HI (default -8 8)",
    )  # fmt: skip
    p.add_argument(
        "--size",
        type=int_at_least(MIN_SIZE),
        default=256,
        help=f"frame side in pixels, >= {MIN_SIZE} (default 256)",
    )
    p.add_argument("--preset", choices=("fast", "hifi"), default="fast", help="optics preset")
    p.add_argument("--device", default="cpu", help="torch device for the optics (cpu, cuda)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="render synthetic brightfield frames of a microrobot at known depths",
        description=(
            "Render z-scans of a transparent microrobot with a wave-optics simulator and "
            "write PNG frames, labels.txt and simulation.json into --out."
        ),
    )
    add_optics_options(p)
    p.add_argument("--n", type=positive_int, required=True, help="number of frames")
    p.add_argument("--out", required=True, help="output folder (empty or a previous output)")
    p.add_argument(
        "--z-step", type=positive_float, default=None, help="piezo step in um (default: uniform)"
    )
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--frames-per-scan", type=positive_int, default=None,
        help="frames per pose (default 20, or every step with --z-step)",
    )  # fmt: skip
    p.add_argument(
        "--ranges", choices=("lab", "wide"), default="lab",
        help="parameter ranges: lab set-ups (default) or wide domain randomisation (more "
        "objectives, condensers, tilt, aberrations, LED spectra, JPEG); with --robot random "
        "every scan is a new procedural robot",
    )  # fmt: skip
    p.add_argument(
        "--overwrite", action="store_true", help="allow a non-empty folder that is not an output"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    summary = simulate_dataset(
        args.out,
        robot=args.robot,
        n=args.n,
        z_range=(args.z_range[0], args.z_range[1]),
        z_step=args.z_step,
        seed=args.seed,
        size=args.size,
        preset=args.preset,
        frames_per_scan=args.frames_per_scan,
        ranges=args.ranges,
        overwrite=args.overwrite,
        device=args.device,
        progress=not args.quiet,
    )
    print(
        f"wrote {summary.n_frames} frames in {summary.n_scans} scans to {summary.out_dir} "
        f"({summary.labels.name}, {summary.metadata.name})"
    )
    return 0
