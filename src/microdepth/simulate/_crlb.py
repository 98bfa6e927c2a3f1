"""The physical limit of depth precision: Cramer-Rao bounds on z from the simulator.

`depth_crlb` renders the noise-free frames of a robot in a pose
(`Microscope.intensity`), maps them to the camera's gray levels the way
`Camera.expose` does, and turns their derivatives into Fisher matrices of z
and the nuisance parameters (lateral shift, in-plane rotation, lamp
brightness), at full resolution and at the network's input (the ROI around
the robot, area-resized to the input side as `microdepth.physics.preprocess` does).
`microdepth.simulate._bins` summarises a bound over depth bins; `write_bound` writes the
CSV and JSON of `microdepth limit` (its figure is `microdepth.report.plot_bound`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from microdepth._errors import ConfigError
from microdepth.io import atomic_write_text, write_csv
from microdepth.physics.preprocess import ROI_SIZE, crop_roi
from microdepth.simulate._camera import Camera, IlluminationField
from microdepth.simulate._fisher import (
    PixelNoise,
    binned_fisher,
    central_difference,
    crlb,
    fisher_matrix,
)
from microdepth.simulate._optics import Optics
from microdepth.simulate._render import Microscope, Sample, _as_robot
from microdepth.simulate._sample import Pose, Robot

__all__ = [
    "NUISANCE",
    "BoundSettings",
    "DepthBound",
    "DerivativeSteps",
    "depth_crlb",
    "write_bound",
]

#: The nuisance parameters, in the order of the Fisher matrices after z:
#: lateral shift (row, col) in um, in-plane rotation in degrees, lamp gain (1 = nominal).
NUISANCE = ("row_um", "col_um", "rotation_deg", "gain")


@dataclass(frozen=True)
class DerivativeSteps:
    """Central-difference steps of the rendered frames' derivatives.

    Parameters
    ----------
    z_um : float
        Step in depth (the frames change on the scale of the depth of field,
        about 0.5 um at NA 1.3).
    shift_um : float
        Step of the lateral shift (the renderer's exact Fourier shift).
    rotation_deg : float
        Step of the in-plane rotation (each side is a new pass through the robot).
    """

    z_um: float = 0.01
    shift_um: float = 0.005
    rotation_deg: float = 0.25

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (value > 0 and math.isfinite(value)):
                raise ConfigError(f"derivative step {name} must be positive, got {value}")

    def halved(self) -> DerivativeSteps:
        """Every step halved (to check that the bound has converged)."""
        return DerivativeSteps(self.z_um / 2, self.shift_um / 2, self.rotation_deg / 2)


@dataclass(frozen=True)
class BoundSettings:
    """What a `DepthBound` was computed for.

    ``camera`` is the camera as used: its ``gain_e_per_dn`` is
    ``photons_per_pixel / background_dn``. ``illumination`` is ``"flat"``
    (gain 1 everywhere: no shading, vignetting or dust) or ``"given"``.
    ``image_size`` is None when no network-input bound was asked for.
    ``crop``: the network's input is the ``roi_size`` ROI around the robot
    (True) or the whole frame (False, ``roi_size`` = ``size``).
    """

    robot: str
    size: int
    roi_size: int
    image_size: int | None
    photons_per_pixel: float
    nuisance: tuple[str, ...]
    illumination: str
    optics: Optics
    camera: Camera
    pose: Pose
    steps: DerivativeSteps
    crop: bool = True

    def to_dict(self) -> dict[str, object]:
        """Plain types only (JSON)."""
        out: dict[str, object] = json.loads(json.dumps(asdict(self)))
        return out


@dataclass(frozen=True)
class DepthBound:
    """Cramer-Rao lower bounds on the depth of a simulated robot, per depth.

    Attributes
    ----------
    depths_um : (Z,) float64 ndarray
    crlb_known_um : (Z,) float64 ndarray
        Full resolution, pose and gain known: ``1 / sqrt(I_zz)``, um.
    crlb_full_um : (Z,) float64 ndarray
        Full resolution, nuisance parameters unknown: ``sqrt((I^-1)_zz)``, um.
    input_known_um, input_full_um : (Z,) float64 ndarray
        The same at the network's input (NaN without ``image_size``).
    fisher, fisher_input : (Z, P, P) float64 ndarray
        The Fisher matrices, parameters in the order of `parameters`, units
        1 / (unit_i unit_j); NaN without ``image_size`` for the input.
    settings : BoundSettings
    """

    depths_um: np.ndarray
    crlb_known_um: np.ndarray
    crlb_full_um: np.ndarray
    input_known_um: np.ndarray
    input_full_um: np.ndarray
    fisher: np.ndarray
    fisher_input: np.ndarray
    settings: BoundSettings

    #: Column names of `to_rows`.
    COLUMNS = ("depth_um", "crlb_known_um", "crlb_full_um", "input_known_um", "input_full_um")

    @property
    def parameters(self) -> tuple[str, ...]:
        """Names of the Fisher matrices' rows: z first, then the nuisance parameters."""
        return ("z_um", *self.settings.nuisance)

    def to_rows(self) -> list[tuple[float, ...]]:
        """One row per depth, in the order of `COLUMNS` (um; inf where the bound diverges)."""
        cols = [getattr(self, name) for name in ("depths_um", *self.COLUMNS[1:])]
        return [tuple(float(c[k]) for c in cols) for k in range(self.depths_um.size)]

    def to_dict(self) -> dict[str, object]:
        """Settings and rows in plain types (JSON; inf and NaN stay floats)."""
        rows = [dict(zip(self.COLUMNS, row, strict=True)) for row in self.to_rows()]
        return {"settings": self.settings.to_dict(), "parameters": self.parameters, "rows": rows}


def _check_nuisance(nuisance: Sequence[str]) -> tuple[str, ...]:
    names = tuple(nuisance)
    unknown = [n for n in names if n not in NUISANCE]
    if unknown or len(set(names)) != len(names):
        raise ConfigError(f"nuisance must be distinct names from {NUISANCE}, got {names}")
    return tuple(n for n in NUISANCE if n in names)


def _check_depths(depths_um: Sequence[float] | np.ndarray) -> np.ndarray:
    depths = np.atleast_1d(np.asarray(depths_um, np.float64))
    if depths.ndim != 1 or depths.size == 0 or not np.all(np.isfinite(depths)):
        raise ConfigError("depths_um must be a non-empty finite 1-D sequence of depths in um")
    return depths


class _PoseJacobian:
    """Noise-free frames of one pose and their derivatives, one pass through the robot per pose.

    The centre pose's exit spectrum serves the frames at z, z +- h and the
    laterally shifted ones (the renderer's Fourier shift); the rotation needs
    two more poses, each rendered once for every depth.
    """

    def __init__(
        self, scope: Microscope, sample: Sample, steps: DerivativeSteps, nuisance: tuple[str, ...]
    ) -> None:
        self.scope, self.sample, self.steps, self.nuisance = scope, sample, steps, nuisance
        self.spectra = scope.exit_spectra(sample)
        self.turned: list[tuple[Sample, tuple[int, list[torch.Tensor]]]] = []
        if "rotation_deg" in nuisance:
            for sign in (1.0, -1.0):
                angle = sample.pose.rotation_deg + sign * steps.rotation_deg
                posed = Sample(sample.robot, replace(sample.pose, rotation_deg=angle))
                self.turned.append((posed, scope.exit_spectra(posed)))

    def __call__(self, depths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Intensity (Z, H, W) and its derivatives (Z, P', H, W) (P' = parameters but gain).

        Intensities are 1.0 at the background; derivatives per unit of each
        parameter, by `central_difference` of the float32 frames (0 where the
        two frames differ by rounding alone).
        """
        n, hz, hs = depths.size, self.steps.z_um, self.steps.shift_um
        zs = [depths, depths + hz, depths - hz]
        shifts = [np.zeros((n, 2))] * 3
        moved = [axis for axis, name in enumerate(("row_um", "col_um")) if name in self.nuisance]
        for axis in moved:
            for sign in (1.0, -1.0):
                s = np.zeros((n, 2))
                s[:, axis] = sign * hs
                zs.append(depths)
                shifts.append(s)
        frames = self.scope.intensity(
            self.sample, np.concatenate(zs), np.concatenate(shifts), spectra=self.spectra
        )
        frames = frames.reshape(len(zs), n, *frames.shape[1:])
        frame = (-2, -1)
        cols = [central_difference(frames[1], frames[2], hz, axes=frame)]
        cols += [
            central_difference(frames[3 + 2 * k], frames[4 + 2 * k], hs, axes=frame)
            for k in range(len(moved))
        ]
        if self.turned:
            plus, minus = (
                self.scope.intensity(posed, depths, spectra=spec) for posed, spec in self.turned
            )
            cols.append(central_difference(plus, minus, self.steps.rotation_deg, axes=frame))
        return frames[0].astype(np.float64), np.stack(cols, axis=1)


def _robot_centre(scope: Microscope, sample: Sample) -> tuple[float, float]:
    """(row, col) pixel of the robot's body origin in the frame: where the ROI is centred."""
    grid = scope.grid_for(sample.robot)
    origin = grid // 2 - (grid - scope.size) // 2
    off = np.asarray(sample.pose.offset_um, np.float64) / scope.optics.pixel_um
    return float(origin + off[0]), float(origin + off[1])


def _input_fisher(
    jac: np.ndarray,
    mean: np.ndarray,
    noise: PixelNoise,
    centre: tuple[float, float],
    roi_size: int,
    image_size: int,
) -> np.ndarray:
    """Fisher matrix (P, P) of the ROI around ``centre`` resized to ``image_size``.

    A clipped pixel enters through the slope and variance of its clipped
    value (`PixelNoise.clipped_response`); ROI padding carries no information.
    """
    slope, var = noise.clipped_response(mean)
    roi_var = crop_roi(var, centre, roi_size, fill=0.0)[0]
    roi_jac = np.stack([crop_roi(j * slope, centre, roi_size, fill=0.0)[0] for j in jac])
    return binned_fisher(roi_jac, roi_var, image_size)


def _gain_field(illumination: IlluminationField | None, size: int) -> np.ndarray:
    """The illumination gain (size, size): flat (ones) unless given."""
    gain = np.ones((size, size)) if illumination is None else np.asarray(illumination.gain, float)
    if gain.shape != (size, size):
        raise ConfigError(f"illumination field is {gain.shape}, the frame ({size}, {size})")
    return gain


def _check_sides(size: int, roi_size: int, image_size: int | None, crop: bool, chunk: int) -> None:
    """Refuse sides below 1 and a network input over twice the side it is resized from."""
    if chunk < 1 or roi_size < 1 or (image_size is not None and image_size < 1):
        raise ConfigError(
            f"chunk, roi_size and image_size must be >= 1, got {chunk}, {roi_size}, {image_size}"
        )
    source_side = roi_size if crop else size
    if image_size is not None and image_size > 2 * source_side:
        raise ConfigError(
            f"image_size {image_size} is more than twice the {source_side} px it is resized "
            "from: the bound would only interpolate, at a cost that grows with its square"
        )


def depth_crlb(
    robot: str | Robot,
    depths_um: Sequence[float] | np.ndarray,
    *,
    photons_per_pixel: float | None = None,
    image_size: int | None = 224,
    roi_size: int = ROI_SIZE,
    crop: bool = True,
    size: int = 256,
    preset: str = "fast",
    optics: Optics | None = None,
    camera: Camera | None = None,
    pose: Pose | None = None,
    illumination: IlluminationField | None = None,
    nuisance: Sequence[str] = NUISANCE,
    steps: DerivativeSteps | None = None,
    chunk: int = 8,
    device: str = "cpu",
    progress: bool = False,
) -> DepthBound:
    """Cramer-Rao lower bound on the depth of a simulated robot, at each depth.

    The frame's pixel means come from the simulator: ``mu = B G I(theta)``
    DN, with I the noise-free intensity (`Microscope.intensity`, 1.0 =
    background), B the camera's ``background_dn`` times the lamp gain and G
    the illumination field (flat unless given), as in `Camera.expose`. Each
    pixel's noise is shot noise at ``photons_per_pixel / background_dn``
    photons per DN, the camera's read noise and the rounding to gray levels,
    and the camera clips to 0..255 (`PixelNoise`). The Fisher matrix is
    ``I_ij = sum_p (d mu_p / d theta_i)(d mu_p / d theta_j) / var_p`` over
    theta = (z, nuisance...), derivatives by central differences of rendered
    frames (`DerivativeSteps`).

    Parameters
    ----------
    robot : str or Robot
        A registered name (`list_robots`) or a built robot.
    depths_um : (Z,) sequence of float
        Depths at which to bound, um.
    photons_per_pixel : float, optional
        Photo-electrons per pixel at the background level (default: the
        camera's ``gain_e_per_dn * background_dn``, 790 for `Camera()`).
    image_size : int or None
        Side of the network's input: the bound is also computed after the
        ``roi_size`` ROI centred on the robot and the area resize to this side
        (`microdepth.physics.preprocess.crop_roi`, `microdepth.physics.preprocess.resize`;
        the Wiener filter is left out). None: full resolution only.
    roi_size : int
        Side of the ROI, pixels (256 in the OTMR protocol).
    crop : bool
        False: the network's input is the whole frame area-resized to
        ``image_size`` (a model trained without preprocessing), and
        ``roi_size`` is ignored.
    size : int
        Side of the simulated frame, pixels.
    preset, optics, camera, pose : optional
        As for `render_scan`: `Optics.preset(preset)`, `Camera()`, `Pose()` by default.
    illumination : IlluminationField, optional
        The camera's fixed pattern (``size`` x ``size``); default flat (gain 1).
    nuisance : sequence of str
        Parameters estimated beside z, from `NUISANCE` (default all four).
    steps : DerivativeSteps, optional
    chunk : int
        Depths rendered per batch (memory: about 7 * chunk frames of the padded grid).
    device : str
        Torch device of the optics.
    progress : bool
        Show a progress bar.

    Returns
    -------
    DepthBound
        Bounds in um per depth, known and unknown nuisance parameters, at full
        resolution and at the network's input.

    Notes
    -----
    The camera's noise correlation (``correlation_px``, a blur after
    detection) is not modelled: the bound is that of the detector's
    independent pixels, which a blur applied afterwards cannot lower (so it
    stays a lower bound for the camera with the blur). The
    ROI stays where the robot's origin is (the crop is not a function of the
    parameters).
    """
    depths = _check_depths(depths_um)
    names = _check_nuisance(nuisance)
    steps = DerivativeSteps() if steps is None else steps
    cam = Camera() if camera is None else camera
    noise = PixelNoise.from_camera(cam, photons_per_pixel)
    cam = cam.with_(gain_e_per_dn=noise.photons_per_dn)
    scope = Microscope(
        Optics.preset(preset) if optics is None else optics, cam, size=size, device=device
    )
    sample = Sample(_as_robot(robot), Pose() if pose is None else pose)
    gain = _gain_field(illumination, size)
    _check_sides(size, roi_size, image_size, crop, chunk)
    render = _PoseJacobian(scope, sample, steps, names)
    centre = _robot_centre(scope, sample) if crop else (size / 2.0, size / 2.0)
    roi_size = roi_size if crop else size
    p = 1 + len(names)
    fisher = np.zeros((depths.size, p, p))
    fisher_in = np.full((depths.size, p, p), np.nan)
    starts = range(0, depths.size, chunk)
    for k0 in tqdm(starts, desc="depth bound", unit="batch", disable=not progress):
        inten, d_inten = render(depths[k0 : k0 + chunk])
        scale = gain * cam.background_dn
        for k, (i_k, d_k) in enumerate(zip(inten, d_inten, strict=True)):
            mean = i_k * scale
            jac = d_k * scale
            if "gain" in names:  # d mu / d gain = mu
                jac = np.concatenate([jac, mean[None]])
            # a pixel saturated far beyond its noise has an infinite effective variance
            with np.errstate(over="ignore"):
                variance = noise.effective_variance(mean)
            fisher[k0 + k] = fisher_matrix(jac, variance)
            if image_size is not None:
                fisher_in[k0 + k] = _input_fisher(jac, mean, noise, centre, roi_size, image_size)
    known, full = crlb(fisher)
    known_in, full_in = (
        crlb(fisher_in) if image_size is not None else (np.full(depths.size, np.nan),) * 2
    )
    settings = BoundSettings(
        robot=sample.robot.name,
        size=size,
        roi_size=roi_size,
        image_size=image_size,
        photons_per_pixel=noise.photons_per_dn * cam.background_dn,
        nuisance=names,
        illumination="flat" if illumination is None else "given",
        optics=scope.optics,
        camera=cam,
        pose=sample.pose,
        steps=steps,
        crop=crop,
    )
    return DepthBound(depths, known, full, known_in, full_in, fisher, fisher_in, settings)


def write_bound(
    bound: DepthBound, out_dir: str | os.PathLike[str], *, stem: str = "limit"
) -> list[Path]:
    """Write ``<stem>.csv`` (`DepthBound.to_rows`) and ``<stem>.json`` (settings and rows)
    into ``out_dir``; returns their paths. The figure is `microdepth.report.plot_bound`."""
    out = Path(out_dir)
    csv_path = write_csv(out / f"{stem}.csv", bound.COLUMNS, bound.to_rows())
    json_path = atomic_write_text(out / f"{stem}.json", json.dumps(bound.to_dict(), indent=1))
    return [csv_path, json_path]
