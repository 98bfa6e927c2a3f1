"""Reading CSV manifests: one row per frame with its path, depth and optional scan and page."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tifffile

from microdepth._errors import DatasetError
from microdepth.io._frames import TIFF_SUFFIXES
from microdepth.io._index import DatasetIndex, Problems
from microdepth.io._numbers import parse_number

_REQUIRED_COLUMNS = ("path", "depth_um")
_KNOWN_COLUMNS = ("path", "depth_um", "scan", "page")


@dataclass
class _Rows:
    """The rows read so far, and what is needed to check the next one."""

    header: list[str]
    base: Path
    paths: list[Path] = field(default_factory=list)
    pages: list[int] = field(default_factory=list)
    depths: list[float] = field(default_factory=list)
    scans: list[int] = field(default_factory=list)
    extra: dict[str, list[str]] = field(default_factory=dict)
    #: (resolved file, page) -> line it was first listed on
    seen: dict[tuple[Path, int], int] = field(default_factory=dict)
    #: TIFF file -> its page count, or why it cannot be read
    tiff_pages: dict[Path, int | str] = field(default_factory=dict)
    #: column name -> position in a row
    col: dict[str, int] = field(init=False)

    def __post_init__(self) -> None:
        self.col = {name: i for i, name in enumerate(self.header)}
        self.extra = {c: [] for c in self.header if c not in _KNOWN_COLUMNS and c}


def read_manifest(path: Path) -> DatasetIndex:
    """Read a CSV manifest with at least ``path`` and ``depth_um`` columns."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, [f"cannot be read as UTF-8 text ({exc})"]) from None
    reader = csv.reader(io.StringIO(text))
    rows = _Rows(header=_read_header(reader, path), base=path.parent)
    problems = Problems()
    for row in reader:
        if any(cell.strip() for cell in row):
            _read_row(row, reader.line_num, rows, problems)
    if not rows.paths and not problems:
        problems.add("rows", "no data rows after the header")
    problems.raise_if_any(path)
    return DatasetIndex(
        paths=tuple(rows.paths),
        page=np.asarray(rows.pages, np.int64),
        depth_um=np.asarray(rows.depths, np.float64),
        scan=np.asarray(rows.scans, np.int64),
        extra={c: _typed_column(v) for c, v in rows.extra.items()},
        source=path,
        kind="csv",
    )


def _read_header(reader: Iterator[list[str]], path: Path) -> list[str]:
    """The first non-blank row, checked for the required and duplicated columns."""
    header = next(([c.strip() for c in row] for row in reader if any(c.strip() for c in row)), None)
    if header is None:
        raise DatasetError(path, ["file is empty; expected a header with at least path,depth_um"])
    problems = Problems()
    missing = [c for c in _REQUIRED_COLUMNS if c not in header]
    if missing:
        problems.add(
            "columns",
            f"missing column(s) {', '.join(missing)}; the header has {', '.join(header) or '-'}; "
            "expected at least path,depth_um",
        )
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        problems.add("columns", f"column(s) {', '.join(dupes)} appear more than once in the header")
    problems.raise_if_any(path)
    return header


def _read_row(row: list[str], lineno: int, rows: _Rows, problems: Problems) -> None:
    """Add the data row on line `lineno` to `rows`, or its problems to `problems`."""
    header, col, where = rows.header, rows.col, f"line {lineno}"
    if len(row) != len(header):
        note = ""
        if len(row) > len(header):
            note = " (decimal commas are not accepted: a comma always separates fields)"
        problems.add("row", f"{where}: {len(row)} field(s) but the header has {len(header)}{note}")
        return
    cells = [cell.strip() for cell in row]
    n_before = len(problems)
    raw_path = cells[col["path"]]
    file = Path(raw_path) if Path(raw_path).is_absolute() else rows.base / raw_path
    if not raw_path:
        problems.add("path", f"{where}: empty path")
    elif not file.is_file():
        problems.add(
            "path",
            f"{where}: path '{raw_path}' does not exist"
            + ("" if Path(raw_path).is_absolute() else f" (looked for {file})"),
        )
    depth = problems.number("bad depth", f"{where}: depth_um", cells[col["depth_um"]])
    scan = 0
    if "scan" in col:
        scan = problems.number("scan", f"{where}: scan", cells[col["scan"]], integer=True) or 0
    page = -1
    if "page" in col and cells[col["page"]]:
        parsed = problems.number("page", f"{where}: page", cells[col["page"]], integer=True)
        if parsed is not None and parsed < 0:
            problems.add("page", f"{where}: page '{cells[col['page']]}' is not an integer >= 0")
        elif parsed is not None and len(problems) == n_before:
            page = _check_page(file, parsed, where, rows.tiff_pages, problems)
    if len(problems) > n_before or depth is None:
        return
    key = (file.resolve(), page)
    if key in rows.seen:
        listed = f"'{raw_path}'" + (f" page {page}" if page >= 0 else "")
        problems.add(
            "duplicate", f"{where}: {listed} is listed twice (first on line {rows.seen[key]})"
        )
        return
    rows.seen[key] = lineno
    rows.paths.append(file)
    rows.pages.append(page)
    rows.depths.append(depth)
    rows.scans.append(scan)
    for c, values in rows.extra.items():
        values.append(cells[col[c]])


def _check_page(
    file: Path, page: int, where: str, tiff_pages: dict[Path, int | str], problems: Problems
) -> int:
    """The page to store for a CSV row (-1 for a single-frame file), or -2 after a problem."""
    if file.suffix.lower() not in TIFF_SUFFIXES:
        if page == 0:
            return -1
        problems.add(
            "page", f"{where}: page {page} given for '{file.name}', which is not a TIFF stack"
        )
        return -2
    if file not in tiff_pages:
        try:
            with tifffile.TiffFile(file) as tif:
                tiff_pages[file] = len(tif.pages)
        except Exception as exc:
            tiff_pages[file] = f"unreadable TIFF ({exc})"
    n_pages = tiff_pages[file]
    if isinstance(n_pages, str):
        problems.add("page", f"{where}: '{file.name}' is an {n_pages}")
        return -2
    if page >= n_pages:
        problems.add(
            "page", f"{where}: page {page} of '{file.name}', which holds {n_pages} page(s)"
        )
        return -2
    return page


def _typed_column(values: list[str]) -> np.ndarray | list[str]:
    """An int64 or float64 array when every value is a plain number (`parse_number`),
    else the strings as found."""
    if not values:
        return []
    try:
        return np.asarray([parse_number(v, integer=True) for v in values], np.int64)
    except ValueError:
        pass
    try:
        return np.asarray([parse_number(v) for v in values], np.float64)
    except ValueError:
        return values
