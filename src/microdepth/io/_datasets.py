"""Reading labelled recordings from disk: OTMR folders, CSV manifests and TIFF z-stacks.

`read_dataset` looks at what it is given and returns a `DatasetIndex`: one row
per frame with the file (and page) it lives in, its depth label in um and the
z-scan it belongs to. Nothing is loaded up front; `DatasetIndex.load` reads one
frame on demand. A dataset with problems raises a single `DatasetError` that
lists every problem found, so a user can fix a recording in one pass.
"""

from __future__ import annotations

import csv
import io
import math
import operator
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from microdepth._errors import ConfigError, DatasetError, FrameError
from microdepth.io._frames import FRAME_SUFFIXES, read_frame, to_gray

_TIFF_SUFFIXES = (".tif", ".tiff")
_CSV_SUFFIXES = (".csv",)
_LABEL_SUFFIX = ".txt"
_REQUIRED_CSV_COLUMNS = ("path", "depth_um")
#: Left in its output folder by `microdepth.simulate` until a dataset is complete.
_INCOMPLETE_MARKER = ".simulation-incomplete"

#: Problems of one kind listed in full before the rest are counted, so that a
#: folder of 5000 unlabelled frames gives a readable message.
_MAX_PER_KIND = 20

#: Factors from a length unit, as OME and ImageJ spell it, to micrometres.
_UNIT_TO_UM = {
    "um": 1.0,
    "µm": 1.0,
    "μm": 1.0,
    "\\u00b5m": 1.0,
    "micron": 1.0,
    "microns": 1.0,
    "micrometer": 1.0,
    "micrometre": 1.0,
    "nm": 1e-3,
    "nanometer": 1e-3,
    "nanometre": 1e-3,
    "mm": 1e3,
    "millimeter": 1e3,
    "millimetre": 1e3,
    "cm": 1e4,
    "m": 1e6,
}


