"""Markdown building blocks of the reports: a section's lines, tables, the file."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from microdepth.io import atomic_write_text

__all__ = ["Lines", "markdown_table", "write_markdown"]

#: A section of a report: its markdown lines, ending with a blank line.
Lines = list[str]


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub markdown table; floats are written with 4 significant digits."""

    def cell(v: object) -> str:
        if isinstance(v, float):
            return "nan" if v != v else f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def write_markdown(path: str | os.PathLike[str], sections: Iterable[Lines]) -> Path:
    """Write the sections, in order, as one markdown file (atomically)."""
    return atomic_write_text(path, "\n".join(line for section in sections for line in section))
