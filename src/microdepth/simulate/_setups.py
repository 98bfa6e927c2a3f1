"""The simulated setup of a dataset: what its depth bound is computed for.

A dataset written by `simulate_dataset` records its robot, optics, camera and
every scan's pose in ``simulation.json``; `recorded_setup` reads it back as
one `SimulatedSetup`, each drawn parameter at its median over the scans used.
Frames the simulator did not make (real recordings) get the registered robot
whose simulated frames look most like them (`nearest_setup`, by `FrameShape`:
the size, elongation and contrast of the robot's deviation from the
background). `dataset_setup` picks between the two for a dataset's frames,
and `setup_bound` computes `depth_crlb` for a setup.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from microdepth._errors import InputError
from microdepth.io import DatasetIndex, to_gray
from microdepth.physics.grids import localise
from microdepth.physics.preprocess import ROI_SIZE, background_plane
from microdepth.simulate._camera import Camera
from microdepth.simulate._crlb import DepthBound, depth_crlb
from microdepth.simulate._dataset import DatasetSummary
from microdepth.simulate._optics import Optics
from microdepth.simulate._random import RANDOM_ROBOT
from microdepth.simulate._render import MIN_SIZE, render_scan
from microdepth.simulate._sample import Pose, Robot, create_robot, list_robots

__all__ = [
    "MAX_SETUP_SIZE",
    "SIMULATION_RECORD",
    "FrameShape",
    "RobotMatch",
    "SimulatedSetup",
    "dataset_setup",
    "frame_shape",
    "nearest_setup",
    "recorded_setup",
    "setup_bound",
]

#: The record `simulate_dataset` writes last into its folder.
SIMULATION_RECORD = "simulation.json"
#: Largest frame side a setup for real frames is simulated at, px: the robots
#: and their halos fit in 256 px at the simulator's pixel size, and pixels
#: farther out carry almost no information on z.
MAX_SETUP_SIZE = 256
#: Frames of a recording that `dataset_setup` compares with the simulated robots.
SHAPE_FRAMES = 6
#: The robot `nearest_setup` falls back on when no frame shows one (`simulate_dataset`'s).
DEFAULT_ROBOT = "spring"


@dataclass(frozen=True)
class FrameShape:
    """What a frame shows of its robot, the quantities `nearest_setup` compares.

    Attributes
    ----------
    radius_px : float
        RMS radius of the robot's deviation from the background (weighted
        second moments), frame px.
    elongation : float
        Minor over major axis of those moments, 0..1 (1: round or cross-shaped).
    contrast : float
        RMS of ``|I / background - 1|`` over the robot's pixels.
    """

    radius_px: float
    elongation: float
    contrast: float

    def distance(self, other: FrameShape) -> float:
        """Sum of the absolute log ratios of the three quantities (0: the same shape)."""
        return sum(
            abs(math.log(getattr(self, f.name) / getattr(other, f.name)))
            for f in dataclasses.fields(self)
        )

    @staticmethod
    def median(shapes: Sequence[FrameShape]) -> FrameShape:
        """Quantity by quantity, the median of ``shapes`` (not empty)."""
        names = [f.name for f in dataclasses.fields(FrameShape)]
        return FrameShape(*(float(np.median([getattr(s, n) for s in shapes])) for n in names))


def frame_shape(frame: np.ndarray, *, blur_px: float = 1.5) -> FrameShape | None:
    """The `FrameShape` of one frame; None when no robot stands out of the background.

    Whether a robot is there at all is `microdepth.physics.grids.localise`'s call
    (the rule of the adaptive grid). The frame is smoothed (Gaussian,
    ``blur_px``), divided by its background plane
    (`microdepth.physics.preprocess.background_plane`, fitted to the border), and the
    robot's pixels are those whose deviation ``|I / background - 1|``
    exceeds its median by 3 robust standard deviations (1.4826 MAD); they
    weigh by that excess in the moments.

    Parameters
    ----------
    frame : (H, W) ndarray
        Any dtype `microdepth.io.to_gray` reads.
    """
    raw = to_gray(frame)
    if not localise(raw).found:
        return None
    gray = cv2.GaussianBlur(raw, (0, 0), blur_px)
    background = np.maximum(background_plane(gray), 1e-6)
    deviation = np.abs(gray / background - 1.0)
    centre = float(np.median(deviation))
    noise = 1.4826 * float(np.median(np.abs(deviation - centre)))
    weight = np.maximum(deviation - centre - 3.0 * noise, 0.0)
    total = float(weight.sum())
    if not total > 0:
        return None
    rows, cols = np.indices(weight.shape, dtype=np.float64)
    r0, c0 = float((weight * rows).sum()) / total, float((weight * cols).sum()) / total
    dr, dc = rows - r0, cols - c0
    cov = np.array(
        [[(weight * dr * dr).sum(), (weight * dr * dc).sum()],
         [(weight * dr * dc).sum(), (weight * dc * dc).sum()]]
    ) / total  # fmt: skip
    small, large = np.linalg.eigvalsh(cov)
    if not large > 0:
        return None
    robot = weight > 0
    contrast = float(np.sqrt(np.mean(deviation[robot] ** 2)))
    return FrameShape(math.sqrt(small + large), math.sqrt(max(small, 1e-12) / large), contrast)


@dataclass(frozen=True)
class RobotMatch:
    """How close one simulated robot's frames come to a dataset's (`FrameShape.distance`)."""

    robot: str
    shape: FrameShape
    distance: float


@dataclass(frozen=True)
class SimulatedSetup:
    """The simulated robot, pose, optics and camera a dataset's depth bound is computed for.

    Attributes
    ----------
    robot : Robot
    scale : float
        The robot's size factor (`create_robot`).
    pose : Pose
    optics : Optics
    camera : Camera
        Its ``gain_e_per_dn`` (photons per gray level) and ``background_dn``
        set the photons (`depth_crlb`).
    size : int
        Frame side, px.
    origin : {"simulation", "nearest"}
        Read from the dataset's ``simulation.json``, or the nearest simulated
        robot to frames the simulator did not make.
    label : str
        One sentence saying what the bound was computed for, for every output.
    n_scans : int
        Scans of ``simulation.json`` the medians are over (0 for "nearest").
    data_shape : FrameShape or None
        The dataset's median frame shape ("nearest" only).
    matches : tuple of RobotMatch
        Every candidate robot, nearest first ("nearest" only).
    """

    robot: Robot
    scale: float
    pose: Pose
    optics: Optics
    camera: Camera
    size: int
    origin: str
    label: str
    n_scans: int = 0
    data_shape: FrameShape | None = None
    matches: tuple[RobotMatch, ...] = ()

    @property
    def photons_per_pixel(self) -> float:
        """Photo-electrons of a pixel at the background level."""
        return self.camera.gain_e_per_dn * self.camera.background_dn

    def to_dict(self) -> dict[str, object]:
        """Plain types only (JSON)."""
        out = {
            "robot": self.robot.name,
            "scale": self.scale,
            "n_particle": self.robot.n_particle,
            "origin": self.origin,
            "label": self.label,
            "n_scans": self.n_scans,
            "size": self.size,
            "photons_per_pixel": self.photons_per_pixel,
            "pose": dataclasses.asdict(self.pose),
            "optics": dataclasses.asdict(self.optics),
            "camera": dataclasses.asdict(self.camera),
            "data_shape": None if self.data_shape is None else dataclasses.asdict(self.data_shape),
            "matches": [dataclasses.asdict(m) for m in self.matches],
        }
        plain: dict[str, object] = json.loads(json.dumps(out))
        return plain


def _median_value(values: Sequence[object]) -> object:
    """The median of one recorded field over the scans, in the field's own type."""
    first = values[0]
    if all(v == first for v in values):
        return tuple(first) if isinstance(first, list) else first
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        mid = float(np.median(np.asarray(values, np.float64)))
        return round(mid) if all(isinstance(v, int) for v in values) else mid
    if all(isinstance(v, list) and len(v) == len(first) for v in values):  # type: ignore[arg-type]
        return tuple(float(x) for x in np.median(np.asarray(values, np.float64), axis=0))
    return tuple(first) if isinstance(first, list) else first


