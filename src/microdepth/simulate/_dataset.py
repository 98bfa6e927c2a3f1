"""Synthetic datasets: z-scans of randomised poses, written in the OTMR layout.

A dataset is a set of scans. Each scan is one pose of one robot (in-plane
rotation, small tilt, lateral offset, size, resist and water index, optics
and camera drawn from `RANGES`) recorded at many depths, either drawn
uniformly in ``z_range`` (then sorted, as a sweep) or stepped like a piezo
scan with ``z_step``; the robot drifts slowly sideways from frame to frame and
every frame has its own lamp flicker and noise.

On disk (``out_dir``)::

    s0000_f0000.png ...   frames; sorted order is scan order, then frame order
    labels.txt            "<frame_name> <scan_id> <depth_um>" per frame
    simulation.json       every parameter, global and per scan; written last

An interrupted run leaves a ``.simulation-incomplete`` marker and no
``simulation.json``, so it is never mistaken for a complete dataset.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from microdepth import __version__
from microdepth._errors import ConfigError, InputError
from microdepth.io import atomic_write_text
from microdepth.simulate._camera import Camera
from microdepth.simulate._optics import PRESETS, Optics
from microdepth.simulate._random import RANDOM_ROBOT, WIDE_RANGES, random_robot
from microdepth.simulate._render import MIN_SIZE, Microscope, Sample
from microdepth.simulate._sample import Pose, Robot, create_robot, list_robots

__all__ = ["RANGES", "RANGE_SETS", "DatasetSummary", "draw_scan", "scan_depths", "simulate_dataset"]

#: Ranges each scan's parameters are drawn from (uniform unless noted).
RANGES: dict[str, tuple[float, float]] = {
    "rotation_deg": (0.0, 360.0),
    "tilt_deg": (0.0, 8.0),
    "tilt_azimuth_deg": (0.0, 360.0),
    "offset_um": (-0.8, 0.8),  # per axis
    "scale": (0.9, 1.1),  # robot size factor
    "n_particle": (1.49, 1.55),
    "n_medium": (1.330, 1.338),
    "na": (1.15, 1.33),
    "condenser_na": (0.12, 0.45),
    "wavelength_centroid_um": (0.52, 0.62),  # every wavelength of the preset is scaled
    "pixel_um": (0.050, 0.062),
    "defocus_scale": (0.80, 0.95),
    "spherical_waves": (-0.1, 0.1),
    "background_dn": (65.0, 95.0),
    "gain_e_per_dn": (3.0, 25.0),  # log-uniform; noise at background 0.7-2.4 DN
    "gradient": (0.04, 0.14),
    "drift_um_per_frame": (0.0, 0.012),  # speed, random direction
    "flicker_std": (0.0, 0.008),
}

#: The named range sets of ``simulate_dataset(ranges=...)``: the lab set-ups, and
#: domain randomisation (`microdepth.simulate._random.WIDE_RANGES`).
RANGE_SETS: dict[str, dict[str, tuple[float, float]]] = {"lab": RANGES, "wide": WIDE_RANGES}
#: Share of the scans of ``robot="random"`` that show one of the named robots.
NAMED_SHARE = 0.25

_FRAME_RE = re.compile(r"^s\d{4,}_f\d{4,}\.(png|tmp)$")
_OWN_FILES = {"labels.txt", "simulation.json", ".simulation-incomplete", "labels.txt.tmp",
              "simulation.json.tmp"}  # fmt: skip
_MARKER = ".simulation-incomplete"


@dataclass(frozen=True)
class DatasetSummary:
    """What `simulate_dataset` wrote."""

    out_dir: Path
    n_frames: int
    n_scans: int
    labels: Path
    metadata: Path


@dataclass(frozen=True)
class ScanSpec:
    """Everything needed to render one scan."""

    sample: Sample
    optics: Optics
    camera: Camera
    scale: float
    drift_um_per_frame: tuple[float, float]
    flicker_std: float
    jpeg_quality: int | None = None


def _u(rng: np.random.Generator, key: str, ranges: dict[str, tuple[float, float]]) -> float:
    lo, hi = ranges[key]
    return float(rng.uniform(lo, hi))


def _robot(rng: np.random.Generator, name: str, scale: float, n_particle: float) -> Robot:
    """The named robot; for `RANDOM_ROBOT` a new procedural one (one scan in four: a named one)."""
    if name == RANDOM_ROBOT:
        if rng.uniform() >= NAMED_SHARE:
            return random_robot(rng, scale=scale, n_particle=n_particle)
        name = str(rng.choice(list_robots()))
    return create_robot(name, scale=scale, n_particle=n_particle)


def draw_scan(
    rng: np.random.Generator,
    robot: str,
    preset: str,
    *,
    randomize: bool = True,
    ranges: dict[str, tuple[float, float]] = RANGES,
) -> ScanSpec:
    """Draw the pose, sample, optics and camera of one scan from ``ranges``.

    With ``randomize=False`` the nominal values are used (pose at rest,
    preset optics, default camera, no drift or flicker). The keys beyond
    `RANGES` (astigmatism, JPEG, in `RANGE_SETS["wide"]`) are used when
    present; `RANGES` draws exactly what it always drew.
    """
    base = Optics.preset(preset)
    if not randomize:
        rob = _robot(rng, robot, 1.0, 1.52)
        return ScanSpec(Sample(rob), base, Camera(), 1.0, (0.0, 0.0), 0.0)

    def u(key: str) -> float:
        return _u(rng, key, ranges)

    scale = u("scale")
    rob = _robot(rng, robot, scale, u("n_particle"))
    pose = Pose(
        rotation_deg=u("rotation_deg"),
        tilt_deg=u("tilt_deg"),
        tilt_azimuth_deg=u("tilt_azimuth_deg"),
        offset_um=(u("offset_um"), u("offset_um")),
    )
    optics = _draw_optics(base, u, ranges)
    lo, hi = ranges["gain_e_per_dn"]
    camera = Camera(
        background_dn=u("background_dn"),
        gain_e_per_dn=float(math.exp(rng.uniform(math.log(lo), math.log(hi)))),
        gradient=u("gradient"),
        gradient_angle_deg=float(rng.normal(90.0, 15.0)),
        n_dust=int(rng.integers(4, 11)),
    )
    speed = u("drift_um_per_frame")
    angle = float(rng.uniform(0, 2 * math.pi))
    drift = (speed * math.sin(angle), speed * math.cos(angle))
    jpeg = None
    if "jpeg_share" in ranges and rng.uniform() < ranges["jpeg_share"][0]:
        jpeg = round(u("jpeg_quality"))
    return ScanSpec(Sample(rob, pose), optics, camera, scale, drift, u("flicker_std"), jpeg)


def _draw_optics(
    base: Optics, u: Callable[[str], float], ranges: dict[str, tuple[float, float]]
) -> Optics:
    """``base`` with NA, condenser, spectrum, medium, pixel and aberrations drawn by ``u``."""
    centroid = float(np.average(base.wavelengths_um, weights=base.wavelength_weights))
    factor = u("wavelength_centroid_um") / centroid
    optics = base.with_(
        na=u("na"),
        condenser_na=u("condenser_na"),
        wavelengths_um=tuple(round(w * factor, 6) for w in base.wavelengths_um),
        n_medium=u("n_medium"),
        pixel_um=u("pixel_um"),
        defocus_scale=u("defocus_scale"),
        spherical_waves=u("spherical_waves"),
    )
    if "astig_waves" not in ranges:
        return optics
    return optics.with_(astig_waves=u("astig_waves"), astig_angle_deg=u("astig_angle_deg"))


def scan_depths(
    rng: np.random.Generator,
    count: int,
    z_range: tuple[float, float],
    z_step: float | None,
) -> np.ndarray:
    """Depths of one scan's frames, in recording order.

    Uniform draws in ``z_range`` sorted ascending, or, with ``z_step``, a run of
    ``count`` consecutive piezo steps ``lo, lo + z_step, ...`` (<= hi) starting
    at a random step.
    """
    lo, hi = z_range
    if z_step is None:
        return np.sort(rng.uniform(lo, hi, size=count))
    steps = lo + z_step * np.arange(math.floor((hi - lo) / z_step + 1e-9) + 1)
    first = int(rng.integers(0, steps.size - count + 1))
    return steps[first : first + count]


def _check_args(
    robot: str,
    n: int,
    z_range: tuple[float, float],
    z_step: float | None,
    size: int,
    preset: str,
    frames_per_scan: int | None,
) -> int:
    """Validate the arguments; return the number of frames per scan."""
    if robot not in list_robots() and robot != RANDOM_ROBOT:
        valid = ", ".join([*list_robots(), RANDOM_ROBOT])
        raise ConfigError(f"unknown robot {robot!r}; valid robots: {valid}")
    if not isinstance(n, int) or n <= 0:
        raise ConfigError(f"n (number of frames) must be a positive integer, got {n!r}")
    lo, hi = (float(v) for v in z_range)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
        raise ConfigError(f"z-range LO HI needs LO < HI (um), got {lo:g} {hi:g}")
    if not isinstance(size, int) or size < MIN_SIZE:
        raise ConfigError(f"size must be an integer >= {MIN_SIZE} pixels, got {size!r}")
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    n_steps = None
    if z_step is not None:
        if not (z_step > 0 and math.isfinite(z_step)):
            raise ConfigError(f"z-step must be a positive number of um, got {z_step!r}")
        n_steps = math.floor((hi - lo) / z_step + 1e-9) + 1
    if frames_per_scan is None:
        return n_steps if n_steps is not None else 20
    if not isinstance(frames_per_scan, int) or frames_per_scan <= 0:
        raise ConfigError(f"frames-per-scan must be a positive integer, got {frames_per_scan!r}")
    if n_steps is not None and frames_per_scan > n_steps:
        raise ConfigError(
            f"frames-per-scan {frames_per_scan} exceeds the {n_steps} steps of size {z_step:g} "
            f"in z-range {lo:g}..{hi:g}"
        )
    return frames_per_scan


def _prepare_dir(out: Path, overwrite: bool) -> None:
    """Make ``out`` ready: empty, a previous simulation (cleared), or ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    entries = list(out.iterdir())
    foreign = [p.name for p in entries if not (p.name in _OWN_FILES or _FRAME_RE.match(p.name))]
    if foreign and not overwrite:
        shown = ", ".join(sorted(foreign)[:5]) + (" ..." if len(foreign) > 5 else "")
        raise InputError(
            f"{out}: folder is not empty and is not a previous simulation output "
            f"(found {shown}); choose an empty folder or pass --overwrite"
        )
    (out / _MARKER).write_text("simulation in progress or interrupted\n")
    for p in entries:  # our own earlier files only; anything else is left alone
        if p.name != _MARKER and (p.name in _OWN_FILES or _FRAME_RE.match(p.name)):
            p.unlink()


