"""A simulated microscope for Micro-Manager's core: a camera and a Z stage written in Python.

`SimulatedMicroscope` holds one robot in one pose, moves it the way a
trapped robot drifts (`Drift`: a slow ramp and a random walk in z, and in x
and y, at rates the user sets, drawn from an explicit NumPy generator), and
renders what the camera sees through the wave-optics simulator
(`microdepth.simulate`): the robot at depth ``stage z - robot z`` with the
camera's shading, dust and noise. `SimulatedMicroscope.install` loads two
Python devices into pymmcore-plus's ``UniMMCore`` (optional: ``pip install
'microdepth[mmcore]'``): a camera (``SimCamera``) whose sequence acquisition
delivers these frames, and a Z stage (``SimZ``) with hard limits, which
refuses a move outside them like a real drive. Everything that reads
Micro-Manager (`microdepth.live.sources.MMCoreSource`, `microdepth.live.FocusLock`)
then runs on it unchanged.

Rendering: the pass of the light through the robot (its exit spectrum,
`microdepth.simulate.Microscope.exit_spectra`) depends only on the pose, so
it is computed once; each frame only propagates that spectrum to its depth
and shifts it sideways (a phase ramp), one batched FFT per wavelength (see
`microdepth.simulate.Imager`). The frames are the simulator's own, exact
at every depth, with no look-up table.

Conventions: z is along the light, um; the stage position is the focal
plane's z, so the rendered depth is ``stage_um - robot_z_um`` (the
simulator's sign: > 0 puts the focal plane downstream of the robot) and a
stage move of +1 um changes the depth by +1 um. The robot's lateral
position (row, col) is in um from the frame centre.

Each frame's time is the simulated clock, ``index * interval_s``, written
into the image metadata under `TIME_TAG` (the core's own ``ElapsedTime-ms``
is the wall clock); the stage position at the exposure goes under
``ZPositionUm``. With ``realtime=False`` the camera renders the next frame
as soon as the last one has been taken from the core's buffer (a reader
that falls behind gets them one by one, as fast as it can read), so a run
does not wait for the clock; ``realtime=True`` paces the frames by
``interval_s`` of wall time.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from microdepth._errors import ConfigError
from microdepth.live._mmcore import new_core, optional_import
from microdepth.simulate import (
    Camera,
    Imager,
    Microscope,
    Optics,
    Pose,
    Robot,
    Sample,
    create_robot,
)

__all__ = ["TIME_TAG", "Drift", "Exposure", "SimulatedMicroscope"]

#: Image metadata tag with the simulated frame time, ms.
TIME_TAG = "SimulatedTime-ms"
#: Longest wait of the camera for the last frame to be taken (then it renders anyway).
_MAX_WAIT_S = 1.0


@dataclass(frozen=True)
class Drift:
    """How the robot moves, per second of simulated time.

    Attributes
    ----------
    z_rate_um_s : float
        Steady ramp of the robot's z, um/s.
    z_walk_um : float
        Random walk of z: standard deviation after one second, um/sqrt(s)
        (``z_walk_um * sqrt(dt)`` per step of ``dt`` seconds).
    xy_rate_um_s : (float, float)
        Steady lateral ramp (row, col), um/s.
    xy_walk_um : float
        Random walk of each lateral axis, um/sqrt(s).
    """

    z_rate_um_s: float = 0.0
    z_walk_um: float = 0.0
    xy_rate_um_s: tuple[float, float] = (0.0, 0.0)
    xy_walk_um: float = 0.0

    def __post_init__(self) -> None:
        values = (self.z_rate_um_s, self.z_walk_um, *self.xy_rate_um_s, self.xy_walk_um)
        if not all(math.isfinite(v) for v in values) or min(self.z_walk_um, self.xy_walk_um) < 0:
            raise ConfigError(f"drift rates must be finite and the walks >= 0, got {self}")


@dataclass(frozen=True)
class Exposure:
    """What one frame showed (the truth a test or a figure compares against).

    ``depth_um = stage_um - robot_z_um``; ``in_view`` is False when the
    robot lay wholly outside the frame (the frame then shows none of it).
    """

    index: int
    time_s: float
    stage_um: float
    robot_z_um: float
    depth_um: float
    robot_row_um: float
    robot_col_um: float
    in_view: bool


class SimulatedMicroscope:
    """A robot under a brightfield microscope with a camera and a Z stage.

    Parameters
    ----------
    robot : str or Robot
        A registered robot (`microdepth.simulate.list_robots`) or a built one.
    rng : numpy.random.Generator
        Draws the camera's fixed pattern, its noise and the drift.
    size : int
        Frame side, pixels.
    preset : {"fast", "hifi"}
        Optics preset when ``optics`` is not given.
    optics, camera, pose : optional
        The simulator's optics, camera and the robot's pose.
    drift : Drift
        The robot's motion.
    interval_s : float
        Simulated time between frames.
    realtime : bool
        Pace the frames by ``interval_s`` of wall time (else as fast as they
        are read).
    stage_um, robot_z_um : float
        Start positions (the start depth is their difference).
    stage_limits_um : (float, float)
        Range the stage can reach; a move outside it is refused.
    max_frames : int, optional
        The camera stops delivering after this many frames (a camera that
        fails; None: never).
    device : str
        Where the wave optics runs.

    Attributes
    ----------
    history : list of Exposure
        One entry per frame rendered, in order.
    """

    def __init__(
        self,
        robot: str | Robot = "dumbbell",
        *,
        rng: np.random.Generator,
        size: int = 256,
        preset: str = "fast",
        optics: Optics | None = None,
        camera: Camera | None = None,
        pose: Pose | None = None,
        drift: Drift | None = None,
        interval_s: float = 0.05,
        realtime: bool = False,
        stage_um: float = 0.0,
        robot_z_um: float = 0.0,
        stage_limits_um: tuple[float, float] = (-100.0, 100.0),
        max_frames: int | None = None,
        device: str = "cpu",
    ) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        if not (math.isfinite(interval_s) and interval_s > 0):
            raise ConfigError(f"interval_s must be a positive number of seconds, got {interval_s}")
        lo, hi = (float(v) for v in stage_limits_um)
        if not lo < hi:
            raise ConfigError(f"stage_limits_um needs LO < HI, got {stage_limits_um}")
        self.stage_limits_um = (lo, hi)
        self.rng = rng
        self.drift = drift if drift is not None else Drift()
        self.interval_s = float(interval_s)
        self.realtime = bool(realtime)
        self.max_frames = max_frames
        self.robot = create_robot(robot) if isinstance(robot, str) else robot
        self.history: list[Exposure] = []
        self._lock = threading.Lock()
        self._stage = self._within_limits(float(stage_um))
        self._robot = np.array([float(robot_z_um), 0.0, 0.0])  # z, row, col in um
        self._time_s = 0.0
        self._core: Any = None
        self._optics = optics if optics is not None else Optics.preset(preset)
        self._camera, self._pose = camera, pose if pose is not None else Pose()
        lo_um, hi_um = self.robot.bounds()
        self._reach_um = float(np.max(np.linalg.norm(np.stack([lo_um, hi_um]), axis=1)))
        self.size = int(size)
        self.device = device

    # ------------------------------------------------------------------ optics

    @functools.cached_property
    def _imaging(self) -> tuple[Microscope, list[tuple[Imager, torch.Tensor, float]], int]:
        """The microscope, (imager, exit spectrum, weight) per wavelength, the grid side.

        The grid is padded so that a robot just out of view (centre more than
        half a frame plus its reach from the centre) cannot wrap round the
        periodic grid into the frame.
        """
        reach_px = self._reach_um / self._optics.pixel_um
        pad = max(self._optics.pad_factor, (self.size + 2.0 * reach_px + 16.0) / self.size)
        optics = self._optics.with_(pad_factor=pad)
        scope = Microscope(optics, self._camera, size=self.size, device=self.device)
        sample = Sample(self.robot, self._pose)
        grid, spectra = scope.exit_spectra(sample)
        weights = np.asarray(optics.wavelength_weights, np.float64)
        weights = weights / weights.sum()
        parts = [
            (Imager(optics, wl, grid, torch.device(self.device)), spec, float(w))
            for wl, spec, w in zip(optics.wavelengths_um, spectra, weights, strict=True)
        ]
        return scope, parts, grid

    @functools.cached_property
    def _field(self) -> Any:
        scope = self._imaging[0]
        return scope.camera.illumination((self.size, self.size), self.rng)

    def intensity(self, depth_um: float, shift_um: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """Noise-free (size, size) float32 intensity of the robot at ``depth_um``,
        shifted by ``shift_um`` (row, col) from the pose's offset; 1.0 = background."""
        _, parts, grid = self._imaging
        if not self.in_view(shift_um):
            return np.ones((self.size, self.size), np.float32)
        shift = np.asarray(shift_um, np.float64) + np.asarray(self._pose.offset_um, np.float64)
        start = (grid - self.size) // 2
        total = torch.zeros((self.size, self.size), dtype=torch.float32)
        z = torch.tensor([float(depth_um)], dtype=torch.float32)
        s = torch.as_tensor(shift[None], dtype=torch.float32)
        for imager, spectrum, weight in parts:
            frame = imager.intensity(spectrum, z, s)[0]
            total += weight * frame[start : start + self.size, start : start + self.size].cpu()
        return total.numpy()

    def in_view(self, shift_um: Sequence[float]) -> bool:
        """Whether any of the robot can lie in the frame at this lateral shift (row, col) um."""
        shift = np.asarray(shift_um, np.float64) + np.asarray(self._pose.offset_um, np.float64)
        half_um = self.size / 2.0 * self._optics.pixel_um
        return bool(np.max(np.abs(shift)) <= half_um + self._reach_um)

    def render(self, depth_um: float, shift_um: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
        """One camera frame (size, size), uint8 (uint16 for a 16-bit camera), with noise."""
        scope = self._imaging[0]
        return scope.camera.expose(self.intensity(depth_um, shift_um), self._field, self.rng)

    # ------------------------------------------------------------------ state
    def _within_limits(self, z_um: float) -> float:
        lo, hi = self.stage_limits_um
        if not (math.isfinite(z_um) and lo <= z_um <= hi):
            raise ConfigError(
                f"SimZ: {z_um:g} um is outside the stage limits {lo:g} .. {hi:g} um; not moved"
            )
        return z_um

    @property
    def stage_um(self) -> float:
        """The Z stage position, um."""
        with self._lock:
            return self._stage

    @stage_um.setter
    def stage_um(self, z_um: float) -> None:
        checked = self._within_limits(float(z_um))
        with self._lock:
            self._stage = checked

    @property
    def robot_um(self) -> tuple[float, float, float]:
        """The robot's (z, row, col) now, um."""
        with self._lock:
            z, row, col = self._robot
        return float(z), float(row), float(col)

    def place_robot(
        self, z_um: float | None = None, row_um: float | None = None, col_um: float | None = None
    ) -> None:
        """Put the robot somewhere (the drift goes on from there); None keeps an axis."""
        with self._lock:
            for axis, value in enumerate((z_um, row_um, col_um)):
                if value is not None:
                    self._robot[axis] = float(value)

    def _advance(self, dt: float) -> None:
        d = self.drift
        rates = np.array([d.z_rate_um_s, *d.xy_rate_um_s])
        walks = np.array([d.z_walk_um, d.xy_walk_um, d.xy_walk_um])
        step = rates * dt + walks * math.sqrt(dt) * self.rng.standard_normal(3)
        with self._lock:
            self._robot += step

    def expose(self) -> tuple[np.ndarray, Exposure]:
        """Render the next frame: the robot moves by one interval (not before the
        first frame), then the camera takes it at the stage position now."""
        index = len(self.history)
        if index:
            self._advance(self.interval_s)
            self._time_s += self.interval_s
        stage = self.stage_um
        z, row, col = self.robot_um
        depth = stage - z
        image = self.render(depth, (row, col))
        shot = Exposure(index, self._time_s, stage, z, depth, row, col, self.in_view((row, col)))
        self.history.append(shot)
        return image, shot

    # ------------------------------------------------------------------ devices
    def install(self, core: Any = None, *, camera: str = "SimCamera", stage: str = "SimZ") -> Any:
        """Load the camera and the Z stage into a ``UniMMCore`` and make them current.

        Parameters
        ----------
        core : UniMMCore, optional
            Default: a new one (`microdepth.live._mmcore.new_core`).
        camera, stage : str
            Device labels.

        Returns
        -------
        UniMMCore
            The core, with ``camera`` as its camera and ``stage`` as its focus device.
        """
        core = new_core(python_devices=True) if core is None else core
        camera_type, stage_type = _device_types()
        core.loadPyDevice(camera, camera_type(self))
        core.initializeDevice(camera)
        core.setCameraDevice(camera)
        core.loadPyDevice(stage, stage_type(self))
        core.initializeDevice(stage)
        core.setFocusDevice(stage)
        self._core = core
        return core

    def frames(self, n: int | None) -> Iterator[tuple[np.ndarray, Exposure]]:
        """Frames as the camera takes them: paced (``realtime``) or each once the
        last is read from the core's buffer; stops at ``max_frames``."""
        start = time.monotonic()
        count = 0
        while n is None or count < n:
            if self.max_frames is not None and len(self.history) >= self.max_frames:
                return
            if count:
                self._wait_turn(start + count * self.interval_s)
            yield self.expose()
            count += 1

    def _wait_turn(self, due: float) -> None:
        if self.realtime:
            time.sleep(max(0.0, due - time.monotonic()))
            return
        waited = time.monotonic()
        while self._core is not None and self._core.getRemainingImageCount() > 0:
            if time.monotonic() - waited > _MAX_WAIT_S:
                return
            time.sleep(0.001)


def _metadata(shot: Exposure) -> dict[str, str]:
    return {
        TIME_TAG: f"{shot.time_s * 1e3:.3f}",
        "ZPositionUm": f"{shot.stage_um:.6f}",
        "SimulatedDepth-um": f"{shot.depth_um:.6f}",
    }


@functools.cache
def _device_types() -> tuple[type, type]:
    """The camera and stage device classes (pymmcore-plus is imported only here)."""
    unicore = optional_import(
        "pymmcore_plus.experimental.unicore",
        "the simulated microscope",
        "pip install 'microdepth[mmcore]'",
    )

    class SimCamera(unicore.CameraDevice):  # type: ignore[name-defined]
        """The camera of a `SimulatedMicroscope`."""

        def __init__(self, scope: SimulatedMicroscope) -> None:
            super().__init__()
            self._scope = scope
            self._exposure_ms = 10.0

        def get_exposure(self) -> float:
            return self._exposure_ms

        def set_exposure(self, exposure: float) -> None:
            self._exposure_ms = float(exposure)

        def shape(self) -> tuple[int, int]:
            return (self._scope.size, self._scope.size)

        def dtype(self) -> Any:
            camera = self._scope._imaging[0].camera
            return np.uint8 if camera.bit_depth == 8 else np.uint16

        def start_sequence(
            self, n: int | None, get_buffer: Callable[[Sequence[int], Any], np.ndarray]
        ) -> Iterator[Mapping[str, str]]:
            for image, shot in self._scope.frames(n):
                buffer = get_buffer(image.shape, image.dtype)
                buffer[:] = image
                yield _metadata(shot)

    class SimZStage(unicore.StageDevice):  # type: ignore[name-defined]
        """The Z stage of a `SimulatedMicroscope` (refuses moves outside its limits)."""

        def __init__(self, scope: SimulatedMicroscope) -> None:
            super().__init__()
            self._scope = scope

        def set_position_um(self, val: float) -> None:
            self._scope.stage_um = val

        def get_position_um(self) -> float:
            return self._scope.stage_um

        def home(self) -> None:
            lo, hi = self._scope.stage_limits_um
            self._scope.stage_um = min(max(0.0, lo), hi)

        def stop(self) -> None:  # moves are instant
            return None

        def set_origin(self) -> None:
            raise ConfigError("SimZ: the simulated stage keeps its origin (positions are absolute)")

    return SimCamera, SimZStage