def _median_of(records: Sequence[Mapping[str, object]], cls: type) -> dict[str, object]:
    """Each field of dataclass ``cls`` found in ``records``, at its median."""
    names = [f.name for f in dataclasses.fields(cls) if f.name in records[0]]
    return {name: _median_value([r[name] for r in records]) for name in names}


def _read_record(path: Path) -> dict[str, object]:
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read the simulation record ({exc})") from None
    if not isinstance(meta, dict) or meta.get("generator") != "microdepth.simulate":
        raise InputError(f"{path}: not a record of microdepth.simulate (no generator field)")
    scans = meta.get("scans")
    if not isinstance(scans, list) or not scans or "robot" not in meta:
        raise InputError(f"{path}: the simulation record lists no scans or no robot")
    return meta


def recorded_setup(
    source: str | os.PathLike[str] | DatasetSummary,
    *,
    scans: Sequence[int] | np.ndarray | None = None,
    photons_per_dn: float | None = None,
) -> SimulatedSetup:
    """The setup a simulated dataset was rendered with, each drawn parameter at its median.

    Parameters
    ----------
    source : path or DatasetSummary
        The dataset's folder, its ``simulation.json``, or what
        `simulate_dataset` returned.
    scans : sequence of int, optional
        Scan ids whose parameters count (the scans of the frames evaluated);
        default every scan.
    photons_per_dn : float, optional
        Photo-electrons per gray level in place of the recorded cameras'.

    Returns
    -------
    SimulatedSetup
        The robot at the median scale and resist index of the scans, the
        median pose (rotation, tilt, its azimuth and each offset separately),
        optics and camera (each number its median; fields equal in every scan
        as recorded). A dataset simulated without randomisation gives its
        nominal setup.

    Raises
    ------
    InputError
        A record that cannot be read, or none of ``scans`` in it.
    """
    path = Path(source.metadata if isinstance(source, DatasetSummary) else source)
    path = path / SIMULATION_RECORD if path.is_dir() else path
    meta = _read_record(path)
    records = [r for r in meta["scans"] if isinstance(r, dict)]  # type: ignore[attr-defined]
    total = len(records)
    if scans is not None:
        wanted = {int(s) for s in np.asarray(scans).ravel()}
        records = [r for r in records if int(r.get("scan_id", -1)) in wanted]
        if not records:
            raise InputError(f"{path}: none of the scans {sorted(wanted)[:8]} are recorded here")
    try:
        robots = [r["robot"] for r in records]
        scale = float(np.median([float(r["scale"]) for r in robots]))
        n_particle = float(np.median([float(r["n_particle"]) for r in robots]))
        if meta["robot"] == RANDOM_ROBOT:
            raise InputError(f"{path}: holds a new procedural robot per scan, not one setup")
        robot = create_robot(str(meta["robot"]), scale=scale, n_particle=n_particle)
        pose = Pose(**_median_of([r["pose"] for r in records], Pose))  # type: ignore[arg-type]
        optics = Optics(**_median_of([r["optics"] for r in records], Optics))  # type: ignore[arg-type]
        camera = Camera(**_median_of([r["camera"] for r in records], Camera))  # type: ignore[arg-type]
        size = int(meta["size"])  # type: ignore[call-overload]
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: a scan record lacks or garbles {exc}") from None
    if photons_per_dn is not None:
        camera = camera.with_(gain_e_per_dn=float(photons_per_dn))
    photons = "given" if photons_per_dn is not None else "median"
    label = (
        f"bound computed for this dataset's simulated setup ({path.name}): the {robot.name} "
        f"at the median scale ({scale:.3g}), pose, optics and camera of {len(records)} of its "
        f"{total} scan(s), {camera.gain_e_per_dn:.3g} photons per gray level ({photons}) at "
        f"{camera.background_dn:.3g} DN background, flat illumination"
    )
    return SimulatedSetup(
        robot, scale, pose, optics, camera, size, "simulation", label, n_scans=len(records)
    )