@dataclass(frozen=True, eq=False, repr=False)
class DatasetIndex:
    """Where each labelled frame of a dataset lives, and its depth.

    All per-frame fields have one entry per frame, in recording order (label
    file order for OTMR folders, row order for CSV manifests, page order for
    TIFF stacks). Arrays are read-only; use `subset` to select frames.

    Attributes
    ----------
    paths : tuple of Path, length N
        The file each frame is read from.
    page : (N,) int64 ndarray
        Page within a multi-page TIFF, or -1 for a file holding one frame.
    depth_um : (N,) float64 ndarray
        Depth label of each frame, in micrometres.
    scan : (N,) int64 ndarray
        Id of the z-scan (recording) each frame belongs to; 0 when unknown.
    extra : dict of str to (N,) ndarray or list
        Further per-frame columns (the extra columns of a CSV manifest, the
        recording folder of a nested OTMR layout).
    source : Path
        The folder, CSV file or TIFF file the dataset was read from.
    kind : {"otmr", "csv", "tiff"}
        The layout it was read as.
    info : dict
        Dataset-level facts worth recording with a run, e.g. where the depths
        of a TIFF stack came from (``{"z_from": "ImageJ spacing", ...}``).
    """

    paths: tuple[Path, ...]
    page: np.ndarray
    depth_um: np.ndarray
    scan: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)
    source: Path = Path(".")
    kind: str = "otmr"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        paths = tuple(Path(p) for p in self.paths)
        n = len(paths)
        arrays = {
            "page": np.asarray(self.page, dtype=np.int64).reshape(-1),
            "depth_um": np.asarray(self.depth_um, dtype=np.float64).reshape(-1),
            "scan": np.asarray(self.scan, dtype=np.int64).reshape(-1),
        }
        for name, arr in arrays.items():
            if arr.shape != (n,):
                raise ValueError(f"DatasetIndex.{name} has {arr.size} entries; expected {n}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        extra: dict[str, Any] = {}
        for key, values in self.extra.items():
            if len(values) != n:
                raise ValueError(
                    f"DatasetIndex.extra[{key!r}] has {len(values)} entries; expected {n}"
                )
            if isinstance(values, np.ndarray):
                values = values.copy()
                values.flags.writeable = False
            else:
                values = list(values)
            extra[key] = values
        object.__setattr__(self, "paths", paths)
        object.__setattr__(self, "extra", extra)
        object.__setattr__(self, "source", Path(self.source))
        object.__setattr__(self, "info", dict(self.info))

    def __len__(self) -> int:
        return len(self.paths)

    def __repr__(self) -> str:
        n = len(self)
        if n:
            lo, hi = float(self.depth_um.min()), float(self.depth_um.max())
            depth = f", depth_um=[{lo:g}, {hi:g}]"
        else:
            depth = ""
        scans = len(np.unique(self.scan))
        return (
            f"DatasetIndex(kind={self.kind!r}, source='{self.source}', n={n}{depth}, scans={scans})"
        )

    @property
    def n_scans(self) -> int:
        """Number of distinct scan ids."""
        return len(np.unique(self.scan))

    def subset(self, indices: Sequence[int] | np.ndarray) -> DatasetIndex:
        """The frames at `indices` (in that order) as a new index.

        Parameters
        ----------
        indices : (M,) sequence of int
            Positions into this index; negative values count from the end.
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self)
        bad = idx[(idx < -n) | (idx >= n)]
        if bad.size:
            raise IndexError(
                f"subset indices {bad[:5].tolist()} out of range for a dataset of {n} frame(s)"
            )
        idx = np.where(idx < 0, idx + n, idx)
        extra = {
            key: (values[idx] if isinstance(values, np.ndarray) else [values[i] for i in idx])
            for key, values in self.extra.items()
        }
        return DatasetIndex(
            paths=tuple(self.paths[i] for i in idx),
            page=self.page[idx],
            depth_um=self.depth_um[idx],
            scan=self.scan[idx],
            extra=extra,
            source=self.source,
            kind=self.kind,
            info=self.info,
        )

    def frame_name(self, i: int) -> str:
        """Name of frame `i` for messages: its path, plus the page for a TIFF stack."""
        i = self._check_index(i)
        page = int(self.page[i])
        return f"{self.paths[i]} [page {page}]" if page >= 0 else str(self.paths[i])

    def load(self, i: int) -> np.ndarray:
        """Read frame `i` as a float32 (H, W) gray image in [0, 1].

        Raises
        ------
        FrameError
            Naming the file (and page) when the frame cannot be read.
        """
        i = self._check_index(i)
        page = int(self.page[i])
        if page >= 0:
            return read_tiff_page(self.paths[i], page)
        return read_frame(self.paths[i])

    def check_frames(self) -> None:
        """Read every frame once and raise one `DatasetError` listing all unreadable ones."""
        problems = _Problems()
        for i in range(len(self)):
            try:
                self.load(i)
            except FrameError as exc:
                problems.add("unreadable frame", str(exc))
        problems.raise_if_any(self.source)

    def _check_index(self, i: int) -> int:
        i = operator.index(i)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a dataset of {n} frame(s)")
        return i + n if i < 0 else i


# --------------------------------------------------------------------------- reading


def read_dataset(
    path: str | os.PathLike[str],
    *,
    z_step_um: float | None = None,
    z0_um: float = 0.0,
) -> DatasetIndex:
    """Read a labelled dataset, detecting its layout from `path`.

    Parameters
    ----------
    path : str or PathLike
        One of

        - a folder in the OTMR layout: frame files (png, jpg, bmp, tif) and
          exactly one ``.txt`` labels file, one line per frame whose last token
          is the depth in um. When the first token of the lines names a frame
          in the folder, lines and frames are paired by name; otherwise by
          order (frames sorted by name, numbers compared as numbers:
          ``img2`` before ``img10``), and the counts must match. A line
          ``<frame> <scan> <depth>`` with an integer middle token gives the
          frame's scan id. Empty lines, ``#`` comments and one header line of
          words are skipped; commas, quotes and brackets around tokens are
          ignored, so ``('img_001.jpg', 0.893)`` reads too. Files other than
          frames and the ``.txt`` (``simulation.json``, say) are ignored.
          A folder holding no frames but sub-folders in this layout is read as
          several recordings, one scan id per sub-folder.
        - a ``.csv`` manifest with a header holding at least ``path`` and
          ``depth_um``; paths are relative to the CSV's folder or absolute.
          Optional ``scan`` (integer) and ``page`` (page of a multi-page
          TIFF) columns are used as such; other columns are kept in
          ``extra``.
        - a ``.tif``/``.tiff`` z-stack, one frame per page.
    z_step_um : float, optional
        TIFF stacks only: depth step between consecutive pages. Without it the
        step is read from OME-XML (per-plane ``PositionZ``, else
        ``PhysicalSizeZ``) or ImageJ metadata (``spacing``).
    z0_um : float, optional
        TIFF stacks only: offset added to every page's z, so that page 0 sits
        at `z0_um` when the depths come from a step.

    Returns
    -------
    DatasetIndex

    Raises
    ------
    DatasetError
        Listing every problem found (mismatched counts, unknown or unlabelled
        frames, non-numeric depths with file and line, duplicates, missing
        files or columns, unknown z spacing...).
    ConfigError
        For `z_step_um` or `z0_um` out of range or given for a non-TIFF source.

    Examples
    --------
    >>> index = read_dataset("recordings/robot1")  # doctest: +SKIP
    >>> frame = index.load(0)  # (H, W) float32 in [0, 1]  # doctest: +SKIP
    """
    p = Path(path)
    if not p.exists():
        raise DatasetError(
            p, ["no such file or folder; expected an OTMR folder, a .csv or a .tif stack"]
        )
    suffix = p.suffix.lower()
    is_tiff = p.is_file() and suffix in _TIFF_SUFFIXES
    if not is_tiff:
        if z_step_um is not None:
            raise ConfigError(
                f"z_step_um={z_step_um!r} applies only to TIFF z-stacks; {p} is not a .tif/.tiff"
            )
        if z0_um != 0.0:
            raise ConfigError(
                f"z0_um={z0_um!r} applies only to TIFF z-stacks; {p} is not a .tif/.tiff"
            )
    if p.is_dir():
        return _read_otmr(p)
    if suffix in _CSV_SUFFIXES:
        return _read_csv(p)
    if is_tiff:
        return _read_tiff_stack(p, z_step_um=z_step_um, z0_um=z0_um)
    raise DatasetError(
        p,
        [
            f"unknown dataset type '{p.suffix or '(no suffix)'}'; expected a folder in the "
            "OTMR layout, a .csv manifest or a .tif/.tiff z-stack"
        ],
    )


def read_tiff_page(path: str | os.PathLike[str], page: int) -> np.ndarray:
    """Read one page of a (multi-page) TIFF as a float32 (H, W) gray image in [0, 1]."""
    p = Path(path)
    name = f"{p} [page {page}]"
    if not p.is_file():
        raise FrameError(p, "no such file" if not p.exists() else "not a regular file")
    try:
        with tifffile.TiffFile(p) as tif:
            n_pages = len(tif.pages)
            if not 0 <= page < n_pages:
                raise FrameError(name, f"page out of range; the file holds {n_pages} page(s)")
            arr = np.asarray(tif.pages[page].asarray())
    except FrameError:
        raise
    except Exception as exc:  # tifffile raises many types for damaged files
        raise FrameError(name, f"unreadable TIFF ({exc})") from None
    return to_gray(arr, source=name)


def read_stack(path: str | os.PathLike[str]) -> np.ndarray:
    """Read every page of a TIFF z-stack as a float32 (N, H, W) array in [0, 1].

    Each page is converted on its own with `to_gray`; pages must share one size.
    """
    p = Path(path)
    try:
        with tifffile.TiffFile(p) as tif:
            n_pages = len(tif.pages)
    except Exception as exc:
        if not p.is_file():
            problem = "no such file" if not p.exists() else "not a regular file"
            raise FrameError(p, problem) from None
        raise FrameError(p, f"unreadable TIFF ({exc})") from None
    if n_pages == 0:
        raise FrameError(p, "TIFF file holds no image")
    frames = [read_tiff_page(p, i) for i in range(n_pages)]
    shapes = sorted({f.shape for f in frames})
    if len(shapes) != 1:
        raise FrameError(p, f"pages differ in size: {shapes}; a z-stack needs one size")
    return np.stack(frames)


# --------------------------------------------------------------------------- problems


class _Problems:
    """Collects problems by kind; lists the first few of each kind in full."""

    def __init__(self) -> None:
        self._by_kind: dict[str, list[str]] = {}

    def add(self, kind: str, message: str) -> None:
        self._by_kind.setdefault(kind, []).append(message)

    def __bool__(self) -> bool:
        return bool(self._by_kind)

    def __len__(self) -> int:
        return sum(len(m) for m in self._by_kind.values())

    def as_list(self) -> list[str]:
        out: list[str] = []
        for kind, messages in self._by_kind.items():
            out.extend(messages[:_MAX_PER_KIND])
            if len(messages) > _MAX_PER_KIND:
                out.append(f"... and {len(messages) - _MAX_PER_KIND} more ({kind})")
        return out

    def raise_if_any(self, source: object) -> None:
        if self:
            raise DatasetError(source, self.as_list())


def _parse_depth(token: str) -> float | None:
    try:
        value = float(token)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _parse_int(token: str) -> int | None:
    try:
        return int(token)
    except ValueError:
        return None


def _natural_key(name: str) -> tuple[list[Any], str]:
    parts: list[Any] = re.split(r"(\d+)", name)
    parts[1::2] = [int(d) for d in parts[1::2]]
    return parts, name


def _listing(names: Sequence[str]) -> str:
    shown = ", ".join(names[:_MAX_PER_KIND])
    if len(names) > _MAX_PER_KIND:
        shown += f", ... ({len(names) - _MAX_PER_KIND} more)"
    return shown


# --------------------------------------------------------------------------- OTMR folders

_TOKEN_SPLIT = re.compile(r"[\s,;]+")
_TOKEN_STRIP = "()[]{}'\""


def _tokens(line: str) -> list[str]:
    out = []
    for tok in _TOKEN_SPLIT.split(line.strip()):
        tok = tok.strip(_TOKEN_STRIP)
        if tok:
            out.append(tok)
    return out


def _folder_entries(folder: Path) -> tuple[list[Path], list[Path], list[Path]]:
    """Frame files, .txt files and sub-folders of `folder` (hidden names skipped)."""
    frames, texts, subdirs = [], [], []
    for q in folder.iterdir():
        if q.name.startswith("."):
            continue
        if q.is_dir():
            subdirs.append(q)
        elif q.suffix.lower() in FRAME_SUFFIXES:
            frames.append(q)
        elif q.suffix.lower() == _LABEL_SUFFIX:
            texts.append(q)
    frames.sort(key=lambda q: _natural_key(q.name))
    return frames, sorted(texts), sorted(subdirs)


def _read_otmr(folder: Path) -> DatasetIndex:
    problems = _Problems()
    frames, texts, subdirs = _folder_entries(folder)
    if not frames and not texts:
        recordings = [d for d in subdirs if any(_folder_entries(d)[:2])]
        if recordings:
            return _read_otmr_nested(folder, recordings)
    rows = _read_otmr_folder(folder, frames, texts, problems, prefix="")
    problems.raise_if_any(folder)
    assert rows is not None
    paths, depths, scans = rows
    return DatasetIndex(
        paths=tuple(paths),
        page=np.full(len(paths), -1),
        depth_um=np.asarray(depths, np.float64),
        scan=np.asarray(scans, np.int64),
        source=folder,
        kind="otmr",
    )


def _read_otmr_nested(folder: Path, recordings: list[Path]) -> DatasetIndex:
    problems = _Problems()
    paths: list[Path] = []
    depths: list[float] = []
    scans: list[int] = []
    names: list[str] = []
    for scan_id, sub in enumerate(recordings):
        frames, texts, _ = _folder_entries(sub)
        rows = _read_otmr_folder(sub, frames, texts, problems, prefix=f"{sub.name}/: ")
        if rows is None:
            continue
        paths.extend(rows[0])
        depths.extend(rows[1])
        scans.extend([scan_id] * len(rows[0]))
        names.extend([sub.name] * len(rows[0]))
    problems.raise_if_any(folder)
    return DatasetIndex(
        paths=tuple(paths),
        page=np.full(len(paths), -1),
        depth_um=np.asarray(depths, np.float64),
        scan=np.asarray(scans, np.int64),
        extra={"recording": names},
        source=folder,
        kind="otmr",
        info={"recordings": [d.name for d in recordings]},
    )


def _read_otmr_folder(
    folder: Path,
    frames: list[Path],
    texts: list[Path],
    problems: _Problems,
    *,
    prefix: str,
) -> tuple[list[Path], list[float], list[int]] | None:
    """Pair the frames of one OTMR folder with its labels; None when it has problems."""
    n_before = len(problems)
    suffixes = "/".join(s.lstrip(".") for s in FRAME_SUFFIXES)
    if not frames:
        problems.add("layout", f"{prefix}the folder holds no frame files ({suffixes})")
    if not texts:
        problems.add(
            "layout",
            f"{prefix}no labels file: expected exactly one .txt with one depth (um) per frame",
        )
    elif len(texts) > 1:
        problems.add(
            "layout",
            f"{prefix}{len(texts)} .txt files ({', '.join(t.name for t in texts)}); "
            "expected exactly one labels file",
        )
    if (folder / _INCOMPLETE_MARKER).exists():
        problems.add(
            "layout",
            f"{prefix}'{_INCOMPLETE_MARKER}' is present: the simulation writing this folder is "
            "still running or was interrupted; run it again to completion",
        )
    if len(texts) != 1:
        return None
    labels = texts[0]
    records = _label_records(labels, frames, problems, prefix)
    if not records:
        problems.add("layout", f"{prefix}{labels.name} holds no labels")
        return None

    by_name = {q.name: q for q in frames}

    def resolve(token: str) -> Path | None:
        return by_name.get(token) or by_name.get(Path(token).name)

    by_name_mode = any(len(toks) >= 2 and resolve(toks[0]) for _, toks in records)
    paths: list[Path] = []
    depths: list[float] = []
    scans: list[int] = []
    if by_name_mode:
        first_line: dict[Path, int] = {}
        for lineno, toks in records:
            where = f"{prefix}{labels.name} line {lineno}"
            if len(toks) < 2:
                problems.add(
                    "label line",
                    f"{where}: only one value '{toks[0]}'; expected '<frame name> [scan] <depth>' "
                    "like the other lines",
                )
                continue
            frame = resolve(toks[0])
            depth = _parse_depth(toks[-1])
            if frame is None:
                problems.add(
                    "unknown frame",
                    f"{where}: names frame '{toks[0]}', which is not in the folder",
                )
            elif frame in first_line:
                problems.add(
                    "duplicate label",
                    f"{where}: frame '{frame.name}' is labelled twice "
                    f"(first on line {first_line[frame]})",
                )
                frame = None
            else:
                first_line[frame] = lineno
            if depth is None:
                problems.add(
                    "bad depth", f"{where}: depth '{toks[-1]}' is not a finite number (um)"
                )
            if frame is not None and depth is not None:
                paths.append(frame)
                depths.append(depth)
                scans.append(_scan_of(toks))
        unlabelled = [q.name for q in frames if q not in first_line]
        if unlabelled:
            problems.add(
                "unlabelled",
                f"{prefix}{len(unlabelled)} frame(s) without a label in {labels.name}: "
                + _listing(unlabelled),
            )
    else:
        if len(records) != len(frames):
            foreign_names = any(
                len(toks) >= 2 and Path(toks[0]).suffix.lower() in FRAME_SUFFIXES
                for _, toks in records
            )
            why = (
                "none of the file names in the labels is a frame of this folder, so"
                if foreign_names
                else "without frame names"
            )
            problems.add(
                "count",
                f"{prefix}{labels.name} has {len(records)} label line(s) but the folder holds "
                f"{len(frames)} frame(s); {why} labels are paired with the frames in sorted "
                "order, and the counts must match",
            )
        for (lineno, toks), frame in zip(records, frames, strict=False):
            depth = _parse_depth(toks[-1])
            if depth is None:
                problems.add(
                    "bad depth",
                    f"{prefix}{labels.name} line {lineno}: depth '{toks[-1]}' is not a finite "
                    "number (um)",
                )
                continue
            paths.append(frame)
            depths.append(depth)
            scans.append(_scan_of(toks))
        for lineno, toks in records[len(frames) :]:
            if _parse_depth(toks[-1]) is None:
                problems.add(
                    "bad depth",
                    f"{prefix}{labels.name} line {lineno}: depth '{toks[-1]}' is not a finite "
                    "number (um)",
                )
    if len(problems) > n_before:
        return None
    return paths, depths, scans


def _scan_of(tokens: list[str]) -> int:
    if len(tokens) == 3:
        scan = _parse_int(tokens[1])
        if scan is not None:
            return scan
    return 0


def _label_records(
    labels: Path, frames: list[Path], problems: _Problems, prefix: str
) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of each label line; comments, blanks and a header skipped."""
    try:
        text = labels.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        problems.add("layout", f"{prefix}{labels.name}: cannot be read ({exc})")
        return []
    names = {q.name for q in frames}
    records: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        toks = _tokens(line)
        if not toks:
            continue
        if not records and _is_header(toks, names):
            continue
        records.append((lineno, toks))
    return records


def _is_header(tokens: list[str], frame_names: set[str]) -> bool:
    """A first line of two or more words, none a number or a frame name (``name depth_um``)."""
    return len(tokens) >= 2 and not any(
        _parse_depth(t) is not None
        or t in frame_names
        or Path(t).suffix.lower() in FRAME_SUFFIXES
        or t.lower() in ("nan", "inf", "-inf", "+inf")
        for t in tokens
    )


# --------------------------------------------------------------------------- CSV manifests


def _read_csv(path: Path) -> DatasetIndex:
    problems = _Problems()
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, [f"cannot be read as UTF-8 text ({exc})"]) from None
    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    for row in reader:
        if any(cell.strip() for cell in row):
            header = [cell.strip() for cell in row]
            break
    if header is None:
        raise DatasetError(path, ["file is empty; expected a header with at least path,depth_um"])
    missing = [c for c in _REQUIRED_CSV_COLUMNS if c not in header]
    if missing:
        problems.add(
            "columns",
            f"missing column(s) {', '.join(missing)}; the header has {', '.join(header) or '-'}; "
            "expected at least path,depth_um",
        )
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        problems.add("columns", f"column(s) {', '.join(dupes)} appear more than once in the header")
    if problems:
        problems.raise_if_any(path)
    col = {name: i for i, name in enumerate(header)}
    base = path.parent
    extra_names = [c for c in header if c not in ("path", "depth_um", "scan", "page") and c]

    paths: list[Path] = []
    pages: list[int] = []
    depths: list[float] = []
    scans: list[int] = []
    extra_raw: dict[str, list[str]] = {c: [] for c in extra_names}
    seen: dict[tuple[Path, int], int] = {}
    tiff_pages: dict[Path, int | str] = {}
    for row in reader:
        if not any(cell.strip() for cell in row):
            continue
        lineno = reader.line_num
        where = f"line {lineno}"
        if len(row) != len(header):
            problems.add(
                "row",
                f"{where}: {len(row)} field(s) but the header has {len(header)}",
            )
            continue
        cells = [cell.strip() for cell in row]
        ok = True
        raw_path = cells[col["path"]]
        file = Path(raw_path) if Path(raw_path).is_absolute() else base / raw_path
        if not raw_path:
            problems.add("path", f"{where}: empty path")
            ok = False
        elif not file.is_file():
            problems.add(
                "path",
                f"{where}: path '{raw_path}' does not exist"
                + ("" if Path(raw_path).is_absolute() else f" (looked for {file})"),
            )
            ok = False
        depth = _parse_depth(cells[col["depth_um"]])
        if depth is None:
            problems.add(
                "bad depth",
                f"{where}: depth_um '{cells[col['depth_um']]}' is not a finite number (um)",
            )
            ok = False
        scan = 0
        if "scan" in col:
            parsed = _parse_int(cells[col["scan"]])
            if parsed is None:
                problems.add("scan", f"{where}: scan '{cells[col['scan']]}' is not an integer")
                ok = False
            else:
                scan = parsed
        page = -1
        if "page" in col and cells[col["page"]]:
            parsed = _parse_int(cells[col["page"]])
            if parsed is None or parsed < 0:
                problems.add("page", f"{where}: page '{cells[col['page']]}' is not an integer >= 0")
                ok = False
            elif ok:
                page = _check_csv_page(file, parsed, where, tiff_pages, problems)
                ok = page >= -1
        if ok:
            key = (file.resolve(), page)
            if key in seen:
                problems.add(
                    "duplicate",
                    f"{where}: '{raw_path}'"
                    + (f" page {page}" if page >= 0 else "")
                    + f" is listed twice (first on line {seen[key]})",
                )
                ok = False
            else:
                seen[key] = lineno
        if not ok:
            continue
        assert depth is not None
        paths.append(file)
        pages.append(page)
        depths.append(depth)
        scans.append(scan)
        for c in extra_names:
            extra_raw[c].append(cells[col[c]])
    if not paths and not problems:
        problems.add("rows", "no data rows after the header")
    problems.raise_if_any(path)
    return DatasetIndex(
        paths=tuple(paths),
        page=np.asarray(pages, np.int64),
        depth_um=np.asarray(depths, np.float64),
        scan=np.asarray(scans, np.int64),
        extra={c: _typed_column(v) for c, v in extra_raw.items()},
        source=path,
        kind="csv",
    )


