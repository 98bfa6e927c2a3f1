"""Depth refinement against a z-stack reference on held-out robots, beside the Cramer-Rao bound.

The robots and microscope come from ``benchmarks/heldout_sim.py`` (a simulator
written apart from `microdepth.simulate`, on which the refinement was tuned):
one microscope, one robot, a z-stack of one pose at 0.1 um and at 0.25 um steps,
then test frames of the same robot at other in-plane angles and shifts with
fresh noise, and frames tilted out of the plane by steps. Reported per depth
band: the refined RMSE against the bound of the same set-up (pose unknown:
depth, shift, turn and lamp level fitted together; a finite-difference Fisher
information of the held-out simulator's own rendering and its stationary,
spatially correlated noise, bounded by `microdepth.simulate.crlb`), the start
depth's RMSE, the 68 % coverage of the refined sigma, and the time per frame on
one thread at 256 px against a network's (an untrained `DepthEstimator` of the
default model: the time does not depend on the weights).

The start depth stands in for the network: the true depth plus Gaussian noise
of ``--start-sigma`` um (0.5 by default, the held-out RMSE of the default
model in docs/accuracy.md, order of magnitude).

    nice -n 10 python benchmarks/bench_refine.py --robot tripod --poses 2 --per-pose 6 \
        --half-range 2 --tilts 4 10 15 25 --tag chi5 --out benchmarks/results/refine
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import heldout_sim as hs
from microdepth.cost import cpu_name, versions
from microdepth.reference import ZStackReference
from microdepth.simulate import central_jacobian, crlb

#: Depth bands (um); ``--half-range`` sets them, the stack reaching 0.5 um beyond.
EDGES = np.arange(-3.0, 3.01, 1.0)


def scope(seed: int) -> tuple[hs.ScanParams, hs.Sensor]:
    """One microscope: optics, camera, robot size; the stack's pose untilted, no drift."""
    rng = np.random.default_rng(seed)
    sensor = hs.make_sensor(rng, jpeg_quality=0)
    p = hs.draw_params(rng)
    p = replace(p, tilt_deg=0.0, drift_um=(0.0, 0.0), flicker=0.0, offset_um=(0.0, 0.0))
    return p, sensor


def frames_of(
    p: hs.ScanParams, sensor: hs.Sensor, shape: str, z: np.ndarray, seed: int
) -> np.ndarray:
    """(Z, 256, 256) uint8 frames of one pose at depths z (um)."""
    return hs.expose(hs.render_intensity(p, shape, z), p, sensor, np.random.default_rng(seed))


def bound(p: hs.ScanParams, sensor: hs.Sensor, shape: str, z: np.ndarray) -> dict[str, list[float]]:
    """CRLB on z (um) at depths z, pose known and unknown (shift, turn, lamp level free).

    Fisher information of a stationary Gaussian noise: the held-out camera's
    white noise through its Gaussian kernel (variance at the mean signal of
    the frame) plus 8-bit rounding, summed over spatial frequencies. The
    derivatives are central differences of the held-out rendering, all
    depths in one rendering per step.
    """
    s = hs.FRAME_SIZE
    r = (np.arange(s, dtype=np.float32) - s / 2) / (s / 2)
    rr, cc = np.meshgrid(r, r, indexing="ij")
    shade = 1 + p.ramp[0] * rr + p.ramp[1] * cc - p.vignetting * (rr**2 + cc**2) / 2

    def mean(theta: np.ndarray) -> np.ndarray:
        q = replace(p, offset_um=(float(theta[1]), float(theta[2])), rotation_deg=float(theta[3]))
        i = hs.render_intensity(q, shape, z + float(theta[0]))
        return p.background_dn * float(theta[4]) * shade * sensor.dust * i

    sigma_px = math.sqrt(-1.0 / (4.0 * math.log(p.noise_corr)))
    k = cv2.getGaussianKernel(9, sigma_px)[:, 0]
    gain_fix = 1.0 / math.sqrt(float((np.outer(k, k) ** 2).sum()))
    kf = np.abs(np.fft.fft(k, s))
    transfer = np.outer(kf, kf) ** 2 * gain_fix**2
    theta = np.array([0.0, p.offset_um[0], p.offset_um[1], p.rotation_deg, 1.0])
    jac = central_jacobian(mean, theta, [0.02, 0.01, 0.01, 0.2, 0.005])  # (5, Z, S, S)
    m0 = mean(theta)
    known, full = [], []
    for n in range(z.size):
        var = p.noise_dn**2 * (p.shot_fraction * m0[n] / p.background_dn + 1 - p.shot_fraction)
        spec = np.fft.fft2(jac[:, n])
        c = float(np.mean(var)) * transfer + 1.0 / 12.0
        fisher = np.real(np.einsum("ixy,jxy->ij", spec, np.conj(spec) / c)) / (s * s)
        kn, fu = crlb(fisher, 0)
        known.append(float(kn))
        full.append(float(fu))
    return {"depth_um": [float(v) for v in z], "known_um": known, "full_um": full}