def nearest_setup(
    frames: Sequence[np.ndarray],
    depths_um: Sequence[float] | np.ndarray,
    *,
    photons_per_dn: float | None = None,
    robots: Sequence[str] | None = None,
    preset: str = "fast",
    seed: int = 0,
    device: str = "cpu",
) -> SimulatedSetup:
    """The simulated robot whose frames at the same depths look most like ``frames``.

    The rule: each registered robot (``robots``) is rendered at ``depths_um``
    in its default pose with the ``preset`` optics and a camera at the
    frames' background level; the robot whose median `FrameShape` (size,
    elongation, contrast) is nearest the frames' median (`FrameShape.distance`)
    is chosen. The frames' pixels are taken to be the simulator's (0.055 um,
    the OTMR setup's 100x objective) and depth 0 to be focus, as in the
    simulator.

    Parameters
    ----------
    frames : sequence of (H, W) ndarray
        A few frames of the dataset, spread over its depths.
    depths_um : (len(frames),) float
        Their depth labels, um.
    photons_per_dn : float, optional
        Photo-electrons per gray level of the camera (default `Camera`'s, 10).
    robots : sequence of str, optional
        Candidates (default `list_robots`).

    Returns
    -------
    SimulatedSetup
        ``origin`` "nearest"; frames no larger than `MAX_SETUP_SIZE` px.
        When no frame shows a robot standing out of its background,
        `DEFAULT_ROBOT`, said so in the label.
    """
    if len(frames) == 0 or len(frames) != len(depths_um):
        raise InputError("nearest_setup needs frames and one depth label per frame")
    grays = [to_gray(f) for f in frames]
    side = int(np.clip(min(min(g.shape) for g in grays), MIN_SIZE, MAX_SETUP_SIZE))
    background = float(np.clip(255.0 * np.median([np.median(g) for g in grays]), 1.0, 254.0))
    gain = Camera().gain_e_per_dn if photons_per_dn is None else float(photons_per_dn)
    camera = Camera(background_dn=background, gain_e_per_dn=gain)
    optics = Optics.preset(preset)
    names = list(list_robots() if robots is None else robots)
    shapes = [s for s in (frame_shape(g) for g in grays) if s is not None]
    photons = f"{gain:.3g} photons per gray level at the data's {background:.3g} DN background"
    if not shapes:
        default = DEFAULT_ROBOT if DEFAULT_ROBOT in names else names[0]
        label = (
            f"bound computed for the simulated {default} (the default robot): no robot stood "
            f"out of the background in the {len(grays)} frames compared, so none could be "
            f"matched; default pose, {preset} optics, {photons}"
        )
        return SimulatedSetup(
            create_robot(default), 1.0, Pose(), optics, camera, side, "nearest", label
        )
    data = FrameShape.median(shapes)
    depths = np.asarray(depths_um, np.float64)
    matches = []
    for name in names:
        images = render_scan(
            name, depths, seed=seed, size=side, optics=optics, camera=camera, device=device
        ).images
        rendered = [s for s in (frame_shape(im) for im in images) if s is not None]
        shape = FrameShape.median(rendered) if rendered else FrameShape(1.0, 1.0, 1e-6)
        matches.append(RobotMatch(name, shape, data.distance(shape)))
    matches.sort(key=lambda m: m.distance)
    best = matches[0]
    label = (
        f"bound computed for the simulated {best.robot}, nearest to this data by robot size, "
        f"elongation and contrast over {len(shapes)} frames (RMS radius {data.radius_px:.3g} "
        f"px vs {best.shape.radius_px:.3g}, elongation {data.elongation:.2f} vs "
        f"{best.shape.elongation:.2f}, contrast {data.contrast:.2f} vs "
        f"{best.shape.contrast:.2f}; the data's pixels taken as the simulator's "
        f"{optics.pixel_um:g} um and depth 0 as focus); default pose, {preset} optics, {photons}"
    )
    return SimulatedSetup(
        create_robot(best.robot), 1.0, Pose(), optics, camera, side, "nearest", label,
        data_shape=data, matches=tuple(matches),
    )  # fmt: skip


