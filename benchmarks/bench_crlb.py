"""Time of `depth_crlb`: the Cramer-Rao bound of the spring at 20 depths, 256x256.

Target: under a minute for 20 depths at 256 x 256 with all four nuisance
parameters and the network-input bound (112 px). The baseline timed in the
same rounds is `render_scan` of the same 20 depths (one camera frame each),
so the ratio says what the derivatives (9 frames per depth, 3 passes through
the robot) and the Fisher matrices cost over plain rendering. Warm-up first,
then the median of ``--repeats`` timed runs of each, interleaved.

    python benchmarks/bench_crlb.py [--depths 20] [--repeats 3] [--image-size 112]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy
import torch

import microdepth
from microdepth.simulate import depth_crlb, render_scan

RESULTS = Path(__file__).resolve().parent / "results"


def _timed(fn: Callable[[], None]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--depths", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--image-size", type=int, default=112)
    parser.add_argument("--photons", type=float, default=300.0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--json", default=str(RESULTS / "bench_crlb.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    depths = np.linspace(-8.0, 8.0, args.depths)

    def bound() -> None:
        depth_crlb(
            "spring", depths, photons_per_pixel=args.photons, image_size=args.image_size,
            size=args.size,
        )  # fmt: skip

    def frames() -> None:
        render_scan("spring", depths, seed=0, size=args.size)

    bound()  # warm-up: compiled kernels, imagers, resize weights
    frames()
    t_bound, t_frames, loads = [], [], []
    for _ in range(args.repeats):
        loads.append(os.getloadavg()[0])
        t_bound.append(_timed(bound))
        t_frames.append(_timed(frames))
    meta = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": loads,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "microdepth": microdepth.__version__,
        "size": args.size,
        "image_size": args.image_size,
        "depths": args.depths,
        "photons_per_pixel": args.photons,
    }
    med_bound, med_frames = statistics.median(t_bound), statistics.median(t_frames)
    results = {
        "depth_crlb_s": t_bound,
        "render_scan_s": t_frames,
        "median_depth_crlb_s": med_bound,
        "median_render_scan_s": med_frames,
        "ratio_bound_over_render": med_bound / med_frames,
        "target_s": 60.0,
        "meets_target": med_bound < 60.0,
    }
    for key, value in meta.items():
        print(f"{key:>18}: {value}")
    print(
        f"{'depth_crlb':>18}: {med_bound:.2f} s median for {args.depths} depths "
        f"({', '.join(f'{t:.2f}' for t in t_bound)})"
    )
    print(f"{'render_scan':>18}: {med_frames:.2f} s median (the same depths, frames only)")
    print(f"{'ratio':>18}: {med_bound / med_frames:.1f}x; target < 60 s: {med_bound < 60.0}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
