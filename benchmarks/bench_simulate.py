"""Frames per second of the simulator at 256x256, fast and hifi presets.

One scan = one pose of the spring robot at ``--frames`` depths (one pass
through the robot, then every depth from the same exit spectrum), camera
included. Warm-up first, then the median of ``--repeats`` timed scans.

    python benchmarks/bench_simulate.py [--frames 20] [--repeats 5] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np
import torch

import microdepth
from microdepth.simulate import render_scan


def bench(preset: str, frames: int, repeats: int, size: int, device: str) -> dict[str, float]:
    depths = np.linspace(-8.0, 8.0, frames)
    render_scan("spring", depths[:2], seed=0, size=size, preset=preset, device=device)
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        render_scan("spring", depths, seed=k, size=size, preset=preset, device=device)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"median_s_per_scan": med, "frames_per_s": frames / med, "frames_per_scan": frames}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="depths per scan")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    meta = {
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": args.device,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "microdepth": microdepth.__version__,
        "size": args.size,
    }
    results = {
        p: bench(p, args.frames, args.repeats, args.size, args.device) for p in ("fast", "hifi")
    }
    for key, value in meta.items():
        print(f"{key:>14}: {value}")
    for preset, r in results.items():
        print(
            f"{preset:>14}: {r['frames_per_s']:6.1f} frames/s "
            f"({r['median_s_per_scan']:.3f} s per scan of {r['frames_per_scan']} frames, median)"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "results": results}, fh, indent=1)


if __name__ == "__main__":
    main()
