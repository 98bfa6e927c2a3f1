"""The one JSON text writer: strict JSON, a number that is not finite written as ``null``.

Python's `json` module writes NaN and Infinity as ``NaN`` / ``Infinity``,
which are not JSON: other readers (JavaScript, jq, most JSON libraries)
refuse the file. Every record microdepth writes (``run.json``,
``evaluation.json``, ``evaluate --json``, checkpoint metadata) goes through
`dumps`, which maps non-finite floats to None first and then refuses any that
remain (``allow_nan=False``).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import numpy as np

__all__ = ["dumps", "finite_or_none"]


def finite_or_none(value: Any) -> Any:
    """``value`` with every float that is not finite replaced by None, recursively.

    Mappings and sequences are copied (tuples become lists), NumPy scalars and
    arrays become Python numbers and lists, paths become strings.
    """
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return finite_or_none(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_none(v) for v in value]
    if isinstance(value, PurePath | os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot write a {type(value).__name__} as JSON: {value!r}")


def dumps(value: Any, *, indent: int | None = None, sort_keys: bool = False) -> str:
    """Strict JSON text of ``value``: non-finite floats as ``null`` (see `finite_or_none`)."""
    return json.dumps(finite_or_none(value), indent=indent, sort_keys=sort_keys, allow_nan=False)
