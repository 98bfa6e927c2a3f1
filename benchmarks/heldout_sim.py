"""An independent brightfield simulator for held-out robots ("another simulator").

Accuracy claims in this project are tuned on the robots of `microdepth.simulate`
(spring, cross4, dumbbell). To report on frames the project has never seen,
this script renders other robot shapes with an image-formation model written
separately from `microdepth.simulate` (nothing is imported from it), with
other optics, another camera model and other parameter ranges.

Model (lengths in um)
---------------------
* Sample: a robot is a union of signed distance functions (ring = torus,
  tripod = three balls on a triangle of rods, lrod = an L-shaped rod with a
  ball at one end, helix = a plain helical wire). A random pose per z-scan
  (in-plane rotation, tilt up to 15 degrees, lateral offset, size factor).
* Thin phase object: the robot's projected thickness T(r) along the optical
  axis (partial-volume occupancy summed over slices), giving the transmission
  t = exp(-alpha T / 2) exp(i k0 (n_p(lambda) - n_m) T), with a Cauchy
  dispersion of the resist and a faint absorption alpha.
* Defocus: angular spectrum, H_z(f) = P(f) exp(i W(f)) exp(i 2 pi eta z
  (sqrt((n_m / lambda)^2 - f^2) - n_m / lambda)); P a soft-edged pupil disc
  of radius NA / lambda, W primary spherical aberration and astigmatism.
  z > 0: the focal plane lies downstream of the robot, so a ball focuses
  light to a bright spot at positive depths.
* Partially coherent Koehler illumination: a centre point and a ring of eight
  condenser tilts on integer FFT bins (so a tilt is an exact roll of the
  object spectrum), Gaussian-weighted over the condenser disc; four
  wavelengths of a white LED summed incoherently.
* Camera: background level times a shading field (linear ramp, vignetting,
  low-frequency ripple) and fixed dark dust spots; signal-dependent Gaussian
  noise (shot + read) with a spatial correlation set by a Gaussian kernel;
  8-bit rounding with clipping at 255; optional JPEG round trip.

Output: PNG frames ``h<scan>_<frame>.png``, ``labels.txt`` with lines
``<frame name> <scan id> <depth um>`` (the OTMR layout that
`microdepth.io.read_dataset` reads) and ``heldout.json`` with every parameter.

    python benchmarks/heldout_sim.py --robot ring --n 1000 --out data/ring_train --seed 1
    python benchmarks/heldout_sim.py --robot ring --n 12 --preview ring.png --seed 3
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

SHAPES = ("ring", "tripod", "lrod", "helix")
FRAME_SIZE = 256
PAD_SIZE = 384
Sdf = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- shapes
def _sphere(p: np.ndarray, centre: tuple[float, float, float], radius: float) -> np.ndarray:
    return np.linalg.norm(p - np.asarray(centre, np.float32), axis=-1) - radius


def _capsule(
    p: np.ndarray, a: tuple[float, float, float], b: tuple[float, float, float], radius: float
) -> np.ndarray:
    a_ = np.asarray(a, np.float32)
    ab = np.asarray(b, np.float32) - a_
    ap = p - a_
    h = np.clip((ap @ ab) / float(ab @ ab), 0.0, 1.0)
    return np.linalg.norm(ap - h[..., None] * ab, axis=-1) - radius


def _torus(p: np.ndarray, major: float, minor: float) -> np.ndarray:
    q = np.hypot(p[..., 0], p[..., 1]) - major
    return np.hypot(q, p[..., 2]) - minor


def _helix(p: np.ndarray, coil: float, wire: float, pitch: float, length: float) -> np.ndarray:
    """Approximate distance to a helical wire along the x axis, ends cut flat."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    phi = np.arctan2(z, y)
    u = x - pitch * phi / (2.0 * math.pi)
    u = (u + 0.5 * pitch) % pitch - 0.5 * pitch  # axial distance to the nearest turn
    cos_pitch = 2.0 * math.pi * coil / math.hypot(2.0 * math.pi * coil, pitch)
    d = np.hypot(np.hypot(y, z) - coil, u * cos_pitch) - wire
    return np.maximum(d, np.abs(x) - 0.5 * length)


