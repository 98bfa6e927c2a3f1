"""``microdepth reproduce``: the paper's table, grid ablation and data-size study."""

from __future__ import annotations

import argparse
import shlex
from typing import Any

from microdepth.cli._args import add_device_option, image_size, nonnegative_int, positive_int
from microdepth.experiments import PRESETS, ReproduceConfig, reproduce

STUDIES = ("table", "ablation", "datasize")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's Table I, grid ablation and data-size study",
        description=(
            "Train every method of the paper's Table I on three robots (simulated, or your "
            "recordings with --data), the grid ablation and the training-data-size study on "
            "robot 1, for random and blocked splits; write CSVs, figures and report.md. "
            "Running the same command again skips finished runs and resumes interrupted ones. "
            "Presets: quick (for a 2-core CPU: 48 px input, 200 frames per robot, 4 epochs, "
            "three seeds), paper (the paper's settings, for a GPU), demo (the small version "
            "`microdepth demo` runs)."
        ),
    )
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick", help="default quick")
    p.add_argument(
        "--data",
        nargs="+",
        metavar="DIR",
        help="one dataset per robot (OTMR folder, CSV manifest or TIFF stack), in table order; "
        "default: simulate spring, cross4 and dumbbell",
    )
    p.add_argument("--out", help="output folder (default runs/reproduce-<preset>)")
    p.add_argument(
        "--seeds", type=nonnegative_int, nargs="+", help="seeds of every study (override)"
    )
    p.add_argument("--methods", nargs="+", metavar="MODEL", help="Table I rows (override)")
    p.add_argument(
        "--robots", nargs="+", metavar="ROBOT", help="robots to simulate, robot 1 first (override)"
    )
    p.add_argument(
        "--splits", nargs="+", choices=("random", "blocked"), help="splits of every study"
    )
    p.add_argument(
        "--studies",
        nargs="+",
        choices=STUDIES,
        help="which studies to run (default all: table ablation datasize)",
    )
    p.add_argument("--epochs", type=positive_int, help="epochs of every run (override)")
    p.add_argument("--image-size", type=image_size, help="network input side (override)")
    p.add_argument(
        "--frames", type=positive_int, help="simulated frames per robot, 8 or more (override)"
    )
    add_device_option(p, default=None, what="the models run")
    p.add_argument(
        "--jobs",
        type=positive_int,
        help="training runs in parallel processes (default: the preset's)",
    )
    p.add_argument(
        "--threads",
        type=nonnegative_int,
        help="torch threads per run; 0 or none: cores divided by jobs",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _command_line(args: argparse.Namespace) -> str:
    """The command as given, rebuilt from the parsed options (for the report)."""
    parts = ["microdepth", "reproduce", "--preset", args.preset]
    if args.data:
        parts += ["--data", *args.data]
    for flag in ("out", "epochs", "image_size", "frames", "device", "jobs", "threads"):
        value = getattr(args, flag)
        if value is not None:
            parts += [f"--{flag.replace('_', '-')}", str(value)]
    for flag in ("seeds", "methods", "robots", "splits", "studies"):
        values = getattr(args, flag)
        if values:
            parts += [f"--{flag}", *map(str, values)]
    if args.no_progress:
        parts.append("--no-progress")
    return " ".join(shlex.quote(p) for p in parts)


def config_from_args(args: argparse.Namespace) -> ReproduceConfig:
    """The `ReproduceConfig` the parsed options ask for: the preset, then the overrides.

    ``--seeds`` and ``--splits`` apply to every study; ``--studies`` leaves
    out the others (no Table I methods, ablation grids or data-size methods);
    ``--epochs``, ``--image-size`` and ``--device`` go into the recipe.
    """
    overrides: dict[str, Any] = {}
    studies: dict[str, dict[str, Any]] = {"ablation": {}, "datasize": {}}
    if args.data:
        overrides["data"] = tuple(args.data)
    if args.out:
        overrides["out"] = args.out
    if args.seeds:
        overrides.update(seeds=tuple(args.seeds), method_seeds={})
        for settings in studies.values():
            settings["seeds"] = tuple(args.seeds)
    if args.methods:
        overrides["methods"] = tuple(args.methods)
    if args.robots:
        overrides["robots"] = tuple(args.robots)
    if args.splits:
        overrides["splits"] = tuple(args.splits)
        for settings in studies.values():
            settings["splits"] = tuple(args.splits)
    if args.studies:
        if "table" not in args.studies:
            overrides["methods"] = ()
        if "ablation" not in args.studies:
            studies["ablation"]["grids"] = ()
        if "datasize" not in args.studies:
            studies["datasize"]["methods"] = ()
    overrides.update({name: values for name, values in studies.items() if values})
    recipe = {"epochs": args.epochs, "image_size": args.image_size, "device": args.device}
    overrides.update({k: v for k, v in recipe.items() if v is not None})
    if args.frames is not None:
        overrides["simulation"] = {"frames_per_robot": args.frames}
    if args.jobs is not None:
        overrides["jobs"] = args.jobs
    if args.threads is not None:
        overrides["threads"] = args.threads
    if args.no_progress:
        overrides["progress"] = False
    return ReproduceConfig.preset_config(args.preset, **overrides)


def run(args: argparse.Namespace) -> int:
    result = reproduce(config_from_args(args), command=_command_line(args))
    print(
        f"{len(result.runs)} runs ({result.trained} trained, {result.skipped} already done) "
        f"in {result.seconds / 60:.1f} min"
    )
    for c in result.claims:
        verdict = "holds" if c.holds else "does not hold"
        print(f"{c.split:>7}: {c.claim}: {c.observed} -> {verdict} (seeds: {c.seeds})")
    print(f"report: {result.report}")
    return 0
