"""Live frames of Micro-Manager: its core (pymmcore-plus) or the application (pycromanager)."""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from microdepth._errors import ConfigError, InputError
from microdepth.live._mmcore import PycromanagerCore, metadata_number, new_core, pycromanager_core
from microdepth.live.sources._base import Frame, FrameSource, _positive


class MMCoreSource(FrameSource):
    """Live frames of the current camera of Micro-Manager's core (pymmcore-plus).

    Starts a continuous sequence acquisition and yields every image it
    delivers; `close` stops the acquisition. The source ends when the camera
    stops delivering (the sequence is over and the buffer empty), after
    ``idle_timeout_s`` without an image, after ``max_frames`` or on `stop`.

    Parameters
    ----------
    core : CMMCorePlus, optional
        The core with its camera (default: a new ``CMMCorePlus``); any object
        with the ``CMMCorePlus`` methods used here will do.
    config : path, optional
        A Micro-Manager configuration file to load into the core.
    time_tag : str
        Metadata tag with the frame time in ms (the core's ``ElapsedTime-ms``);
        the arrival time when it is missing.
    stage_tag : str, optional
        Metadata tag with the Z stage position in um (default ``ZPositionUm``,
        else ``<focus device>-Position``).
    idle_timeout_s, max_frames, poll_s
        Stop after this long without an image (None: never), or after this
        many frames; the wait between checks of the camera buffer.
    """

    prefix = "mmcore"

    def __init__(
        self,
        core: Any = None,
        *,
        config: str | os.PathLike[str] | None = None,
        time_tag: str = "ElapsedTime-ms",
        stage_tag: str | None = None,
        idle_timeout_s: float | None = 10.0,
        max_frames: int | None = None,
        poll_s: float = 0.002,
    ) -> None:
        self._loop_options(idle_timeout_s, max_frames, poll_s)
        self.core: Any = new_core() if core is None else core
        if config is not None:
            path = Path(config)
            if not path.is_file():
                raise InputError(f"{path}: no such Micro-Manager configuration file")
            try:
                self.core.loadSystemConfiguration(str(path))
            except Exception as exc:  # the core raises its own types for a bad file
                raise InputError(f"{path}: Micro-Manager cannot load it ({exc})") from None
        if not self.core.getCameraDevice():
            raise ConfigError(
                f"mmcore: {config or 'the core'} has no current camera; give a configuration "
                "file with one (mmcore:CONFIG.cfg) or set the core's camera device"
            )
        self.time_tag = time_tag
        focus = self.core.getFocusDevice()
        self._stage_tags = [stage_tag] if stage_tag else ["ZPositionUm", f"{focus}-Position"]

    def _loop_options(
        self, idle_timeout_s: float | None, max_frames: int | None, poll_s: float
    ) -> None:
        self.idle_timeout_s = _positive("idle_timeout_s", idle_timeout_s, allow_none=True)
        self.poll_s = float(_positive("poll_s", poll_s) or 0.0)
        self.max_frames = None if max_frames is None else int(max_frames)
        self._running = False
        self._stop = threading.Event()

    def stop(self) -> None:
        """Make the iteration end at its next check (callable from another thread)."""
        self._stop.set()

    def _frame(self, index: int, t0: float | None) -> tuple[Frame, float]:
        image, tags = self.core.popNextImageAndMD()
        ms = metadata_number(tags, self.time_tag)
        stamp = time.monotonic() if ms is None else ms / 1e3
        t0 = stamp if t0 is None else t0
        stage = next(
            (v for k in self._stage_tags if (v := metadata_number(tags, k)) is not None), math.nan
        )
        name = f"{self.prefix}#{index}"
        return Frame(index, stamp - t0, np.asarray(image), name, stage_um=stage), t0

    def __iter__(self) -> Iterator[Frame]:
        core = self.core
        core.startContinuousSequenceAcquisition(0)
        self._running = True
        index = 0
        t0: float | None = None
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.max_frames is not None and index >= self.max_frames:
                    return
                if core.getRemainingImageCount() == 0:
                    # a camera that stopped delivering ends the source, its frames kept
                    if not core.isSequenceRunning() and core.getRemainingImageCount() == 0:
                        return
                    if (
                        self.idle_timeout_s is not None
                        and time.monotonic() - last >= self.idle_timeout_s
                    ):
                        return
                    self._stop.wait(self.poll_s)
                    continue
                frame, t0 = self._frame(index, t0)
                yield frame
                index += 1
                last = time.monotonic()
        finally:
            self.close()

    def close(self) -> None:
        if self._running:
            self._running = False
            self.core.stopSequenceAcquisition()


class MicroManagerSource(MMCoreSource):
    """Live frames of the Micro-Manager application's camera through pycromanager:
    the loop of `MMCoreSource` on pycromanager's ``Core``.

    Parameters
    ----------
    core : object, optional
        pycromanager's ``Core`` (or an object with its snake_case methods
        ``start_continuous_sequence_acquisition``, ``get_remaining_image_count``,
        ``pop_next_tagged_image``, ``is_sequence_running``,
        ``stop_sequence_acquisition``); default: connect on ``port``.
    port : int, optional
        The Micro-Manager server port (pycromanager's default when None).
    idle_timeout_s, max_frames, poll_s
        As for `MMCoreSource`.
    """

    prefix = "mm"

    def __init__(
        self,
        core: Any = None,
        *,
        port: int | None = None,
        idle_timeout_s: float | None = 10.0,
        max_frames: int | None = None,
        poll_s: float = 0.002,
    ) -> None:
        self._loop_options(idle_timeout_s, max_frames, poll_s)
        self.core = PycromanagerCore(pycromanager_core(port) if core is None else core)
        self.time_tag = "ElapsedTime-ms"
        self._stage_tags = []