def refine_all(
    ref: ZStackReference, frames: np.ndarray, starts: np.ndarray
) -> dict[str, np.ndarray]:
    """Refined depth, sigma, refined flag, chi2 and seconds of each frame."""
    out: dict[str, list[float]] = {k: [] for k in ("depth", "sigma", "refined", "chi2", "seconds")}
    for frame, start in zip(frames, starts, strict=True):
        t0 = time.perf_counter()
        r = ref.refine(frame, float(start), 0.5)
        out["seconds"].append(time.perf_counter() - t0)
        out["depth"].append(r.depth_um)
        out["sigma"].append(r.sigma_um)
        out["refined"].append(float(r.refined))
        out["chi2"].append(r.chi2)
    return {k: np.asarray(v) for k, v in out.items()}


def per_band(truth: np.ndarray, depth: np.ndarray) -> list[float]:
    """RMSE per band of `EDGES` (NaN for an empty band)."""
    band = np.digitize(truth, EDGES) - 1
    return [
        float(np.sqrt(np.mean((depth[band == b] - truth[band == b]) ** 2)))
        if np.any(band == b)
        else math.nan
        for b in range(EDGES.size - 1)
    ]


def network_seconds(runs: int = 10) -> float:
    """Median seconds of one 256 px frame through an untrained default `DepthEstimator`."""
    from microdepth.models import create_model
    from microdepth.predict import DepthEstimator

    model = create_model("resnet-small", image_size=128)
    est = DepthEstimator(
        model, {"preprocess": {"enabled": True, "roi_size": 256, "image_size": 128}}, device="cpu"
    )
    frame = (np.random.default_rng(0).random((256, 256)) * 50 + 80).astype(np.uint8)
    est.predict(frame)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        est.predict(frame)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def test_set(
    p: hs.ScanParams,
    sensor: hs.Sensor,
    shape: str,
    n_poses: int,
    per_pose: int,
    seed: int,
    tilt: float = 0.0,
):
    """Frames of ``n_poses`` random poses (turn, shift up to 1 um, ``tilt``) over the bands."""
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    for _ in range(n_poses):
        q = replace(
            p,
            rotation_deg=float(rng.uniform(0, 360)),
            offset_um=tuple(rng.uniform(-1, 1, 2)),
            tilt_deg=tilt,
            tilt_azimuth_deg=float(rng.uniform(0, 360)),
        )
        z = np.sort(rng.uniform(EDGES[0], EDGES[-1], per_pose))
        frames.append(frames_of(q, sensor, shape, z, int(rng.integers(1 << 30))))
        truth.append(z)
    return np.concatenate(frames), np.concatenate(truth)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root mean square of a - b (NaN when empty)."""
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else math.nan


def step_record(
    ref: ZStackReference,
    got: dict[str, np.ndarray],
    truth: np.ndarray,
    bound_um: list[float],
    net_s: float,
) -> dict[str, object]:
    """The figures of one stack step: RMSE per band, its ratio to the bound, coverage, time."""
    ok = got["refined"] > 0
    err = got["depth"] - truth
    bands = per_band(truth, got["depth"])
    return {
        "patch_px": ref.meta.patch_px * ref.meta.bin_px,
        "bin_px": ref.meta.bin_px,
        "refined_fraction": float(ok.mean()),
        "rmse_um": bands,
        "ratio_to_crlb": [r / b for r, b in zip(bands, bound_um, strict=True)],
        "coverage_68": float(np.mean(np.abs(err[ok]) <= got["sigma"][ok])) if ok.any() else None,
        "median_sigma_um": float(np.median(got["sigma"][ok])) if ok.any() else None,
        "ms_per_frame": 1e3 * float(np.median(got["seconds"])),
        "ms_ratio_to_network": float(np.median(got["seconds"])) / net_s,
        "median_chi2": float(np.nanmedian(got["chi2"])),
    }


def tilt_record(tilt: float, g: dict[str, np.ndarray], truth: np.ndarray, starts: np.ndarray):
    """How tilted frames fare: refined share, RMSE refined / start / output, frames made worse."""
    ok = g["refined"] > 0
    worse = np.abs(g["depth"] - truth) > np.abs(starts - truth) + g["sigma"]
    return {
        "tilt_deg": tilt,
        "refined_fraction": float(ok.mean()),
        "rmse_refined_um": rmse(g["depth"][ok], truth[ok]),
        "rmse_start_um": rmse(starts, truth),
        "rmse_out_um": rmse(g["depth"], truth),
        "worse_than_start_by_sigma": int(worse.sum()),
        "median_chi2": float(np.nanmedian(g["chi2"])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="tripod", choices=hs.SHAPES)
    ap.add_argument("--microscope-seed", type=int, default=5)
    ap.add_argument("--poses", type=int, default=6)
    ap.add_argument("--per-pose", type=int, default=12)
    ap.add_argument("--start-sigma", type=float, default=0.5)
    ap.add_argument("--tilts", type=float, nargs="+", default=[2.0, 4.0, 8.0, 12.0])
    ap.add_argument("--half-range", type=int, default=3, help="bands from -H to H um")
    ap.add_argument("--smooth", type=float, default=0.5, help="smoothing span along z, um")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/refine"))
    ap.add_argument("--tag", default="", help="suffix of the result files")
    args = ap.parse_args()
    global EDGES
    EDGES = np.arange(-args.half_range, args.half_range + 0.01, 1.0)
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    p, sensor = scope(args.microscope_seed)
    rng = np.random.default_rng(1)
    frames, truth = test_set(p, sensor, args.robot, args.poses, args.per_pose, seed=2)
    starts = truth + args.start_sigma * rng.standard_normal(truth.size)
    t0 = time.perf_counter()
    crlb_rec = bound(p, sensor, args.robot, 0.5 * (EDGES[:-1] + EDGES[1:]))
    print(f"bound in {time.perf_counter() - t0:.0f} s: {np.round(crlb_rec['full_um'], 4)}")
    net = network_seconds()
    result: dict[str, object] = {
        "robot": args.robot, "microscope_seed": args.microscope_seed, "frames": int(truth.size),
        "start_sigma_um": args.start_sigma, "band_edges_um": EDGES.tolist(), "crlb": crlb_rec,
        "start_rmse_um": per_band(truth, starts), "cpu": cpu_name(), "versions": versions(),
        "python": platform.python_version(), "network_ms": 1e3 * net, "smooth_um": args.smooth,
    }  # fmt: skip
    steps, refs = {}, {}
    for step in (0.1, 0.25):
        reach = args.half_range + 0.5
        z = np.round(np.arange(-reach, reach + 1e-9, step), 6)
        stack = frames_of(p, sensor, args.robot, z, seed=int(step * 1000))
        refs[step] = ZStackReference.from_arrays(stack, z, smooth_um=args.smooth)
        got = refine_all(refs[step], frames, starts)
        steps[str(step)] = step_record(refs[step], got, truth, crlb_rec["full_um"], net)
        print(json.dumps({step: steps[str(step)]}), flush=True)
    result["steps"] = steps
    tilt_rows = []
    for tilt in args.tilts:
        tf, tt = test_set(p, sensor, args.robot, 1, args.per_pose, seed=int(100 + tilt), tilt=tilt)
        ts = tt + args.start_sigma * rng.standard_normal(tt.size)
        tilt_rows.append(tilt_record(tilt, refine_all(refs[0.1], tf, ts), tt, ts))
        print(json.dumps(tilt_rows[-1]), flush=True)
    result["tilt"] = tilt_rows
    name = f"refine_{args.robot}_{args.tag}" if args.tag else f"refine_{args.robot}"
    (args.out / f"{name}.json").write_text(json.dumps(result, indent=1))
    plot(result, args.out / f"{name}.png")


def plot(result: dict, path: Path) -> None:
    """RMSE per band against depth, the bound and the start as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    centres = 0.5 * (EDGES[:-1] + EDGES[1:])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(centres, result["crlb"]["full_um"], "k-", label="Cramer-Rao bound (pose unknown)")
    ax.plot(centres, result["start_rmse_um"], "k:", label="start (network stand-in)")
    for step, rec in result["steps"].items():
        ax.plot(centres, rec["rmse_um"], "o-", label=f"refined, {step} um stack")
    ax.set_yscale("log")
    ax.set_xlabel("depth (um)")
    ax.set_ylabel("RMSE (um)")
    ax.set_title(f"z-stack refinement, held-out {result['robot']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