def _procedural(record: Path) -> bool:
    """Whether a ``simulation.json`` holds procedural robots (a new shape per scan)."""
    return bool(_read_record(record).get("robot") == RANDOM_ROBOT)


def dataset_setup(
    index: DatasetIndex,
    picks: Sequence[int] | np.ndarray,
    *,
    photons_per_dn: float | None = None,
    device: str = "cpu",
) -> SimulatedSetup:
    """The simulated setup for frames ``picks`` of a dataset.

    A dataset folder holding ``simulation.json`` gets `recorded_setup` over
    the scans of ``picks``; any other dataset (real recordings, a CSV
    manifest, a TIFF stack) `nearest_setup` on `SHAPE_FRAMES` of ``picks``
    spread evenly over their depths.

    Parameters
    ----------
    index : DatasetIndex
    picks : (N,) int
        The frames evaluated.
    photons_per_dn : float, optional
        Photo-electrons per gray level (default: the recorded cameras', or
        `Camera`'s 10 for real frames).
    """
    chosen = np.asarray(picks, np.int64).ravel()
    if chosen.size == 0:
        raise InputError(f"{index.source}: no frames to compute a depth bound for")
    record = index.source / SIMULATION_RECORD
    if index.source.is_dir() and record.is_file() and not _procedural(record):
        return recorded_setup(record, scans=index.scan[chosen], photons_per_dn=photons_per_dn)
    order = chosen[np.argsort(index.depth_um[chosen], kind="stable")]
    spread = order[np.unique(np.linspace(0, order.size - 1, SHAPE_FRAMES).round().astype(int))]
    frames = [index.load(int(i)) for i in spread]
    return nearest_setup(
        frames, index.depth_um[spread], photons_per_dn=photons_per_dn, device=device
    )


def setup_bound(
    setup: SimulatedSetup,
    depths_um: Sequence[float] | np.ndarray,
    *,
    image_size: int | None,
    roi_size: int = ROI_SIZE,
    crop: bool = True,
    device: str = "cpu",
    progress: bool = False,
) -> DepthBound:
    """`depth_crlb` of ``setup`` at ``depths_um``, at full resolution and at the network input.

    ``image_size``, ``roi_size`` and ``crop`` describe the network's input
    (`depth_crlb`); the illumination is flat and all four nuisance parameters
    are unknown in the full bound.
    """
    return depth_crlb(
        setup.robot,
        depths_um,
        image_size=image_size,
        roi_size=roi_size,
        crop=crop,
        size=setup.size,
        optics=setup.optics,
        camera=setup.camera,
        pose=setup.pose,
        device=device,
        progress=progress,
    )
