"""The microscope: combines a sample, optics and a camera into frames.

`Microscope.intensity` is the noise-free physics (1.0 = background);
`Microscope.record` adds the camera. `render` and `render_scan` are the
one-call front doors: a robot by name, depths in um, a seed.

A z-scan of one pose passes through the robot once per wavelength (the exit
spectrum at the robot's reference plane) and reuses that spectrum for every
depth, with source points x depths batched into one FFT call.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from microdepth._errors import ConfigError
from microdepth.simulate._camera import Camera, IlluminationField
from microdepth.simulate._optics import Imager, Optics, exit_spectrum, fast_size
from microdepth.simulate._sample import Pose, Robot, create_robot, occupancy_slices

__all__ = ["Microscope", "Sample", "Scan", "render", "render_scan"]

#: Smallest frame side accepted.
MIN_SIZE = 32
#: Largest phase step per slice of the beam propagation, rad.
MAX_PHASE_PER_SLICE = 0.6


@dataclass(frozen=True)
class Sample:
    """A robot in a pose; its index comes from the robot, the medium's from the optics."""

    robot: Robot
    pose: Pose = field(default_factory=Pose)


@dataclass(frozen=True)
class Scan:
    """Frames of one pose at several depths.

    Attributes
    ----------
    images : (Z, H, W) uint8 or uint16 ndarray
    depths_um : (Z,) float64 ndarray
    shifts_um : (Z, 2) float64 ndarray
        Lateral (row, col) position of the robot's origin from the frame centre.
    flicker : (Z,) float64 ndarray
        Lamp brightness factor of each frame.
    illumination : IlluminationField
    """

    images: np.ndarray
    depths_um: np.ndarray
    shifts_um: np.ndarray
    flicker: np.ndarray
    illumination: IlluminationField


@functools.lru_cache(maxsize=4)
def _imager(optics: Optics, wavelength_um: float, grid: int, device: str) -> Imager:
    """Imagers are reused across scans with the same optics (their set-up is not free)."""
    return Imager(optics, wavelength_um, grid, torch.device(device))


class Microscope:
    """Brightfield microscope: optics plus camera, framing ``size`` x ``size`` pixels.

    Parameters
    ----------
    optics : Optics
    camera : Camera
    size : int
        Frame side in pixels (>= 32).
    device : str or torch.device
        Where the wave optics runs ("cpu", "cuda").
    """

    def __init__(
        self,
        optics: Optics | None = None,
        camera: Camera | None = None,
        *,
        size: int = 256,
        device: str | torch.device = "cpu",
    ) -> None:
        if not isinstance(size, int) or size < MIN_SIZE:
            raise ConfigError(f"size must be an integer >= {MIN_SIZE} pixels, got {size!r}")
        self.optics = optics if optics is not None else Optics()
        self.camera = camera if camera is not None else Camera()
        self.size = size
        self.device = torch.device(device)

    def grid_for(self, robot: Robot) -> int:
        """Padded grid side: the frame times ``pad_factor``, and room for the robot."""
        lo, hi = robot.bounds()
        reach_um = float(np.max(np.linalg.norm(np.stack([lo, hi]), axis=1)))
        robot_px = 2.0 * reach_um / self.optics.pixel_um + 48
        return fast_size(math.ceil(max(self.size * self.optics.pad_factor, robot_px)))

    def exit_spectra(self, sample: Sample) -> tuple[int, list[torch.Tensor]]:
        """One pass through the robot per wavelength.

        Returns
        -------
        grid : int
            Side N of the padded grid.
        spectra : list of (N, N) complex64 tensors
            Exit spectrum at the reference plane, one per wavelength.
        """
        opt = self.optics
        grid = self.grid_for(sample.robot)
        dn = sample.robot.n_particle - opt.n_medium
        k0_max = 2.0 * math.pi / min(opt.wavelengths_um)
        dz_um = min(0.2, MAX_PHASE_PER_SLICE / max(1e-9, k0_max * abs(dn)))
        slices = occupancy_slices(
            sample.robot, sample.pose, grid=grid, pixel_um=opt.pixel_um, dz_um=dz_um
        )
        occ = torch.zeros((slices.occupancy.shape[0], grid, grid), dtype=torch.float32)
        n_r, n_c = slices.occupancy.shape[1:]
        occ[:, slices.row0 : slices.row0 + n_r, slices.col0 : slices.col0 + n_c] = torch.from_numpy(
            slices.occupancy
        )
        occ = occ.to(self.device)
        spectra = [
            exit_spectrum(
                occ,
                dn=dn,
                dz_um=slices.dz_um,
                z_top_um=slices.z_top_um,
                wavelength_um=wl,
                n_medium=opt.n_medium,
                pixel_um=opt.pixel_um,
            )
            for wl in opt.wavelengths_um
        ]
        return grid, spectra

    def intensity(
        self,
        sample: Sample,
        depths_um: Sequence[float] | np.ndarray,
        shifts_um: np.ndarray | None = None,
        *,
        spectra: tuple[int, list[torch.Tensor]] | None = None,
    ) -> np.ndarray:
        """Noise-free intensity frames, 1.0 = unobstructed illumination.

        Parameters
        ----------
        sample : Sample
        depths_um : (Z,) sequence of float
            Stage defocus of each frame (> 0: focal plane downstream of the robot).
        shifts_um : (Z, 2) ndarray, optional
            Lateral (row, col) displacement per frame, added to the pose's offset.
        spectra : (grid, spectra), optional
            ``exit_spectra(sample)`` computed before, so that several calls on
            one pose pass through the robot once.

        Returns
        -------
        (Z, size, size) float32 ndarray
        """
        depths = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
        if depths.ndim != 1 or not np.all(np.isfinite(depths)):
            raise ConfigError("depths_um must be a finite 1-D sequence of depths in um")
        shifts = np.zeros((depths.size, 2)) if shifts_um is None else np.asarray(shifts_um, float)
        if shifts.shape != (depths.size, 2):
            raise ConfigError(f"shifts_um must have shape ({depths.size}, 2), got {shifts.shape}")
        shifts = shifts + np.asarray(sample.pose.offset_um, dtype=np.float64)[None, :]
        grid, spectra_ = self.exit_spectra(sample) if spectra is None else spectra
        opt = self.optics
        weights = np.asarray(opt.wavelength_weights, np.float64)
        weights = weights / weights.sum()
        start = (grid - self.size) // 2
        total = torch.zeros((depths.size, self.size, self.size), dtype=torch.float32)
        z_t = torch.as_tensor(depths, dtype=torch.float32)
        s_t = torch.as_tensor(shifts, dtype=torch.float32)
        for wl, w, spec in zip(opt.wavelengths_um, weights, spectra_, strict=True):
            imager = _imager(opt, wl, grid, str(self.device))
            frames = imager.intensity(spec, z_t, s_t)
            crop = frames[:, start : start + self.size, start : start + self.size]
            total += float(w) * crop.cpu()
        return total.numpy()

    def record(
        self,
        sample: Sample,
        depths_um: Sequence[float] | np.ndarray,
        rng: np.random.Generator,
        *,
        shifts_um: np.ndarray | None = None,
        flicker: np.ndarray | None = None,
        illumination: IlluminationField | None = None,
    ) -> tuple[np.ndarray, IlluminationField]:
        """Camera frames of the sample at each depth.

        Returns
        -------
        images : (Z, size, size) uint8 or uint16 ndarray
        illumination : IlluminationField
            The recording's fixed pattern (drawn from ``rng`` unless given).
        """
        inten = self.intensity(sample, depths_um, shifts_um)
        if illumination is None:
            illumination = self.camera.illumination((self.size, self.size), rng)
        flick = np.ones(inten.shape[0]) if flicker is None else np.asarray(flicker, float)
        images = np.stack(
            [
                self.camera.expose(frame, illumination, rng, flicker=float(f))
                for frame, f in zip(inten, flick, strict=True)
            ]
        )
        return images, illumination


