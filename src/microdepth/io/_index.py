"""The index of a labelled dataset, and the list of problems its readers collect.

`DatasetIndex` says where each frame of a dataset lives and its depth; the
readers of each layout (`_otmr`, `_manifest`, `_stacks`) build one.
`Problems` gathers every problem a reader finds, so that a dataset with
problems raises a single `DatasetError` listing them all and a user can fix a
recording in one pass.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np

from microdepth._errors import DatasetError, FrameError
from microdepth.io._frames import read_frame, read_tiff_page
from microdepth.io._numbers import parse_number

#: Problems of one kind listed in full before the rest are counted, so that a
#: folder of 5000 unlabelled frames gives a readable message.
MAX_PER_KIND = 20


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
        problems = Problems()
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


class Problems:
    """Collects problems by kind; lists the first few of each kind in full."""

    def __init__(self) -> None:
        self._by_kind: dict[str, list[str]] = {}

    def add(self, kind: str, message: str) -> None:
        self._by_kind.setdefault(kind, []).append(message)

    @overload
    def number(
        self, kind: str, where: str, text: str, *, integer: Literal[True], note: str = ...
    ) -> int | None: ...

    @overload
    def number(
        self, kind: str, where: str, text: str, *, integer: Literal[False] = ..., note: str = ...
    ) -> float | None: ...

    def number(
        self, kind: str, where: str, text: str, *, integer: bool = False, note: str = ""
    ) -> float | None:
        """`text` read by `parse_number`, or None after adding ``"<where> <why not><note>"``.

        `where` names the place and the field, e.g. ``"labels.txt line 3: depth"``.
        """
        try:
            return parse_number(text, integer=True) if integer else parse_number(text)
        except ValueError as exc:
            self.add(kind, f"{where} {exc}{note}")
            return None

    def __bool__(self) -> bool:
        return bool(self._by_kind)

    def __len__(self) -> int:
        return sum(len(m) for m in self._by_kind.values())

    def as_list(self) -> list[str]:
        out: list[str] = []
        for kind, messages in self._by_kind.items():
            out.extend(messages[:MAX_PER_KIND])
            if len(messages) > MAX_PER_KIND:
                out.append(f"... and {len(messages) - MAX_PER_KIND} more ({kind})")
        return out

    def raise_if_any(self, source: object) -> None:
        if self:
            raise DatasetError(source, self.as_list())


def listing(names: Sequence[str]) -> str:
    """Comma-separated names, the first `MAX_PER_KIND` in full and the rest counted."""
    shown = ", ".join(names[:MAX_PER_KIND])
    if len(names) > MAX_PER_KIND:
        shown += f", ... ({len(names) - MAX_PER_KIND} more)"
    return shown