def robot_sdf(shape: str, scale: float) -> tuple[Sdf, float, float]:
    """SDF of a robot at size ``scale``, the radius (um) of a sphere that holds it and
    its half thickness (um) along its own z axis."""
    s = float(scale)
    if shape == "ring":
        return (lambda p: _torus(p / s, 3.4, 0.62) * s), 4.1 * s, 0.62 * s
    if shape == "tripod":
        rc = 3.1
        pts = [
            (rc * math.cos(a), rc * math.sin(a), 0.0)
            for a in (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)
        ]

        def tripod(p: np.ndarray) -> np.ndarray:
            q = p / s
            d = np.minimum.reduce([_sphere(q, c, 1.2) for c in pts])
            for i in range(3):
                d = np.minimum(d, _capsule(q, pts[i], pts[(i + 1) % 3], 0.33))
            return d * s

        return tripod, 4.4 * s, 1.2 * s
    if shape == "lrod":

        def lrod(p: np.ndarray) -> np.ndarray:
            q = p / s
            d = _capsule(q, (-3.6, -1.6, 0.0), (2.6, -1.6, 0.0), 0.5)
            d = np.minimum(d, _capsule(q, (2.6, -1.6, 0.0), (2.6, 3.2, 0.0), 0.5))
            return np.minimum(d, _sphere(q, (-3.6, -1.6, 0.0), 1.45)) * s

        return lrod, 5.4 * s, 1.45 * s
    if shape == "helix":
        return (lambda p: _helix(p / s, 1.3, 0.36, 1.15, 8.4) * s), 4.8 * s, 1.66 * s
    raise SystemExit(f"--robot must be one of {', '.join(SHAPES)}, got {shape!r}")


def _rotation(rot_deg: float, tilt_deg: float, tilt_az_deg: float) -> np.ndarray:
    """Robot-to-lab rotation: tilt about an in-plane axis at ``tilt_az``, then in-plane rotation."""
    a, t, b = (math.radians(v) for v in (rot_deg, tilt_deg, tilt_az_deg))
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    axis = np.array([math.cos(b), math.sin(b), 0.0])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rt = np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * (k @ k)
    return rz @ rt