def _spec_record(spec: ScanSpec) -> dict[str, object]:
    pose = spec.sample.pose
    return {
        "robot": {
            "name": spec.sample.robot.name,
            "scale": spec.scale,
            "span_um": spec.sample.robot.span_um(),
            "n_particle": spec.sample.robot.n_particle,
        },
        "pose": {
            "rotation_deg": pose.rotation_deg,
            "tilt_deg": pose.tilt_deg,
            "tilt_azimuth_deg": pose.tilt_azimuth_deg,
            "offset_um": list(pose.offset_um),
        },
        "optics": {**asdict(spec.optics), "eta": spec.optics.eta},
        "camera": asdict(spec.camera),
        "drift_um_per_frame": list(spec.drift_um_per_frame),
        "flicker_std": spec.flicker_std,
        "jpeg_quality": spec.jpeg_quality,
    }


def _encode(img: np.ndarray, jpeg_quality: int | None, name: Path) -> bytes:
    """PNG bytes of ``img``, after a JPEG round trip at ``jpeg_quality`` when given."""
    if jpeg_quality is not None:
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        decoded = cv2.imdecode(jpg, cv2.IMREAD_UNCHANGED) if ok else None
        if decoded is None:  # pragma: no cover - OpenCV fails only on broken installs
            raise InputError(f"{name}: JPEG round trip failed")
        img = decoded
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV fails only on broken installs
        raise InputError(f"{name}: PNG encoding failed")
    return bytes(buf.tobytes())


