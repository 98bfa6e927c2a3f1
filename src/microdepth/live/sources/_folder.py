"""A folder a camera writes frames into, polled until an idle timeout."""

from __future__ import annotations

import math
import os
import re
import threading
import time
from collections.abc import Callable, Container, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from microdepth._errors import ConfigError, FrameError, InputError
from microdepth.io import FRAME_SUFFIXES, read_image
from microdepth.live.sources._base import Frame, FrameSource, _positive


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


#: (size in bytes, mtime in ns, inode) of a file: a change of any is a new version.
_State = tuple[int, int, int]


class FolderSource(FrameSource):
    """Frames written into a folder, taken as they are completed.

    Each poll lists the frame files (by suffix, `microdepth.io.FRAME_SUFFIXES`;
    hidden files and temporary names such as ``x.png.tmp`` never match) in
    natural name order (``img2`` before ``img10``). A file is taken once its
    size and mtime are unchanged for ``settle_s`` and it decodes completely.
    Every version of a file gives exactly one frame: one still undecodable
    or empty ``give_up_s`` after it stopped changing is yielded as a bad frame
    (``problem`` set) and listed in ``skipped``; a file that changes (size,
    mtime or inode) after its frame, good or bad, is a new version and gives
    another frame under the same name. The idle timeout counts from the last
    change seen (a new file, a file that grew, a frame taken); a file waiting
    unchanged does not hold it off, and the files still pending when it fires
    get their verdict then. A writer that renames a temporary file is seen
    only once complete. A file with another suffix is noted once (``notes``,
    and ``on_note`` when set).

    Frame times are seconds from the first frame, never negative and never
    decreasing: with ``clock="mtime"`` from the file's mtime, where an mtime
    after the moment the file is taken (a clock set wrong) counts as that
    moment, and one before the previous frame's time (an old file) as that
    time; with ``"arrival"`` from the monotonic clock when the file is taken.

    Parameters
    ----------
    path : path-like
        The folder (must exist).
    existing : bool
        Also take the files already there at the start; False: only new ones
        (and new versions of the old ones).
    poll_s : float
        Time between polls of the folder.
    settle_s : float
        How long a file must stay unchanged before it is read.
    idle_timeout_s : float or None
        Stop when nothing has changed for this long; None waits for `stop`.
    give_up_s : float
        Report a file as bad once it stays undecodable or empty this long.
    clock : {"mtime", "arrival"}
        Frame time from the file's mtime or from when it was taken.
    recheck_s : float
        How often the files already taken are looked at again for a new
        version (new files are looked for at every poll; at most a quarter of
        ``idle_timeout_s``); a folder of thousands of taken files then costs a
        ``stat`` of each only this often.
    on_note : callable, optional
        Called with each one-line note (a file not read for its suffix).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        existing: bool = True,
        poll_s: float = 0.05,
        settle_s: float = 0.05,
        idle_timeout_s: float | None = 10.0,
        give_up_s: float = 2.0,
        clock: str = "mtime",
        recheck_s: float = 0.5,
        on_note: Callable[[str], None] | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise InputError(f"{self.path}: no such folder to watch")
        self.poll_s = float(_positive("poll_s", poll_s) or 0.0)
        self.settle_s = float(settle_s)
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ConfigError(f"settle_s must be 0 or more seconds, got {settle_s!r}")
        self.idle_timeout_s = _positive("idle_timeout_s", idle_timeout_s, allow_none=True)
        self.give_up_s = float(_positive("give_up_s", give_up_s) or 0.0)
        if clock not in ("mtime", "arrival"):
            raise ConfigError(f"clock must be 'mtime' or 'arrival', got {clock!r}")
        self.clock = clock
        # A new version must be seen before the idle timeout can fire.
        self.recheck_s = float(_positive("recheck_s", recheck_s) or 0.0)
        if self.idle_timeout_s is not None:
            self.recheck_s = min(self.recheck_s, self.idle_timeout_s / 4)
        self._rechecked_at = -math.inf
        self.on_note: Callable[[str], None] | None = None
        #: One line for each file not read for its suffix, in the order seen.
        self.notes: list[str] = []
        self._noted: set[str] = set()
        self._suffixes = {s.lower() for s in FRAME_SUFFIXES}
        self._taken: dict[str, _State] = {}  # name -> the version its last frame came from
        if not existing:
            self._taken.update((p.name, state) for p, state in self._candidates())
            self._noted.clear()  # noted at the first poll, not here
            self.notes.clear()
        self.on_note = on_note
        #: Files reported as bad (never decoded, or stayed empty), with the problem.
        self.skipped: list[tuple[str, str]] = []
        self._stop = threading.Event()
        self._index = 0
        self._t0: float | None = None
        self._last_t = 0.0

    def stop(self) -> None:
        """Make the iteration end at its next poll (callable from another thread)."""
        self._stop.set()

    close = stop

    def _note(self, name: str) -> None:
        """Note once that ``name`` is not read; a temporary name (``x.png.tmp``) is not noted."""
        stem, suffix = os.path.splitext(name)
        if name in self._noted or os.path.splitext(stem)[1].lower() in self._suffixes:
            return
        self._noted.add(name)
        kind = f"suffix {suffix.lower()!r}" if suffix else "no suffix"
        text = f"{self.path / name}: not read ({kind}; frames are {' '.join(FRAME_SUFFIXES)})"
        self.notes.append(text)
        if self.on_note is not None:
            self.on_note(text)

    def _candidates(self, pending: Container[str] = ()) -> list[tuple[Path, _State]]:
        """Frame files with a version not taken yet, in natural name order, with their state.

        A taken file is looked at again only at a recheck, or while its new
        version is ``pending`` (seen, not yet settled).
        """
        try:
            entries = list(os.scandir(self.path))
        except OSError as exc:
            raise InputError(f"{self.path}: cannot list the folder ({exc})") from None
        now = time.monotonic()
        recheck = now - self._rechecked_at >= self.recheck_s
        if recheck:
            self._rechecked_at = now
        out = []
        for entry in entries:
            name = entry.name
            if name.startswith("."):
                continue
            try:
                if not entry.is_file():
                    continue
                if os.path.splitext(name)[1].lower() not in self._suffixes:
                    self._note(name)
                    continue
                if not recheck and name in self._taken and name not in pending:
                    continue
                st = entry.stat()
            except FileNotFoundError:  # renamed or deleted meanwhile
                continue
            state = (st.st_size, st.st_mtime_ns, st.st_ino)
            if self._taken.get(name) != state:
                out.append((Path(entry.path), state))
        return sorted(out, key=lambda item: _natural_key(item[0].name))

    def _stamp(self, mtime_ns: int) -> float:
        """Seconds from the first frame of a frame taken now (see the class's frame times)."""
        if self.clock == "mtime":
            stamp = min(mtime_ns / 1e9, time.time())
        else:
            stamp = time.monotonic()
        if self._t0 is None:
            self._t0 = stamp
        self._last_t = max(stamp - self._t0, self._last_t)
        return self._last_t

    def _take(
        self, path: Path, state: _State, image: np.ndarray | None, problem: str = ""
    ) -> Frame:
        """The frame of one version of a file, good (``image``) or bad (``problem``)."""
        self._taken[path.name] = state
        if image is None:
            self.skipped.append((path.name, problem))
            image = np.zeros((0, 0), np.uint8)
        frame = Frame(self._index, self._stamp(state[1]), image, path.name, problem)
        self._index += 1
        return frame

    def _verdict(
        self, path: Path, state: _State, quiet_s: float, *, final: bool = False
    ) -> Frame | None:
        """The file's frame once it decodes or is given up (``final``: now); else None."""
        give_up = final or quiet_s >= self.give_up_s
        when = "when the watch ended" if final else f"{quiet_s:.1f} s after its last change"
        if state[0] == 0:
            return self._take(path, state, None, f"empty file {when}") if give_up else None
        try:
            image = read_image(path)
        except FrameError as exc:
            return self._take(path, state, None, f"{exc.problem} {when}") if give_up else None
        return self._take(path, state, image)

    def __iter__(self) -> Iterator[Frame]:
        # name -> (state, monotonic time the state was first seen)
        seen: dict[str, tuple[_State, float]] = {}
        last_change = time.monotonic()
        while not self._stop.is_set():
            progressed = False
            candidates = self._candidates(seen)
            listed = {p.name for p, _ in candidates}
            for gone in [name for name in seen if name not in listed]:
                del seen[gone]  # deleted or renamed before it was complete
            for path, state in candidates:
                now = time.monotonic()
                before = seen.get(path.name)
                if before is None or before[0] != state:
                    seen[path.name] = (state, now)
                    last_change = now  # a file being written counts as activity
                    continue
                if now - before[1] < self.settle_s:
                    continue
                frame = self._verdict(path, state, now - before[1])
                if frame is None:
                    continue
                seen.pop(path.name, None)
                yield frame
                progressed = True
                last_change = time.monotonic()
                if self._stop.is_set():
                    return
            if progressed:
                continue
            if (
                self.idle_timeout_s is not None
                and time.monotonic() - last_change >= self.idle_timeout_s
            ):
                yield from self._last_verdicts(seen)
                return
            self._stop.wait(self.poll_s)

    def _last_verdicts(self, pending: dict[str, tuple[_State, float]]) -> Iterator[Frame]:
        """One frame for each file still pending when the watch ends."""
        for name in sorted(pending, key=_natural_key):
            frame = self._verdict(self.path / name, pending[name][0], 0.0, final=True)
            if frame is not None:
                yield frame