def _check_csv_page(
    file: Path, page: int, where: str, tiff_pages: dict[Path, int | str], problems: _Problems
) -> int:
    """The page to store for a CSV row (-1 for a single-frame file), or -2 after a problem."""
    if file.suffix.lower() not in _TIFF_SUFFIXES:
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
    """An int64 or float64 array when every value parses as such, else the strings."""
    if values and all(_parse_int(v) is not None for v in values):
        return np.asarray([int(v) for v in values], np.int64)
    try:
        return np.asarray([float(v) for v in values], np.float64) if values else []
    except ValueError:
        return values


# --------------------------------------------------------------------------- TIFF stacks


def _read_tiff_stack(path: Path, *, z_step_um: float | None, z0_um: float) -> DatasetIndex:
    if z_step_um is not None and (not math.isfinite(z_step_um) or z_step_um == 0.0):
        raise ConfigError(f"z_step_um={z_step_um!r}: expected a finite, non-zero step in um")
    if not math.isfinite(z0_um):
        raise ConfigError(f"z0_um={z0_um!r}: expected a finite offset in um")
    problems = _Problems()
    try:
        with tifffile.TiffFile(path) as tif:
            n_pages = len(tif.pages)
            shapes = [tuple(page.shape) for page in tif.pages]
            ome_xml = tif.ome_metadata if tif.is_ome else None
            imagej = tif.imagej_metadata if tif.is_imagej else None
    except Exception as exc:
        raise DatasetError(path, [f"unreadable TIFF ({exc})"]) from None
    if n_pages == 0:
        raise DatasetError(path, ["TIFF file holds no image"])
    distinct = sorted(set(shapes))
    if len(distinct) > 1:
        problems.add(
            "shape",
            f"pages differ in shape ({', '.join(str(s) for s in distinct)}); a z-stack needs "
            "one frame size on every page",
        )
    z_rel: np.ndarray | None = None
    info: dict[str, Any] = {"pages": n_pages}
    meta_z, meta_from, meta_problems = _stack_z_from_metadata(ome_xml, imagej, n_pages)
    for message in meta_problems:
        problems.add("metadata", message)
    if z_step_um is not None:
        z_rel = z_step_um * np.arange(n_pages, dtype=np.float64)
        info.update(z_from="z_step_um", z_step_um=float(z_step_um))
    elif meta_z is not None:
        z_rel = meta_z
        info.update(z_from=meta_from)
        if n_pages > 1:
            info.update(z_step_um=float(np.median(np.diff(meta_z))))
    elif n_pages == 1:
        z_rel = np.zeros(1)
        info.update(z_from="single page")
    else:
        problems.add(
            "z step",
            f"the z spacing of its {n_pages} pages is unknown: no OME PhysicalSizeZ or "
            "PositionZ and no ImageJ spacing in the file; give the step between pages with "
            "--z-step (z_step_um=...)",
        )
    problems.raise_if_any(path)
    assert z_rel is not None
    info["z0_um"] = float(z0_um)
    return DatasetIndex(
        paths=(path,) * n_pages,
        page=np.arange(n_pages),
        depth_um=z0_um + z_rel,
        scan=np.zeros(n_pages, np.int64),
        source=path,
        kind="tiff",
        info=info,
    )


