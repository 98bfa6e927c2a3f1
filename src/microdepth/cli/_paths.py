"""Checks of the command line's output paths, before any work starts.

A folder option given a file (or a file option given a folder) would fail
only when the result is written, minutes later, with a traceback; these
checks say so in one line (`ConfigError`, naming the option and the path)
before the command reads or computes anything.
"""

from __future__ import annotations

import codecs
import os
from pathlib import Path

from microdepth._errors import ConfigError


def _first_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists."""
    for p in (path, *path.parents):
        if p.exists():
            return p
    return Path(".")


def _parent_is_folder(path: Path, option: str) -> None:
    above = _first_existing(path.parent)
    if not above.is_dir():
        raise ConfigError(f"{option} {path}: {above} is a file, so no folder can be made below it")


def check_output_folder(path: str | os.PathLike[str], option: str = "--out") -> None:
    """Refuse a folder option whose path is an existing file, or lies below one."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {p}: is a file, not a folder; give a folder to write into")
    _parent_is_folder(p, option)


def check_output_file(path: str | os.PathLike[str], option: str = "--out") -> None:
    """Refuse a file option whose path is an existing folder, or lies below a file."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a folder, not a file; give a file name to write")
    _parent_is_folder(p, option)


def check_csv_to_append(path: str | os.PathLike[str], option: str = "--csv") -> None:
    """`check_output_file`, and an existing non-empty file must be text (a CSV to append to)."""
    check_output_file(path, option)
    p = Path(path)
    if not p.is_file():
        return
    with open(p, "rb") as fh:
        head = fh.read(4096)
    try:  # an incremental decoder: a character cut at the end of the head is no error
        text = codecs.getincrementaldecoder("utf-8")().decode(head, final=False)
    except UnicodeDecodeError:
        text = "\0"
    if "\0" in text:
        raise ConfigError(
            f"{option} {p}: exists and is not a CSV text file (binary data, an image?); "
            "give a .csv file to append to, or a new name"
        )
