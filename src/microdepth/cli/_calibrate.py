"""``microdepth calibrate``: fit a depth model to a lab's z-stacks of a new robot or microscope."""

from __future__ import annotations

import argparse
import sys

from microdepth.cli._args import nonnegative_int, positive_float, positive_int
from microdepth.cli._evaluate import fmt, print_bound
from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.finetune import DEFAULT_MINUTES, CalibrateConfig, Calibration, calibrate
from microdepth.report import evaluation_figures


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="fit a model to z-stacks of a new robot or microscope, from the pretrained start",
        description=(
            "Check one or a few z-stacks (TIFF stacks with z metadata or --z-step, or OTMR "
            "folders; a folder of several scans is one stack per scan), fine-tune the shipped "
            "simulator-pretrained model on them within a short budget, and print the RMSE on "
            "held-out stacks per depth band beside the Cramer-Rao bound of the nearest "
            "simulated set-up. The run folder works with predict, watch, lock and napari."
        ),
    )
    p.add_argument("stacks", nargs="+", help="z-stacks: .tif files or OTMR folders")
    p.add_argument("--out", default="runs/calibrate", help="run folder (default runs/calibrate)")
    p.add_argument(
        "--z-step", type=positive_float, help="z step (um) of TIFF stacks without z metadata"
    )
    p.add_argument(
        "--start", default="pretrained",
        help="pretrained (the shipped generalist, default), none (random weights) or a checkpoint",
    )  # fmt: skip
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--minutes", type=positive_float, default=DEFAULT_MINUTES,
        help=f"training budget in minutes (default {DEFAULT_MINUTES:g})",
    )  # fmt: skip
    budget.add_argument("--epochs", type=positive_int, help="a number of epochs instead of minutes")
    p.add_argument(
        "--held-out", type=positive_int,
        help="stacks held out for the evaluation (default a quarter of them, at least one)",
    )  # fmt: skip
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of split and training")
    p.add_argument(
        "--device",
        default="auto",
        choices=("auto", "cpu", "cuda"),
        help="where to train (auto: CUDA when available)",
    )
    p.add_argument("--no-bound", action="store_true", help="skip the Cramer-Rao bound")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_threads_option(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = CalibrateConfig(
        stacks=tuple(args.stacks), out=args.out, z_step_um=args.z_step, start=args.start,
        minutes=None if args.epochs else args.minutes, epochs=args.epochs,
        held_out=args.held_out, seed=args.seed, threads=start_threads(args.threads),
        device=args.device, progress=not args.no_progress, bound=not args.no_bound,
    )  # fmt: skip
    cal = calibrate(cfg)
    evaluation_figures(cal.evaluation)
    report(cal)
    return 0


def report(cal: Calibration) -> None:
    """Print what was held out, the held-out metrics, the bands against the bound and the run."""
    ev = cal.evaluation
    m = ev.metrics
    print(f"{len(cal.stacks)} stack(s); held out: {', '.join(cal.held_out) or '-'}")
    if cal.same_pose:
        print(
            "warning: one stack, so the held-out frames are of the same pose; give more stacks "
            "for a figure on other poses",
            file=sys.stderr,
        )
    print(
        f"held-out MSE {fmt(m['mse'])} um^2  RMSE {fmt(m['rmse'])} um  R^2 {fmt(m['r2'])}  "
        f"n={m['n']}"
    )
    if ev.bound is not None:
        print_bound(ev.bound)
    else:
        print("depth band (um)        n       RMSE")
        for b in ev.bands:
            print(f"{b['lo_um']:8.3f} .. {b['hi_um']:8.3f}  {b['n']:5d} {fmt(b['mse'] ** 0.5):>10}")
    for path in ev.plots:
        print(f"plot: {path}")
    print(f"checkpoint: {cal.run} (predict, watch, lock and napari take it)")
