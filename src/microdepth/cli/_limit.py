"""``microdepth limit``: the physical limit of depth precision of a simulated setup."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from microdepth.cli._args import MIN_IMAGE_SIZE, Number, int_at_least, positive_float
from microdepth.cli._paths import check_output_folder
from microdepth.cli._simulate import add_optics_options
from microdepth.report import plot_bound
from microdepth.simulate import depth_crlb, write_bound

#: Network input sides the bound is computed at: up to twice the 256 px ROI.
INPUT_SIDE = Number(integer=True, low=MIN_IMAGE_SIZE, high=512)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "limit",
        help="Cramer-Rao lower bound on depth of a simulated robot (the physical limit)",
        description=(
            "Compute the Cramer-Rao lower bound on the depth z of a simulated robot from the "
            "wave-optics simulator and the camera's noise, with the pose known and unknown, "
            "at full resolution and at the network's input, and write limit.csv, limit.json "
            "and limit.png into --out."
        ),
    )
    add_optics_options(p)
    p.add_argument(
        "--n-depths",
        type=int_at_least(2),
        default=20,
        help="depths from LO to HI of --z-range, 2 or more (default 20)",
    )
    p.add_argument(
        "--photons", type=positive_float, default=None,
        help="photo-electrons per pixel at the background level (default: the camera's, 790)",
    )  # fmt: skip
    p.add_argument(
        "--image-size", type=INPUT_SIDE, default=224,
        help="network input side after the 256 px ROI, in [16, 512] (default 224; a larger "
        "side only interpolates the ROI, at a cost that grows with its square)",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def _span(values: np.ndarray) -> str:
    finite = values[np.isfinite(values)] * 1e3
    if finite.size == 0:
        return "inf"
    return f"{np.min(finite):.3g}-{np.max(finite):.3g} nm (median {np.median(finite):.3g})"


def run(args: argparse.Namespace) -> int:
    check_output_folder(args.out)
    lo, hi = args.z_range
    bound = depth_crlb(
        args.robot,
        np.linspace(lo, hi, args.n_depths),
        photons_per_pixel=args.photons,
        image_size=args.image_size,
        size=args.size,
        preset=args.preset,
        device=args.device,
        progress=not args.quiet,
    )
    paths = [*write_bound(bound, args.out), plot_bound(bound, Path(args.out) / "limit.png")]
    s = bound.settings
    print(
        f"{s.robot}, {s.photons_per_pixel:.0f} photons per background pixel, "
        f"z {lo:g}..{hi:g} um, {args.n_depths} depths"
    )
    print(f"  {s.size} px, pose known:    {_span(bound.crlb_known_um)}")
    print(f"  {s.size} px, pose unknown:  {_span(bound.crlb_full_um)}")
    print(f"  input {s.image_size} px, known:   {_span(bound.input_known_um)}")
    print(f"  input {s.image_size} px, unknown: {_span(bound.input_full_um)}")
    print("wrote " + ", ".join(str(path) for path in paths))
    return 0
