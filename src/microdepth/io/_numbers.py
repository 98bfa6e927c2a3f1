"""The one rule for reading a number written as text: a plain decimal number.

Every numeric field read from a file (label depths and scan ids, CSV columns,
TIFF metadata) and every numeric command-line option goes through
`parse_number`, so a value is read the same way everywhere, and a value that
could be misread is refused with the reason instead.

Python's ``float`` and ``int`` accept more than a plain number: ``nan``,
``inf``, ``1_000``, surrounding spaces and digits of other scripts. Each of
those is either not a usable measurement or a sign that the text was written
by other conventions (``1,5`` with a decimal comma is the common case, and
splitting it at the comma gives two wrong numbers), so none is accepted.
"""

from __future__ import annotations

import math
import re
from typing import Literal, overload

_PLAIN_INT = re.compile(r"[+-]?[0-9]+")
_PLAIN_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
#: A decimal comma, possibly after thousands points: 1,5  -1,25  1.000,5
_DECIMAL_COMMA = re.compile(r"[+-]?[0-9][0-9.]*,[0-9]+")
_NOT_FINITE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
#: Written as a number, plain or not: a sign, digit or point first, then digits
#: with points, commas, exponents or underscores; hexadecimal; or a spelling of
#: NaN or infinity (`_NOT_FINITE`).
_NUMBER_LIKE = re.compile(r"(?=.*[0-9])[-+]?[0-9.][-+0-9.,_eE]*|[-+]?0[xX][0-9a-fA-F_]+")


@overload
def parse_number(text: str, *, integer: Literal[True]) -> int: ...


@overload
def parse_number(text: str, *, integer: Literal[False] = ...) -> float: ...


def parse_number(text: str, *, integer: bool = False) -> float:
    """Read `text` as a plain number, or raise ValueError saying why it is not one.

    A plain number is ASCII digits with an optional sign, an optional decimal
    point and an optional exponent, and nothing around it: ``3``, ``-0.5``,
    ``+2``, ``3.``, ``.5``, ``1e-3``, ``2.5E+4``. Refused: decimal commas
    (``1,5``), NaN and infinity in any spelling, digit separators
    (``1_000``), hexadecimal (``0x10``), surrounding spaces, empty text and
    a value too large for a float (``1e999``).

    Parameters
    ----------
    text : str
        The text as found (a token, a CSV cell, a metadata value, an option).
    integer : bool
        Require an integer: digits with an optional sign only (``2.0`` and
        ``1e3`` are refused).

    Returns
    -------
    float, or int when `integer` is true.

    Raises
    ------
    ValueError
        With a message that starts with the text quoted and says what is
        wrong, e.g. ``'1,5' is not a plain number: decimal commas are not
        accepted (write 1.5)``; callers put the field's name in front.

    Examples
    --------
    >>> parse_number("-1.25"), parse_number("+2", integer=True)
    (-1.25, 2)
    >>> parse_number("0,5")
    Traceback (most recent call last):
    ...
    ValueError: '0,5' is not a plain number: decimal commas are not accepted (write 0.5)
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_number reads text, got {type(text).__name__}")
    if integer and _PLAIN_INT.fullmatch(text):
        return int(text)
    if not integer and _PLAIN_FLOAT.fullmatch(text):
        value = float(text)
        if math.isinf(value):
            raise ValueError(f"{text!r} is too large for a finite number")
        return value
    raise ValueError(_why_not(text, integer))


def looks_like_number(text: str) -> bool:
    """Whether `text` is written as a number, plain or not (``1,5``, ``nan``, ``1e3``).

    Lets a reader tell a number it must refuse from a word it may skip (a
    header, a name).
    """
    return bool(_NUMBER_LIKE.fullmatch(text) or _NOT_FINITE.fullmatch(text))


def _why_not(text: str, integer: bool) -> str:
    kind = "an integer" if integer else "a plain number"
    if not text.strip():
        return f"{text!r} is empty; expected {kind}"
    if text != text.strip():
        return f"{text!r} has spaces around it; expected {kind}"
    if _NOT_FINITE.fullmatch(text):
        return f"{text!r} is not a finite number"
    if _DECIMAL_COMMA.fullmatch(text):
        plain = text.replace(",", ".")
        single = text.count(",") == 1 and "." not in text
        hint = f" (write {plain})" if single and not integer else ""
        return f"{text!r} is not {kind}: decimal commas are not accepted{hint}"
    if integer and _PLAIN_FLOAT.fullmatch(text):
        return f"{text!r} is not an integer"
    example = "like 3 or -1" if integer else "like -1.25, 3 or 2e-3"
    return f"{text!r} is not {kind} ({example})"