def _stack_z_from_metadata(
    ome_xml: str | None, imagej: dict[str, Any] | None, n_pages: int
) -> tuple[np.ndarray | None, str, list[str]]:
    """Page z positions (um, page 0 at 0 unless absolute), what they came from, and problems."""
    if ome_xml:
        z, where, problems = _ome_z(ome_xml, n_pages)
        if z is not None or problems:
            return z, where, problems
    if imagej:
        return _imagej_z(imagej, n_pages)
    return None, "", []


def _unit_factor(unit: str | None, default: str = "um") -> float | None:
    key = (unit or default).strip().lower()
    return _UNIT_TO_UM.get(key) or _UNIT_TO_UM.get(key.replace("\u00b5", "µ"))


def _ome_z(ome_xml: str, n_pages: int) -> tuple[np.ndarray | None, str, list[str]]:
    try:
        root = ET.fromstring(ome_xml)
    except ET.ParseError as exc:
        return None, "", [f"OME-XML metadata cannot be parsed ({exc})"]
    pixels = next((el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return None, "", []
    size_z = _parse_int(pixels.get("SizeZ", "1")) or 1
    size_t = _parse_int(pixels.get("SizeT", "1")) or 1
    if size_z * size_t > 1 and n_pages != size_z:
        return (
            None,
            "",
            [
                f"OME-XML describes SizeZ={size_z}, SizeT={size_t}, "
                f"SizeC={pixels.get('SizeC', '1')} over {n_pages} pages; only a single "
                "z-series (one page per z) can be read as a z-stack"
            ],
        )
    planes = [el for el in pixels if el.tag.rsplit("}", 1)[-1] == "Plane"]
    planes = [el for el in planes if el.get("TheC", "0") == "0" and el.get("TheT", "0") == "0"]
    if len(planes) == n_pages and all(el.get("PositionZ") is not None for el in planes):
        planes.sort(key=lambda el: _parse_int(el.get("TheZ", "0")) or 0)
        positions = [_parse_depth(el.get("PositionZ", "")) for el in planes]
        factors = [_unit_factor(el.get("PositionZUnit")) for el in planes]
        if any(v is None for v in positions):
            return None, "", ["OME-XML PositionZ values are not all finite numbers"]
        if any(f is None for f in factors):
            units = sorted({str(el.get("PositionZUnit")) for el in planes})
            return None, "", [f"OME-XML PositionZUnit {', '.join(units)} is not a length unit"]
        z = np.asarray([v * f for v, f in zip(positions, factors, strict=True)])  # type: ignore[operator]
        return z, "OME PositionZ", []
    raw = pixels.get("PhysicalSizeZ")
    if raw is None:
        return None, "", []
    step = _parse_depth(raw)
    factor = _unit_factor(pixels.get("PhysicalSizeZUnit"))
    if step is None or step == 0.0:
        return None, "", [f"OME-XML PhysicalSizeZ '{raw}' is not a usable step"]
    if factor is None:
        return (
            None,
            "",
            [f"OME-XML PhysicalSizeZUnit '{pixels.get('PhysicalSizeZUnit')}' is not a length unit"],
        )
    return step * factor * np.arange(n_pages, dtype=np.float64), "OME PhysicalSizeZ", []


def _imagej_z(imagej: dict[str, Any], n_pages: int) -> tuple[np.ndarray | None, str, list[str]]:
    # tifffile and ImageJ store a plain (N, H, W) stack as N channels or N
    # slices alike; only a stack with two non-trivial axes is not a z-series
    dims = {key: int(imagej.get(key, 1) or 1) for key in ("channels", "slices", "frames")}
    if sum(v > 1 for v in dims.values()) > 1:
        return (
            None,
            "",
            [
                f"ImageJ hyperstack of {dims['channels']} channel(s) x {dims['slices']} "
                f"slice(s) x {dims['frames']} frame(s); only a single z-series can be read "
                "as a z-stack"
            ],
        )
    if "spacing" not in imagej:
        return None, "", []
    step = _parse_depth(str(imagej["spacing"]))
    unit = str(imagej.get("unit", "um"))
    factor = _unit_factor(unit)
    if step is None or step == 0.0:
        return None, "", [f"ImageJ spacing '{imagej['spacing']}' is not a usable step"]
    if factor is None:
        return None, "", [f"ImageJ unit '{unit}' is not a length unit; spacing cannot be read"]
    return step * factor * np.arange(n_pages, dtype=np.float64), "ImageJ spacing", []