def thickness_map(
    sdf: Sdf, radius: float, half_z: float, rot: np.ndarray, pixel_um: float
) -> np.ndarray:
    """Projected thickness (um) of the posed robot on the padded grid, (PAD_SIZE, PAD_SIZE).

    Partial-volume occupancy ``clip(0.5 - sdf / w, 0, 1)`` (w about a voxel
    diagonal) summed along the optical axis over slices of ``dz``.
    """
    n = PAD_SIZE
    half = math.ceil(radius / pixel_um) + 2
    lo, hi = max(n // 2 - half, 0), min(n // 2 + half, n)
    coords = (np.arange(lo, hi, dtype=np.float32) - n // 2) * pixel_um
    dz = 0.06
    tilt = math.acos(min(1.0, abs(float(rot[2, 2]))))  # robot axis against the optical axis
    z_max = half_z * math.cos(tilt) + radius * math.sin(tilt) + 0.1
    zs = np.arange(-z_max, z_max + dz, dz, dtype=np.float32)
    width = 0.5 * math.sqrt(2 * pixel_um**2 + dz**2)
    rr, cc = np.meshgrid(coords, coords, indexing="ij")
    inv = rot.T.astype(np.float32)  # lab -> robot frame
    out = np.zeros((hi - lo, hi - lo), np.float32)
    for k in range(0, zs.size, 12):
        zc = zs[k : k + 12]
        lab = np.stack(np.broadcast_arrays(cc[None], rr[None], zc[:, None, None]), axis=-1)
        occ = np.clip(0.5 - sdf(lab @ inv.T) / width, 0.0, 1.0)
        out += occ.sum(0) * dz
    full = np.zeros((n, n), np.float32)
    full[lo:hi, lo:hi] = out
    return full


# --------------------------------------------------------------------------- optics
@dataclass(frozen=True)
class ScanParams:
    """Everything drawn for one z-scan (one pose)."""

    rotation_deg: float
    tilt_deg: float
    tilt_azimuth_deg: float
    offset_um: tuple[float, float]
    scale: float
    n_particle: float
    n_medium: float
    absorption_per_um: float
    na: float
    condenser_na: float
    condenser_rotation_deg: float
    eta: float
    spherical_waves: float
    astig_waves: float
    astig_angle_deg: float
    wavelengths_um: tuple[float, ...]
    wavelength_weights: tuple[float, ...]
    pixel_um: float
    drift_um: tuple[float, float]
    background_dn: float
    ramp: tuple[float, float]
    vignetting: float
    noise_dn: float
    shot_fraction: float
    noise_corr: float
    flicker: float


def draw_params(rng: np.random.Generator) -> ScanParams:
    """Draw one scan's parameters (ranges deliberately unlike `microdepth.simulate`'s)."""
    u = rng.uniform
    centroid = u(0.53, 0.60)
    lines = tuple(float(v) for v in np.array([0.46, 0.53, 0.59, 0.65]) * centroid / 0.56)
    w = rng.dirichlet([3.0, 6.0, 5.0, 3.0])
    return ScanParams(
        rotation_deg=u(0, 360),
        tilt_deg=u(0, 15),
        tilt_azimuth_deg=u(0, 360),
        offset_um=(u(-1.0, 1.0), u(-1.0, 1.0)),
        scale=u(0.88, 1.12),
        n_particle=u(1.48, 1.56),
        n_medium=u(1.331, 1.337),
        absorption_per_um=u(0.0, 0.03),
        na=u(0.95, 1.25),
        condenser_na=u(0.20, 0.55),
        condenser_rotation_deg=u(0, 45),
        eta=u(0.86, 0.92),
        spherical_waves=u(-0.2, 0.2),
        astig_waves=u(0.0, 0.08),
        astig_angle_deg=u(0, 180),
        wavelengths_um=lines,
        wavelength_weights=tuple(float(v) for v in w),
        pixel_um=u(0.052, 0.066),
        drift_um=(u(-0.01, 0.01), u(-0.01, 0.01)),
        background_dn=u(60, 100),
        ramp=(u(-0.06, 0.06), u(-0.06, 0.06)),
        vignetting=u(0.0, 0.06),
        noise_dn=u(0.8, 2.4),
        shot_fraction=u(0.5, 0.95),
        noise_corr=u(0.45, 0.75),
        flicker=u(0.0, 0.01),
    )


#: What changes from scan to scan when the microscope is fixed (``--microscope-seed``):
#: the pose, the drift, the lamp's flicker. Everything else belongs to the microscope,
#: the camera or the robot itself and is drawn once per dataset.
SCAN_FIELDS = ("rotation_deg", "tilt_deg", "tilt_azimuth_deg", "offset_um", "drift_um", "flicker")


def scan_params(rng: np.random.Generator, microscope: ScanParams | None) -> ScanParams:
    """One scan's parameters: all drawn, or the pose drawn on a fixed ``microscope``."""
    p = draw_params(rng)
    if microscope is None:
        return p
    return replace(microscope, **{k: getattr(p, k) for k in SCAN_FIELDS})


def _freq_grid(pixel_um: float) -> tuple[torch.Tensor, torch.Tensor]:
    f = torch.fft.fftfreq(PAD_SIZE, d=pixel_um, dtype=torch.float64)
    return torch.meshgrid(f, f, indexing="ij")


def transfer_stack(
    p: ScanParams, wavelength_um: float, depths_um: np.ndarray, shifts_um: np.ndarray
) -> torch.Tensor:
    """Pupil x aberrations x defocus x lateral drift: (Z, N, N) complex64."""
    fr, fc = _freq_grid(p.pixel_um)
    f2 = fr**2 + fc**2
    cut = p.na / wavelength_um
    edge = 1.5 / (PAD_SIZE * p.pixel_um)  # soft pupil edge over about 1.5 bins
    pupil = torch.clamp((cut - f2.sqrt()) / edge + 0.5, 0.0, 1.0)
    rho2 = f2 / cut**2
    theta = torch.atan2(fr, fc) - math.radians(p.astig_angle_deg)
    aberr = (
        2
        * math.pi
        * (
            p.spherical_waves * (6 * rho2**2 - 6 * rho2 + 1)
            + p.astig_waves * rho2 * torch.cos(2 * theta)
        )
    )
    nl = p.n_medium / wavelength_um
    kz = (2 * math.pi * (torch.sqrt(torch.clamp(nl**2 - f2, min=0.0)) - nl)).to(torch.float32)
    fr32, fc32 = (2 * math.pi * fr).to(torch.float32), (2 * math.pi * fc).to(torch.float32)
    phase = aberr.to(torch.float32).repeat(depths_um.size, 1, 1)
    for i, (z, (sr, sc)) in enumerate(zip(depths_um * p.eta, shifts_um, strict=True)):
        phase[i].add_(kz, alpha=float(z)).add_(fr32, alpha=-float(sr)).add_(fc32, alpha=-float(sc))
    return torch.polar(pupil.to(torch.float32).expand_as(phase), phase)


def condenser_bins(p: ScanParams, wavelength_um: float) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Centre plus a ring of eight tilts at 0.7 of the condenser NA, on FFT bins; weights."""
    df = 1.0 / (PAD_SIZE * p.pixel_um)
    radius = 0.7 * p.condenser_na / wavelength_um / df
    pts = [(0, 0)]
    for k in range(8):
        a = math.radians(p.condenser_rotation_deg) + k * math.pi / 4
        pts.append((round(radius * math.sin(a)), round(radius * math.cos(a))))
    weights = np.array([1.0] + [8 * math.exp(-(0.7**2)) / 8] * 8)
    return pts, weights / weights.sum()


def render_intensity(p: ScanParams, shape: str, depths_um: np.ndarray) -> np.ndarray:
    """Noise-free intensity of one scan, (Z, FRAME_SIZE, FRAME_SIZE), 1.0 = background."""
    sdf, radius, half_z = robot_sdf(shape, p.scale)
    rot = _rotation(p.rotation_deg, p.tilt_deg, p.tilt_azimuth_deg)
    thick = torch.from_numpy(thickness_map(sdf, radius, half_z, rot, p.pixel_um))
    thick = thick.to(torch.float64)
    k = np.arange(depths_um.size, dtype=np.float64)[:, None]
    shifts = np.asarray(p.offset_um)[None, ::-1] + k * np.asarray(p.drift_um)[None]
    lo, hi = (PAD_SIZE - FRAME_SIZE) // 2, (PAD_SIZE + FRAME_SIZE) // 2
    total = torch.zeros(depths_um.size, FRAME_SIZE, FRAME_SIZE, dtype=torch.float32)
    buf = torch.empty(depths_um.size, PAD_SIZE, PAD_SIZE, dtype=torch.complex64)
    for lam, w_lam in zip(p.wavelengths_um, p.wavelength_weights, strict=True):
        n_p = p.n_particle + 0.0045 * ((0.56 / lam) ** 2 - 1.0)  # Cauchy dispersion
        phase = 2 * math.pi / lam * (n_p - p.n_medium) * thick
        field = torch.polar(torch.exp(-0.5 * p.absorption_per_um * thick), phase)
        spec = torch.fft.fft2(field.to(torch.complex64))
        stack = transfer_stack(p, lam, depths_um, shifts)
        pts, weights = condenser_bins(p, lam)
        for (dr, dc), w_s in zip(pts, weights, strict=True):
            torch.mul(stack, torch.roll(spec, (dr, dc), dims=(0, 1))[None], out=buf)
            img = torch.view_as_real(torch.fft.ifft2(buf)[:, lo:hi, lo:hi])
            total += float(w_lam * w_s) * img.square().sum(-1)
    return total.numpy()


# --------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Sensor:
    """What stays fixed over a recording: dust on the sensor, JPEG quality."""

    dust: np.ndarray  # (S, S) multiplicative transmission
    jpeg_quality: int


def make_sensor(rng: np.random.Generator, jpeg_quality: int) -> Sensor:
    """Fixed dust: 4-9 dark Gaussian spots, 1-2.5 px wide, 4-15 % deep."""
    s = FRAME_SIZE
    rr, cc = np.mgrid[0:s, 0:s].astype(np.float32)
    dust = np.ones((s, s), np.float32)
    for _ in range(int(rng.integers(4, 10))):
        r0, c0 = rng.uniform(0, s, 2)
        sig, depth = rng.uniform(1.0, 2.5), rng.uniform(0.04, 0.15)
        dust *= 1 - depth * np.exp(-((rr - r0) ** 2 + (cc - c0) ** 2) / (2 * sig**2))
    return Sensor(dust, int(jpeg_quality))


def expose(
    intensity: np.ndarray, p: ScanParams, sensor: Sensor, rng: np.random.Generator
) -> np.ndarray:
    """(Z, S, S) intensity -> (Z, S, S) uint8 frames."""
    s = FRAME_SIZE
    r = (np.arange(s, dtype=np.float32) - s / 2) / (s / 2)
    rr, cc = np.meshgrid(r, r, indexing="ij")
    shade = 1 + p.ramp[0] * rr + p.ramp[1] * cc - p.vignetting * (rr**2 + cc**2) / 2
    # Noise correlated between neighbours: white noise through a Gaussian of
    # sigma_px, whose lag-1 correlation is exp(-1 / (4 sigma_px^2)).
    sigma_px = math.sqrt(-1.0 / (4.0 * math.log(p.noise_corr)))
    kernel = cv2.getGaussianKernel(9, sigma_px).astype(np.float32)
    gain_fix = 1.0 / math.sqrt(float(((kernel @ kernel.T) ** 2).sum()))
    frames = np.empty(intensity.shape, np.uint8)
    for i, img in enumerate(intensity):
        level = p.background_dn * (1 + p.flicker * rng.standard_normal())
        sig = level * shade * sensor.dust * img
        # variance at the background: noise_dn^2, shot part growing with the signal
        var = p.noise_dn**2 * (p.shot_fraction * sig / level + (1 - p.shot_fraction))
        white = rng.standard_normal((s, s)).astype(np.float32)
        corr = cv2.sepFilter2D(white, -1, kernel, kernel, borderType=cv2.BORDER_REFLECT_101)
        dn = sig + np.sqrt(np.clip(var, 0, None)) * corr * gain_fix
        u8 = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
        if sensor.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, sensor.jpeg_quality])
            u8 = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if ok else u8
        frames[i] = u8
    return frames


# --------------------------------------------------------------------------- dataset
def write_dataset(
    shape: str,
    n: int,
    out: Path,
    *,
    seed: int,
    frames_per_scan: int,
    jpeg_quality: int,
    microscope_seed: int | None = None,
    z_step: float | None = None,
) -> dict[str, object]:
    """Render ``n`` frames in z-scans of ``frames_per_scan`` into ``out`` (OTMR layout).

    Depths are uniform in -5..5 um, sorted, or with ``z_step`` a stage's
    z-stack: -5, -5 + z_step, ... (the first ``frames_per_scan`` steps).

    With ``microscope_seed`` the optics, camera and robot are drawn once from
    that seed (a training and a test set made with the same one share them,
    as two recordings on one microscope do) and only the pose changes per scan.
    """
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        raise SystemExit(f"{out}: folder is not empty")
    rng = np.random.default_rng(seed)
    sensor = make_sensor(rng, jpeg_quality)
    scope = None
    if microscope_seed is not None:
        scope_rng = np.random.default_rng(microscope_seed)
        sensor = make_sensor(scope_rng, jpeg_quality)
        scope = draw_params(scope_rng)
    lines, scans = [], []
    n_scans = math.ceil(n / frames_per_scan)
    t0 = time.perf_counter()
    for s in tqdm(range(n_scans), desc=f"{shape} scans", unit="scan"):
        count = min(frames_per_scan, n - s * frames_per_scan)
        if z_step is None:
            depths = np.sort(rng.uniform(-5.0, 5.0, count))
        else:
            depths = -5.0 + z_step * np.arange(count)
        p = scan_params(rng, scope)
        frames = expose(render_intensity(p, shape, depths), p, sensor, rng)
        for f, (img, z) in enumerate(zip(frames, depths, strict=True)):
            name = f"h{s:04d}_{f:04d}.png"
            cv2.imwrite(str(out / name), img)
            lines.append(f"{name} {s} {z:.6f}")
        scans.append({**asdict(p), "depths_um": depths.round(6).tolist()})
    (out / "labels.txt").write_text("\n".join(lines) + "\n")
    record = {
        "simulator": "benchmarks/heldout_sim.py",
        "robot": shape,
        "n_frames": n,
        "seed": seed,
        "jpeg_quality": jpeg_quality,
        "microscope_seed": microscope_seed,
        "z_step_um": z_step,
        "seconds": round(time.perf_counter() - t0, 1),
        "scans": scans,
    }
    (out / "heldout.json").write_text(json.dumps(record, indent=1))
    return record


def preview(shape: str, path: Path, *, seed: int, n: int, jpeg_quality: int) -> None:
    """One scan at ``n`` depths evenly over -5..5 um, tiled in a row, written as a PNG."""
    rng = np.random.default_rng(seed)
    sensor = make_sensor(rng, jpeg_quality)
    depths = np.linspace(-5.0, 5.0, n)
    p = draw_params(rng)
    frames = expose(render_intensity(p, shape, depths), p, sensor, rng)
    cv2.imwrite(str(path), np.hstack(list(frames)))
    print(f"{path}: depths {np.round(depths, 2).tolist()}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", choices=SHAPES, required=True)
    parser.add_argument("--n", type=int, default=1000, help="number of frames")
    parser.add_argument("--out", type=Path, help="output folder (new or empty)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames-per-scan", type=int, default=20)
    parser.add_argument("--jpeg", type=int, default=95, help="JPEG quality; 0: none")
    parser.add_argument(
        "--microscope-seed",
        type=int,
        default=None,
        help="draw optics, camera and robot once from this seed (only the pose varies per scan)",
    )
    parser.add_argument("--z-step", type=float, help="z-stacks with this step from -5 um")
    parser.add_argument("--preview", type=Path, help="write one scan as a tiled PNG instead")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.preview:
        preview(args.robot, args.preview, seed=args.seed, n=args.n, jpeg_quality=args.jpeg)
        return
    if args.out is None:
        raise SystemExit("--out is required (or --preview)")
    rec = write_dataset(
        args.robot,
        args.n,
        args.out,
        seed=args.seed,
        frames_per_scan=args.frames_per_scan,
        jpeg_quality=args.jpeg,
        microscope_seed=args.microscope_seed,
        z_step=args.z_step,
    )
    print(f"wrote {args.n} frames of {args.robot} to {args.out} in {rec['seconds']} s")


if __name__ == "__main__":
    main()
