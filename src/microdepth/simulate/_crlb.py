"""The physical limit of depth precision: Cramer-Rao bounds on z from the simulator.

`depth_crlb` renders the noise-free frames of a robot in a pose
(`Microscope.intensity`), maps them to the camera's gray levels the way
`Camera.expose` does, and turns their derivatives into Fisher matrices of z
and the nuisance parameters (lateral shift, in-plane rotation, lamp
brightness), at full resolution and at the network's input (the ROI around
the robot, area-resized to the input side as `microdepth.physics.preprocess` does).
`bound_per_bin` summarises a bound over depth bins, to print beside the RMSE
of an estimator (`depths_in_bins` gives depths dense in every bin,
`bin_depths` the rule that puts a depth in a bin); `write_bound` writes the
CSV, JSON and PNG of `microdepth limit`.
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
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter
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
    "BinnedBound",
    "BoundSettings",
    "DepthBound",
    "DerivativeSteps",
    "bin_depths",
    "bound_per_bin",
    "depth_crlb",
    "depths_in_bins",
    "plot_bound",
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
    gain = np.ones((size, size)) if illumination is None else np.asarray(illumination.gain, float)
    if gain.shape != (size, size):
        raise ConfigError(f"illumination field is {gain.shape}, the frame ({size}, {size})")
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


@dataclass(frozen=True)
class BinnedBound:
    """A `DepthBound` summarised over depth bins (see `bound_per_bin`).

    Attributes
    ----------
    edges_um : (B + 1,) float64 ndarray
    centres_um : (B,) float64 ndarray
    counts : (B,) int64 ndarray
        Depths of the bound in each bin.
    known_um, full_um, input_known_um, input_full_um : (B,) float64 ndarray
        RMS over the bin of the corresponding bound of `DepthBound`, um.
    """

    edges_um: np.ndarray
    centres_um: np.ndarray
    counts: np.ndarray
    known_um: np.ndarray
    full_um: np.ndarray
    input_known_um: np.ndarray
    input_full_um: np.ndarray


def _check_edges(edges_um: Sequence[float] | np.ndarray) -> np.ndarray:
    edges = np.asarray(edges_um, np.float64)
    if edges.ndim != 1 or edges.size < 2 or not np.all(np.diff(edges) > 0):
        raise ConfigError(f"edges_um must be increasing, with 2 or more edges, got {edges}")
    return edges


def bin_depths(
    depths_um: Sequence[float] | np.ndarray, edges_um: Sequence[float] | np.ndarray
) -> np.ndarray:
    """The bin of each depth: bins ``[edges[i], edges[i + 1])``, the last one closed.

    Parameters
    ----------
    depths_um : (N,) float
    edges_um : (B + 1,) increasing float

    Returns
    -------
    (N,) int64 ndarray
        0 .. B - 1, or -1 for a depth outside ``[edges[0], edges[-1]]``.
    """
    edges = _check_edges(edges_um)
    depths = np.asarray(depths_um, np.float64).ravel()
    index = np.searchsorted(edges, depths, side="right") - 1
    index[depths == edges[-1]] = edges.size - 2
    index[(index < 0) | (index > edges.size - 2)] = -1
    return index.astype(np.int64)


def depths_in_bins(edges_um: Sequence[float] | np.ndarray, per_bin: int) -> np.ndarray:
    """``per_bin`` depths inside each bin, evenly spaced: where to compute a bound for it.

    Bin ``[a, b)`` gets the centres of its ``per_bin`` equal parts,
    ``a + (k + 1/2) (b - a) / per_bin``, so `bound_per_bin` averages over the
    bin evenly and no depth sits on an edge.

    Returns
    -------
    (B * per_bin,) float64 ndarray, increasing, um.
    """
    edges = _check_edges(edges_um)
    if per_bin < 1:
        raise ConfigError(f"per_bin must be >= 1, got {per_bin}")
    parts = (np.arange(per_bin) + 0.5) / per_bin
    return (edges[:-1, None] + np.diff(edges)[:, None] * parts[None, :]).ravel()


def bound_per_bin(bound: DepthBound, edges_um: Sequence[float] | np.ndarray) -> BinnedBound:
    """The bound over depth bins: the RMS of the bound at its depths inside each bin.

    An unbiased estimator reaching the bound at every depth, on frames spread
    evenly over a bin's depths, has this RMSE in the bin: the number to print
    beside an estimator's RMSE per bin. Bins are ``[edges[i], edges[i + 1])``,
    the last one closed. Compute the bound on depths dense in every bin (a
    few per bin at least); a bin holding none of them gets NaN, one holding a
    depth where the bound diverges gets inf.

    Parameters
    ----------
    bound : DepthBound
    edges_um : (B + 1,) increasing float
        Bin edges, um.

    Returns
    -------
    BinnedBound
    """
    edges = _check_edges(edges_um)
    index = bin_depths(bound.depths_um, edges)
    n_bins = edges.size - 1
    counts = np.array([np.sum(index == b) for b in range(n_bins)], np.int64)

    def rms(values: np.ndarray) -> np.ndarray:
        out = np.full(n_bins, np.nan)
        for b in range(n_bins):
            if counts[b]:
                out[b] = math.sqrt(float(np.mean(values[index == b] ** 2)))
        return out

    return BinnedBound(
        edges,
        0.5 * (edges[:-1] + edges[1:]),
        counts,
        rms(bound.crlb_known_um),
        rms(bound.crlb_full_um),
        rms(bound.input_known_um),
        rms(bound.input_full_um),
    )


def plot_bound(bound: DepthBound, path: str | os.PathLike[str]) -> Path:
    """PNG of the bound against depth: pose known and unknown, both resolutions.

    Top: the bounds in nm on a log axis. Bottom: each bound over the
    full-resolution, pose-known one, which shows what the nuisance parameters
    and the network's input cost.
    """
    s = bound.settings
    fig = Figure(figsize=(6.4, 5.6), dpi=120)
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1.0))
    reference = bound.crlb_known_um
    curves = [
        (bound.crlb_known_um, f"{s.size} px, pose known", "C0", "-"),
        (bound.crlb_full_um, f"{s.size} px, pose unknown", "C0", "--"),
        (bound.input_known_um, f"input {s.image_size} px, pose known", "C1", "-"),
        (bound.input_full_um, f"input {s.image_size} px, pose unknown", "C1", "--"),
    ]
    for values, label, colour, style in curves:
        finite = np.isfinite(values)
        if not np.any(finite):
            continue
        nm = np.where(finite, values * 1e3, np.nan)
        top.plot(bound.depths_um, nm, style, color=colour, marker=".", label=label)
        with np.errstate(invalid="ignore", divide="ignore"):
            bottom.plot(bound.depths_um, values / reference, style, color=colour, marker=".")
    top.set_yscale("log")
    top.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    top.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    top.set_ylabel("Cramer-Rao bound on z (nm)")
    top.set_title(f"{s.robot}, {s.photons_per_pixel:.0f} photons per background pixel")
    top.legend(fontsize=8)
    bottom.set_ylabel(f"over {s.size} px known")
    bottom.set_xlabel("depth z (um)")
    for ax in (top, bottom):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    return out


def write_bound(
    bound: DepthBound, out_dir: str | os.PathLike[str], *, stem: str = "limit"
) -> list[Path]:
    """Write ``<stem>.csv`` (`DepthBound.to_rows`), ``<stem>.json`` (settings and rows)
    and ``<stem>.png`` (`plot_bound`) into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    csv_path = write_csv(out / f"{stem}.csv", bound.COLUMNS, bound.to_rows())
    json_path = atomic_write_text(out / f"{stem}.json", json.dumps(bound.to_dict(), indent=1))
    return [csv_path, json_path, plot_bound(bound, out / f"{stem}.png")]
