"""The focus lock for loop delays of 0..3 frames and a random one, against a known noise model.

Each run: the simulated microscope read on demand (`SimulatedMicroscope.source`,
so the loop delay is exactly ``camera_delay_frames``), a robot drifting
``--drift`` um/s (and a ``--walk`` um/sqrt(s) random walk) at ``--fps``, the
robot starting ``--offset`` um from the target, and the depths from
`microdepth.live.truth.TrueDepthEstimator` (true depth + N(0, ``--sigma``^2)),
so the figure is the controller's alone. The lock runs with its defaults,
with the frames' stage positions (the delay inferred) and without them
(``dead_frames`` default, the blind gain), and once switched off for
reference. Reported per delay: the RMS depth error about the target after
``--settle`` frames (median and worst over seeds) against the 2 x sigma
target, and the delay the lock inferred.

    python benchmarks/bench_lock.py [--seeds 3] [--frames 150] [--sigma 0.1]

JSON under benchmarks/results/bench_lock.json, the depth of every frame
against the frame index per delay in bench_lock.png.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from microdepth.cost import cpu_name, versions
from microdepth.live import FocusLock, lock
from microdepth.live.microscope import Drift, SimulatedMicroscope
from microdepth.live.truth import TrueDepthEstimator
from microdepth.simulate import create_robot

RESULTS = Path(__file__).resolve().parent / "results"
DELAYS: tuple[int | str, ...] = (0, 1, 2, 3, "random")
#: How the lock runs: its defaults with and without stage positions in the frames, the
#: old default gain (0.6) without them, and switched off.
MODES = ("stage recorded", "no stage", "no stage, gain 0.6", "off")


def one_run(args: argparse.Namespace, delay: int | str, mode: str, seed: int) -> dict:
    """One lock run: the true depth of every frame, its RMS error, the inferred delay."""
    scope = SimulatedMicroscope(
        create_robot("dumbbell", scale=0.4), rng=np.random.default_rng(seed), size=args.size,
        drift=Drift(args.drift, args.walk), interval_s=1.0 / args.fps, stage_um=args.target,
        robot_z_um=-args.offset, camera_delay_frames=delay,
    )  # fmt: skip
    est = TrueDepthEstimator(scope, args.sigma, np.random.default_rng(1000 + seed))
    gain = 0.6 if mode.endswith("gain 0.6") else None
    focus = FocusLock(scope, target_um=args.target, gain=gain, enabled=mode != "off")
    source = scope.source(stage=not mode.startswith("no stage"))
    summary = lock(source, est, focus, max_frames=args.frames)
    depth = np.array([shot.depth_um for shot in scope.history[: args.frames]])
    rms = float(np.sqrt(np.mean((depth[args.settle :] - args.target) ** 2)))
    inferred = focus.delay_frames if focus.delay_inferred else None
    return {"depth_um": depth.tolist(), "rms_um": rms, "inferred_delay": inferred,
            "failure": summary.failure}  # fmt: skip


def plot(results: dict, args: argparse.Namespace, path: Path) -> None:
    fig, axes = plt.subplots(1, len(DELAYS), figsize=(3.2 * len(DELAYS), 3.0), sharey=True)
    for ax, delay in zip(axes, DELAYS, strict=True):
        for mode, colour in zip(MODES, ("C0", "C1", "C3", "0.6"), strict=True):
            depth = results[str(delay)][mode]["runs"][0]["depth_um"]
            ax.plot(depth, color=colour, lw=1, label=mode)
        ax.axhline(args.target, color="k", lw=0.5, ls=":")
        ax.axvline(args.settle, color="k", lw=0.5, ls="--")
        ax.set_title(f"delay {delay}")
        ax.set_xlabel("frame")
        ax.set_ylim(args.target - 2.5, args.target + 2.5)
    axes[0].set_ylabel("true depth, um")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add = parser.add_argument
    add("--seeds", type=int, default=3)
    add("--frames", type=int, default=150)
    add("--settle", type=int, default=20, help="frames left out of the RMS")
    add("--sigma", type=float, default=0.1, help="noise of the estimates, um")
    add("--drift", type=float, default=0.5, help="um/s")
    add("--walk", type=float, default=0.05, help="um/sqrt(s)")
    add("--fps", type=float, default=10.0)
    add("--target", type=float, default=2.0)
    add("--offset", type=float, default=1.0, help="start depth - target, um")
    add("--size", type=int, default=32, help="frame side, px")
    add("--json", default=str(RESULTS / "bench_lock.json"))
    args = parser.parse_args()
    start = time.perf_counter()
    results: dict = {}
    for delay in DELAYS:
        results[str(delay)] = {}
        for mode in MODES:
            runs = [one_run(args, delay, mode, seed) for seed in range(args.seeds)]
            rms = [r["rms_um"] for r in runs]
            results[str(delay)][mode] = {
                "median_rms_um": statistics.median(rms), "worst_rms_um": max(rms),
                "within_2_sigma": max(rms) <= 2 * args.sigma, "runs": runs,
            }  # fmt: skip
            inferred = sorted({str(r["inferred_delay"]) for r in runs})
            print(f"delay {delay!s:>6}  {mode:<15} RMS median {statistics.median(rms):.3f} um, "
                  f"worst {max(rms):.3f} um (2 sigma {2 * args.sigma:.3f}); "
                  f"inferred delay {', '.join(inferred)}", flush=True)  # fmt: skip
    meta = {"cpu": cpu_name(), "versions": versions(), "args": vars(args),
            "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")
    plot(results, args, out.with_suffix(".png"))
    print(f"{cpu_name()}; {meta['seconds']:.0f} s -> {out}, {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
