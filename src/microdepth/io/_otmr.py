"""Reading recordings in the OTMR layout: frame files and one labels ``.txt`` per folder."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from microdepth.io._frames import FRAME_SUFFIXES
from microdepth.io._index import DatasetIndex, Problems, listing
from microdepth.io._numbers import looks_like_number

_LABEL_SUFFIX = ".txt"
#: Left in its output folder by `microdepth.simulate` until a dataset is complete.
INCOMPLETE_MARKER = ".simulation-incomplete"

# Tokens of a label line are separated by white space, semicolons and commas,
# except a comma between two digits: "-1,25" is one token (a decimal comma,
# refused as a number) and never the two numbers -1 and 25.
_TOKEN_SPLIT = re.compile(r"(?:[\s;]|(?<![0-9]),|,(?![0-9]))+")
_TOKEN_STRIP = "()[]{}'\""
_COMMA_NOTE = "; a comma between two digits does not separate values"


@dataclass
class _Labelled:
    """Frames of one folder with their depth (um) and scan id, in label order."""

    paths: list[Path] = field(default_factory=list)
    depths: list[float] = field(default_factory=list)
    scans: list[int] = field(default_factory=list)

    def add(self, frame: Path, depth: float, scan: int) -> None:
        self.paths.append(frame)
        self.depths.append(depth)
        self.scans.append(scan)


def read_otmr(folder: Path) -> DatasetIndex:
    """Read an OTMR folder, or a folder of such folders (one scan id per sub-folder)."""
    problems = Problems()
    frames, texts, subdirs = _folder_entries(folder)
    if not frames and not texts:
        recordings = [d for d in subdirs if any(_folder_entries(d)[:2])]
        if recordings:
            return _read_nested(folder, recordings)
    rows = _read_folder(folder, frames, texts, problems, prefix="")
    problems.raise_if_any(folder)
    assert rows is not None
    return DatasetIndex(
        paths=tuple(rows.paths),
        page=np.full(len(rows.paths), -1),
        depth_um=np.asarray(rows.depths, np.float64),
        scan=np.asarray(rows.scans, np.int64),
        source=folder,
        kind="otmr",
    )


def natural_key(name: str) -> tuple[list[Any], str]:
    """Sort key comparing the digit runs of a name as numbers: ``img2`` before ``img10``."""
    parts: list[Any] = re.split(r"(\d+)", name)
    parts[1::2] = [int(d) for d in parts[1::2]]
    return parts, name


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
    frames.sort(key=lambda q: natural_key(q.name))
    return frames, sorted(texts), sorted(subdirs)


def _read_nested(folder: Path, recordings: list[Path]) -> DatasetIndex:
    problems = Problems()
    rows = _Labelled()
    names: list[str] = []
    for scan_id, sub in enumerate(recordings):
        frames, texts, _ = _folder_entries(sub)
        sub_rows = _read_folder(sub, frames, texts, problems, prefix=f"{sub.name}/: ")
        if sub_rows is None:
            continue
        for frame, depth in zip(sub_rows.paths, sub_rows.depths, strict=True):
            rows.add(frame, depth, scan_id)
        names.extend([sub.name] * len(sub_rows.paths))
    problems.raise_if_any(folder)
    return DatasetIndex(
        paths=tuple(rows.paths),
        page=np.full(len(rows.paths), -1),
        depth_um=np.asarray(rows.depths, np.float64),
        scan=np.asarray(rows.scans, np.int64),
        extra={"recording": names},
        source=folder,
        kind="otmr",
        info={"recordings": [d.name for d in recordings]},
    )


def _read_folder(
    folder: Path,
    frames: list[Path],
    texts: list[Path],
    problems: Problems,
    *,
    prefix: str,
) -> _Labelled | None:
    """Pair the frames of one OTMR folder with its labels; None when it has problems."""
    n_before = len(problems)
    labels = _labels_file(folder, frames, texts, problems, prefix)
    if labels is None:
        return None
    records = _label_records(labels, frames, problems, prefix)
    if not records:
        problems.add("layout", f"{prefix}{labels.name} holds no labels")
        return None
    by_name = {q.name: q for q in frames}
    if any(len(toks) >= 2 and _resolve(by_name, toks[0]) for _, toks in records):
        rows = _pair_by_name(records, frames, by_name, labels.name, problems, prefix)
    else:
        rows = _pair_by_order(records, frames, labels.name, problems, prefix)
    return None if len(problems) > n_before else rows


def _labels_file(
    folder: Path, frames: list[Path], texts: list[Path], problems: Problems, prefix: str
) -> Path | None:
    """The one labels file of a folder; None after adding the layout problems found."""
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
    if (folder / INCOMPLETE_MARKER).exists():
        problems.add(
            "layout",
            f"{prefix}'{INCOMPLETE_MARKER}' is present: the simulation writing this folder is "
            "still running or was interrupted; run it again to completion",
        )
    return texts[0] if len(texts) == 1 else None


def _resolve(by_name: dict[str, Path], token: str) -> Path | None:
    return by_name.get(token) or by_name.get(Path(token).name)


def _pair_by_name(
    records: list[tuple[int, list[str]]],
    frames: list[Path],
    by_name: dict[str, Path],
    labels: str,
    problems: Problems,
    prefix: str,
) -> _Labelled:
    rows = _Labelled()
    first_line: dict[Path, int] = {}
    for lineno, toks in records:
        where = f"{prefix}{labels} line {lineno}"
        if len(toks) < 2:
            problems.add(
                "label line",
                f"{where}: only one value '{toks[0]}'; expected '<frame name> [scan] <depth>' "
                "like the other lines",
            )
            continue
        frame = _resolve(by_name, toks[0])
        if frame is None:
            problems.add(
                "unknown frame", f"{where}: names frame '{toks[0]}', which is not in the folder"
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
        label = _parse_label(where, toks, problems)
        if frame is not None and label is not None:
            rows.add(frame, *label)
    unlabelled = [q.name for q in frames if q not in first_line]
    if unlabelled:
        problems.add(
            "unlabelled",
            f"{prefix}{len(unlabelled)} frame(s) without a label in {labels}: "
            + listing(unlabelled),
        )
    return rows


def _pair_by_order(
    records: list[tuple[int, list[str]]],
    frames: list[Path],
    labels: str,
    problems: Problems,
    prefix: str,
) -> _Labelled:
    if len(records) != len(frames):
        foreign_names = any(
            len(toks) >= 2 and Path(toks[0]).suffix.lower() in FRAME_SUFFIXES for _, toks in records
        )
        why = (
            "none of the file names in the labels is a frame of this folder, so"
            if foreign_names
            else "without frame names"
        )
        problems.add(
            "count",
            f"{prefix}{labels} has {len(records)} label line(s) but the folder holds "
            f"{len(frames)} frame(s); {why} labels are paired with the frames in sorted "
            "order, and the counts must match",
        )
    rows = _Labelled()
    for k, (lineno, toks) in enumerate(records):
        label = _parse_label(f"{prefix}{labels} line {lineno}", toks, problems)
        if label is not None and k < len(frames):
            rows.add(frames[k], *label)
    return rows


def _parse_label(where: str, tokens: list[str], problems: Problems) -> tuple[float, int] | None:
    """Depth (the last token) and scan id of one label line; None after adding its problems.

    In a line of three tokens, ``<frame> <scan> <depth>``, a middle token
    written as a number is the scan id and must be an integer; a word there
    (a pose name, say) is not read, and the scan id is 0.
    """
    last, middle = tokens[-1], tokens[1] if len(tokens) == 3 else ""
    depth = problems.number(
        "bad depth", f"{where}: depth", last, note=_COMMA_NOTE if "," in last else ""
    )
    scan: int | None = 0
    if middle and looks_like_number(middle):
        note = _COMMA_NOTE if "," in middle else ""
        scan = problems.number("bad scan", f"{where}: scan id", middle, integer=True, note=note)
    if depth is None or scan is None:
        return None
    return depth, scan


def _label_records(
    labels: Path, frames: list[Path], problems: Problems, prefix: str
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
        looks_like_number(t) or t in frame_names or Path(t).suffix.lower() in FRAME_SUFFIXES
        for t in tokens
    )