def _write_scan(
    out: Path, scan_id: int, rng: np.random.Generator, spec: ScanSpec, depths: np.ndarray,
    *, width: int, size: int, device: str | torch.device, bar: tqdm,
) -> tuple[list[str], dict[str, object]]:  # fmt: skip
    """Render one scan's frames into ``out``; its label lines and its record."""
    count = depths.size
    steps = np.arange(count, dtype=np.float64)[:, None]
    shifts = steps * np.asarray(spec.drift_um_per_frame)[None, :]
    flicker = 1.0 + spec.flicker_std * rng.standard_normal(count)
    scope = Microscope(spec.optics, spec.camera, size=size, device=device)
    images, illum = scope.record(spec.sample, depths, rng, shifts_um=shifts, flicker=flicker)
    labels, names = [], []
    for k, (img, depth) in enumerate(zip(images, depths, strict=True)):
        name = f"s{scan_id:0{width}d}_f{k:0{width}d}.png"
        (out / name).write_bytes(_encode(img, spec.jpeg_quality, out / name))
        labels.append(f"{name} {scan_id} {depth:.6f}")
        names.append(name)
        bar.update(1)
    record = {
        "scan_id": scan_id,
        "n_frames": count,
        "first_frame": names[0],
        **_spec_record(spec),
        "depths_um": [round(float(d), 6) for d in depths],
        "flicker": [round(float(f), 6) for f in flicker],
        "dust": [[round(v, 3) for v in d] for d in illum.dust],
    }
    return labels, record


