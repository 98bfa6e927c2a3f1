"""Live depth: frames from a source, as they arrive, to filtered depths; the focus lock.

- `microdepth.live._watch`: `watch` runs the estimator on each frame of a
  source, filters the depths and writes one `LiveRow` per frame.
- `microdepth.live._lock`: `FocusLock` moves a Z stage to hold the robot at a
  target depth, and `lock` runs it over a source.
"""

from microdepth.live._lock import (
    LOCK_COLUMNS,
    CoreZStage,
    FocusLock,
    LockRow,
    ZStage,
    format_lock_row,
    lock,
)
from microdepth.live._watch import (
    CSV_COLUMNS,
    LiveRow,
    WatchSummary,
    format_row,
    open_live_source,
    warm_frame,
    watch,
)

__all__ = [
    "CSV_COLUMNS",
    "LOCK_COLUMNS",
    "CoreZStage",
    "FocusLock",
    "LiveRow",
    "LockRow",
    "WatchSummary",
    "ZStage",
    "format_lock_row",
    "format_row",
    "lock",
    "open_live_source",
    "warm_frame",
    "watch",
]