def _as_robot(robot: str | Robot) -> Robot:
    return create_robot(robot) if isinstance(robot, str) else robot


def render_scan(
    robot: str | Robot,
    depths_um: Sequence[float] | np.ndarray,
    *,
    seed: int = 0,
    size: int = 256,
    preset: str = "fast",
    optics: Optics | None = None,
    camera: Camera | None = None,
    pose: Pose | None = None,
    drift_um_per_frame: tuple[float, float] = (0.0, 0.0),
    flicker_std: float = 0.0,
    device: str | torch.device = "cpu",
) -> Scan:
    """Render one pose at many depths, reusing one pass through the robot.

    Parameters
    ----------
    robot : str or Robot
        A registered name (`list_robots`) or a built robot.
    depths_um : (Z,) sequence of float
        Depth of each frame, in order.
    seed : int
        Seeds the camera's fixed pattern, noise and flicker.
    size : int
        Frame side, pixels.
    preset : {"fast", "hifi"}
        Optics preset, used when ``optics`` is None.
    optics, camera, pose : optional
        Override the defaults (`Optics.preset(preset)`, `Camera()`, `Pose()`).
    drift_um_per_frame : (float, float)
        Lateral (row, col) drift of the robot per frame.
    flicker_std : float
        Relative standard deviation of the lamp brightness per frame.
    device : str or torch.device

    Returns
    -------
    Scan
    """
    opt = optics if optics is not None else Optics.preset(preset)
    scope = Microscope(opt, camera, size=size, device=device)
    depths = np.atleast_1d(np.asarray(depths_um, dtype=np.float64))
    rng = np.random.default_rng(seed)
    steps = np.arange(depths.size, dtype=np.float64)[:, None]
    shifts = steps * np.asarray(drift_um_per_frame, dtype=np.float64)[None, :]
    flicker = 1.0 + flicker_std * rng.standard_normal(depths.size)
    sample = Sample(_as_robot(robot), pose if pose is not None else Pose())
    images, field_ = scope.record(sample, depths, rng, shifts_um=shifts, flicker=flicker)
    positions = shifts + np.asarray(sample.pose.offset_um)[None, :]
    return Scan(images, depths, positions, flicker, field_)


def render(
    robot: str | Robot,
    depth_um: float,
    *,
    seed: int = 0,
    size: int = 256,
    preset: str = "fast",
    optics: Optics | None = None,
    camera: Camera | None = None,
    pose: Pose | None = None,
    device: str | torch.device = "cpu",
) -> np.ndarray:
    """Render one frame of ``robot`` at ``depth_um``.

    Returns
    -------
    (size, size) uint8 ndarray (uint16 for a 16-bit camera)

    Examples
    --------
    >>> frame = render("spring", 3.0, seed=1)
    >>> frame.shape, frame.dtype
    ((256, 256), dtype('uint8'))
    """
    scan = render_scan(
        robot,
        [depth_um],
        seed=seed,
        size=size,
        preset=preset,
        optics=optics,
        camera=camera,
        pose=pose,
        device=device,
    )
    return scan.images[0]