def simulate_dataset(
    out_dir: str | os.PathLike[str],
    *,
    robot: str = "spring",
    n: int = 100,
    z_range: tuple[float, float] = (-8.0, 8.0),
    z_step: float | None = None,
    seed: int = 0,
    size: int = 256,
    preset: str = "fast",
    frames_per_scan: int | None = None,
    randomize: bool = True,
    ranges: str = "lab",
    overwrite: bool = False,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> DatasetSummary:
    """Render ``n`` frames of z-scans of ``robot`` into ``out_dir`` (OTMR layout).

    Parameters
    ----------
    out_dir : path
        Empty folder, a previous simulation output (replaced), or any folder
        with ``overwrite=True`` (only earlier simulation files are removed).
    robot : str
        Registered robot name (`list_robots`), or ``"random"``: a new
        procedural robot for every scan (`microdepth.simulate._random`).
    n : int
        Total number of frames.
    z_range : (float, float)
        Depth range LO < HI, um.
    z_step : float, optional
        Piezo step, um: depths on the grid LO, LO + z_step, ... instead of uniform.
    seed : int
        Same seed, same bytes in every file.
    size : int
        Frame side, pixels.
    preset : {"fast", "hifi"}
    frames_per_scan : int, optional
        Frames per pose (default 20, or every step of the grid with ``z_step``).
    randomize : bool
        Draw each scan's parameters from the ranges (else the nominal values).
    ranges : {"lab", "wide"}
        `RANGE_SETS`: the lab set-ups (`RANGES`) or domain randomisation
        (wider optics, astigmatism, JPEG on half of the scans).
    overwrite : bool
        Allow writing into a non-empty folder that is not a simulation output.
    device : str or torch.device
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    DatasetSummary

    Raises
    ------
    ConfigError
        For a bad argument, with the argument named.
    InputError
        For an unusable output folder.
    """
    per_scan = _check_args(robot, n, z_range, z_step, size, preset, frames_per_scan)
    if ranges not in RANGE_SETS:
        raise ConfigError(f"unknown ranges {ranges!r}; valid: {', '.join(RANGE_SETS)}")
    z_lo, z_hi = float(z_range[0]), float(z_range[1])
    out = Path(out_dir)
    _prepare_dir(out, overwrite)
    n_scans = math.ceil(n / per_scan)
    children = np.random.SeedSequence(seed).spawn(n_scans)
    width = max(4, len(str(max(n_scans, per_scan) - 1)))
    labels: list[str] = []
    scans: list[dict[str, object]] = []
    with tqdm(total=n, desc="simulate", unit="frame", disable=not progress) as bar:
        for scan_id, child in enumerate(children):
            rng = np.random.default_rng(child)
            count = min(per_scan, n - scan_id * per_scan)
            spec = draw_scan(rng, robot, preset, randomize=randomize, ranges=RANGE_SETS[ranges])
            depths = scan_depths(rng, count, (z_lo, z_hi), z_step)
            lines, record = _write_scan(out, scan_id, rng, spec, depths, width=width,
                                        size=size, device=device, bar=bar)  # fmt: skip
            labels += lines
            scans.append(record)
    labels_path = out / "labels.txt"
    atomic_write_text(labels_path, "\n".join(labels) + "\n")
    meta = {
        "generator": "microdepth.simulate",
        "version": __version__,
        "seed": seed,
        "robot": robot,
        "n": n,
        "n_scans": n_scans,
        "frames_per_scan": per_scan,
        "z_range_um": [z_lo, z_hi],
        "z_step_um": z_step,
        "size": size,
        "preset": preset,
        "preset_optics": asdict(Optics.preset(preset)),
        "randomize": randomize,
        "range_set": ranges,
        "ranges": {k: list(v) for k, v in RANGE_SETS[ranges].items()},
        "depth_convention": "depth_um > 0: focal plane downstream of the robot along the light",
        "labels": "labels.txt: <frame_name> <scan_id> <depth_um>",
        "scans": scans,
    }
    meta_path = out / "simulation.json"
    atomic_write_text(meta_path, json.dumps(meta, indent=1, sort_keys=False) + "\n")
    (out / _MARKER).unlink()
    return DatasetSummary(out, n, n_scans, labels_path, meta_path)
