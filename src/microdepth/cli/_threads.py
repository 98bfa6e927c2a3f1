"""The ``--threads`` option of the commands that run a model, and its one line at the start."""

from __future__ import annotations

import argparse
import sys

from microdepth._threads import set_threads
from microdepth.cli._args import positive_int


def add_threads_option(parser: argparse.ArgumentParser) -> None:
    """Add ``--threads N`` (an integer >= 1; default: `microdepth._threads.choose_threads`)."""
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        metavar="N",
        help="CPU threads for torch and the focus-measure kernel (default: the cores less one, "
        "at least 1, so that other programs on the machine do not stall the run; "
        "OMP_NUM_THREADS instead when it is set)",
    )


def start_threads(requested: int | None) -> int:
    """Apply ``--threads`` (`microdepth._threads.set_threads`), print its one line to stderr,
    and return the count."""
    choice = set_threads(requested)
    print(choice.describe(), file=sys.stderr)
    return choice.threads
