"""``microdepth reference``: a z-stack reference file from a recorded stack."""

from __future__ import annotations

import argparse
import sys

from microdepth.cli._args import finite_float, int_at_least, nonzero_float, positive_float
from microdepth.reference import MAX_CHI2, ZStackReference


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reference",
        help="build a z-stack reference of a robot for depth refinement (predict --reference)",
        description=(
            "Build a reference file from a z-stack of one robot pose (a TIFF stack, z from its "
            "metadata or --z-step; or an OTMR folder of one scan): the stack is checked "
            "(depths, focus inside it, no drift), cropped about the robot, smoothed along z "
            "and written as one .safetensors file. predict --reference REF then refines each "
            "frame's depth against it."
        ),
    )
    p.add_argument("stack", help="TIFF z-stack or OTMR folder of one pose")
    p.add_argument("--out", required=True, help="reference file to write (.safetensors)")
    p.add_argument(
        "--z-step", type=nonzero_float, default=None, help="TIFF: um between pages (else metadata)"
    )
    p.add_argument("--z0", type=finite_float, default=0.0, help="TIFF: depth of page 0, um")
    p.add_argument(
        "--patch", type=int_at_least(32), default=None, help="patch side, frame px (default: auto)"
    )
    p.add_argument(
        "--work-px",
        type=int_at_least(32),
        default=96,
        help="largest working patch side; larger patches are binned (default 96)",
    )
    p.add_argument(
        "--smooth", type=positive_float, default=0.5, help="smoothing span along z, um (0.5)"
    )
    p.add_argument(
        "--max-drift",
        type=positive_float,
        default=2.0,
        help="largest drift of the robot within the stack, px (default 2)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    ref = ZStackReference.from_stack(
        args.stack,
        z_step_um=args.z_step,
        z0_um=args.z0,
        patch_px=args.patch,
        smooth_um=args.smooth,
        max_drift_px=args.max_drift,
        work_px=args.work_px,
        max_chi2=MAX_CHI2,
    )
    path = ref.save(args.out)
    m = ref.meta
    print(
        f"{m.n_entries} entries {m.z0_um:g} .. {m.z_max_um:g} um (step {m.z_step_um:g}), "
        f"patch {m.patch_px * m.bin_px} px binned {m.bin_px}x, focus {m.focus_um:g} um, "
        f"drift {m.drift_px:.2f} px -> {path}",
        file=sys.stderr,
    )
    return 0


REFERENCE_HELP = (
    "z-stack reference of the robot (microdepth reference): refine each depth against "
    "it (adds refined_depth_um, refined_sigma_um, match_chi2, match_r2, refined)"
)


def add_reference_option(p: argparse.ArgumentParser, help: str = REFERENCE_HELP) -> None:
    """``--reference REF`` of the commands that estimate depths (predict, watch, lock, evaluate)."""
    p.add_argument("--reference", metavar="REF", help=help)


def load_reference(args: argparse.Namespace) -> ZStackReference | None:
    """The reference of ``--reference`` (None without it)."""
    return ZStackReference.load(args.reference) if args.reference else None
