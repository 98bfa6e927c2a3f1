"""Types and actions for the command line's numeric options (argparse ``type=`` and ``action=``).

Every numeric option of every sub-command takes one of the `Number` types
here. Each reads the option's text with `microdepth.io.parse_number` (the one
rule for numbers written as text: ``1,5``, ``nan``, ``inf`` and ``1_000`` are
refused), then checks its range. A value outside it is argparse's one-line
usage error naming the option, before any work starts::

    microdepth evaluate: error: argument --batch-size: expected an integer >= 1, got '0'

NaN and infinity are never accepted: no option here has a use for them (an
option that means "no limit" says so with 0 or by being left out).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from microdepth.io import parse_number

#: What every ``--device`` option accepts.
DEVICES = ("auto", "cpu", "cuda")

#: Smallest network input side, in pixels: the models refuse smaller images,
#: and the physics features of an image are computed at the side the model sees.
MIN_IMAGE_SIZE = 16


@dataclass(frozen=True)
class Number:
    """An argparse ``type=``: a plain number, optionally an integer, inside a range.

    Attributes
    ----------
    integer : bool
        Whole numbers only (returned as int); otherwise a float.
    low, high : float or None
        Bounds of the range; None for none.
    low_open : bool
        The low bound itself is excluded (``> low``); the high bound is
        always included.
    nonzero : bool
        Zero is excluded (a step that may go either way).
    """

    integer: bool
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    nonzero: bool = False

    @property
    def __name__(self) -> str:  # argparse names a type by it in some messages
        return self.describe()

    def describe(self) -> str:
        """What the option takes, in words: ``an integer >= 1``, ``a number in (0, 1]``."""
        kind = "an integer" if self.integer else "a number"
        if self.low is not None and self.high is not None:
            return f"{kind} in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"
        if self.low is not None:
            return f"{kind} {'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"{kind} <= {self.high:g}"
        return f"a non-zero {kind.split()[-1]}" if self.nonzero else kind

    def __call__(self, text: str) -> float:
        try:
            value = parse_number(text, integer=True) if self.integer else parse_number(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{exc}; expected {self.describe()}") from None
        below = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        above = self.high is not None and value > self.high
        if below or above or (self.nonzero and value == 0):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {text!r}")
        return value


def int_at_least(low: int) -> Number:
    """Integers >= `low`."""
    return Number(integer=True, low=low)


positive_int = int_at_least(1)
nonnegative_int = int_at_least(0)
positive_float = Number(integer=False, low=0.0, low_open=True)
nonnegative_float = Number(integer=False, low=0.0)
finite_float = Number(integer=False)
#: A step that may go up or down, but not stay (z step of a TIFF stack).
nonzero_float = Number(integer=False, nonzero=True)
#: A share: (0, 1].
fraction = Number(integer=False, low=0.0, high=1.0, low_open=True)
#: A network input or ROI side in pixels.
image_size = int_at_least(MIN_IMAGE_SIZE)


class IncreasingPair(argparse.Action):
    """``nargs=2`` action storing ``(LO, HI)`` with LO < HI, or a usage error naming the option."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        if isinstance(values, str) or not isinstance(values, Sequence) or len(values) != 2:
            raise TypeError(f"{type(self).__name__} is for options with nargs=2")
        lo, hi = float(values[0]), float(values[1])
        if not lo < hi:
            parser.error(f"argument {option_string}: expected LO < HI, got {lo:g} {hi:g}")
        setattr(namespace, self.dest, (lo, hi))


def add_device_option(
    parser: argparse.ArgumentParser, *, default: str | None = "auto", what: str = "the model runs"
) -> None:
    """Add the ``--device`` option (auto, cpu or cuda) to `parser`; `what` says what runs there.

    A None default leaves the choice to the command's configuration (auto).
    """
    parser.add_argument(
        "--device",
        choices=DEVICES,
        default=default,
        help=f"where {what}: auto (CUDA when available), cpu or cuda (default auto)",
    )
