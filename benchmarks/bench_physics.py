"""Speed of the physics branch against a straightforward per-cell OpenCV loop.

Both run in this process, on one core (affinity pinned where the OS allows,
torch and OpenCV at one thread), on the same 224x224 frames: the six real
frames after preprocessing, shifted and flipped into a batch. The loop is
what a user would write from the paper: per frame, localise the robot (blur,
Otsu, largest contour, box x1.2), cut the 52 cells, and compute the six
measures on each crop with OpenCV and NumPy.

Reports the median over several runs after a warm-up, the ratio, a
breakdown of the branch (with each step of the localisation timed alone, and
the speed the branch's compiled and OpenCV steps give with nothing between
them), and the machine and versions; writes the same to
``benchmarks/results/physics.json``.

    python benchmarks/bench_physics.py [--batch 256] [--repeats 7]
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

import cv2
import numpy as np
import torch

import microdepth
from microdepth.cost import cpu_name
from microdepth.io import read_frame
from microdepth.physics import extract_features, focus, locate_robots
from microdepth.physics.focus import as_float_frames, focus_features, focus_maps
from microdepth.physics.grids import _hysteresis, adaptive_cells, expand_box, grid_partition
from microdepth.physics.preprocess import (
    deviation_front_end,
    preprocess_frame,
    shrink,
    to_uint8,
    working_threshold,
)
from microdepth.samples import real_frame_paths


def make_frames(batch: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = [to_uint8(preprocess_frame(read_frame(p)).image) for p in real_frame_paths()]
    out = np.empty((batch, 224, 224), np.uint8)
    for k in range(batch):
        f = base[k % len(base)]
        f = np.roll(f, tuple(rng.integers(-12, 13, 2)), axis=(0, 1))
        out[k] = f[:, ::-1] if rng.random() < 0.5 else f
    return out


def paper_loop(frames: np.ndarray) -> np.ndarray:
    """Per frame, per cell, with OpenCV: the plain reading of the paper."""
    out = np.zeros((len(frames), 52, 6))
    for i, frame in enumerate(frames):
        blur = cv2.GaussianBlur(frame, (5, 5), 0)
        dev = cv2.absdiff(blur, np.full_like(blur, int(np.median(blur))))
        _, mask = cv2.threshold(dev, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if contours:
            c0, r0, w, h = cv2.boundingRect(max(contours, key=cv2.contourArea))
            box = expand_box((r0, c0, r0 + h, c0 + w), 1.2, frame.shape)
        else:
            box = (0, 0, *frame.shape)
        for k, (r0, c0, r1, c1) in enumerate(adaptive_cells(box, frame.shape)):
            cell = frame[r0:r1, c0:c1]
            if cell.size < 9:
                continue
            f = cell.astype(np.float64)
            hist = np.bincount(cell.ravel(), minlength=256) / cell.size
            hist = hist[hist > 0]
            log = cv2.Laplacian(cv2.GaussianBlur(f, (9, 9), 1.0), cv2.CV_64F)
            gx = cv2.Sobel(f, cv2.CV_64F, 1, 0, ksize=3)
            gy = cv2.Sobel(f, cv2.CV_64F, 0, 1, ksize=3)
            g2 = gx * gx + gy * gy
            out[i, k] = (
                -(hist * np.log2(hist)).sum(),
                np.abs(log).mean(),
                g2.mean(),
                ((f[:, 2:] - f[:, :-2]) ** 2).mean(),
                f.var(),
                np.sqrt(g2.max()),
            )
    return out


def localise_stages(frames: np.ndarray, repeats: int) -> dict[str, float]:
    """Seconds per frame of each step of `localise`, the function it calls for
    that step called alone on the step's inputs (computed beforehand), one
    frame after another: what localisation costs without the Python between
    its steps."""
    thr = [working_threshold(f)[0] for f in frames]
    small = [shrink(f, 2) for f in frames]
    masks = [_hysteresis(t, 0.4) for t in thr]
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))

    def close(m: np.ndarray) -> np.ndarray:
        return cv2.morphologyEx(
            m, cv2.MORPH_CLOSE, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0
        )

    closed = [close(m) for m in masks]
    otsu = cv2.THRESH_BINARY | cv2.THRESH_OTSU
    steps: dict[str, Callable[[], object]] = {
        "shrink": lambda: [shrink(f, 2) for f in frames],
        "front_end": lambda: [deviation_front_end(s, 0.75) for s in small],
        "otsu": lambda: [cv2.threshold(t.deviation, 0, 255, otsu) for t in thr],
        "hysteresis": lambda: [_hysteresis(t, 0.4) for t in thr],
        "closing": lambda: [close(m) for m in masks],
        "contours": lambda: [
            cv2.findContours(c, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE) for c in closed
        ],
    }
    return {name: timed(fn, repeats) / len(frames) for name, fn in steps.items()}


#: CPU seconds of this thread, per call of `timed`, by label (see `main`).
CPU_TIMES: dict[str, float] = {}


def timed(fn: Callable[[], object], repeats: int, label: str = "") -> float:
    """Median wall-clock seconds of ``fn`` after a warm-up; CPU seconds go to CPU_TIMES.

    On a shared machine wall-clock time includes waiting for the core; the
    thread's CPU time does not, so both are reported.
    """
    fn()  # warm-up
    runs, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.thread_time(), time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    if label:
        CPU_TIMES[label] = statistics.median(cpu)
    return statistics.median(runs)


def pin_one_core() -> str:
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned (no affinity control)"


def machine() -> dict[str, object]:
    return {
        "platform": platform.platform(),
        "cpu": cpu_name(),
        "logical_cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "microdepth": microdepth.__version__,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument(
        "--loop-frames", type=int, default=64, help="frames timed for the slow loop"
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "physics.json"))
    args = parser.parse_args()

    pinning = pin_one_core()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    frames = make_frames(args.batch)
    x = as_float_frames(torch.from_numpy(frames))

    load_before = os.getloadavg()[0]
    t_branch = timed(lambda: extract_features(frames, "adaptive"), args.repeats, "branch")
    t_branch_torch = timed(
        lambda: extract_features(frames, "adaptive", engine="torch"), args.repeats
    )
    n_single = min(32, args.batch)
    t_single = (
        timed(lambda: [extract_features(frames[k : k + 1]) for k in range(n_single)], args.repeats)
        / n_single
    )
    loop_frames = frames[: args.loop_frames]
    t_loop = timed(lambda: paper_loop(loop_frames), max(3, args.repeats // 2), "loop") / len(
        loop_frames
    )

    boxes, _ = locate_robots(x)
    part = grid_partition("adaptive", (224, 224), boxes)
    t_loc = timed(lambda: locate_robots(torch.from_numpy(frames)), args.repeats)
    t_part = timed(lambda: grid_partition("adaptive", (224, 224), boxes), args.repeats)
    ch = focus.CPU_CHUNK
    t_maps = timed(lambda: [focus_maps(x[k : k + ch]) for k in range(0, len(x), ch)], args.repeats)
    t_feat = timed(lambda: focus_features(frames, part, engine="fused"), args.repeats)
    t_feat_torch = timed(lambda: focus_features(frames, part, engine="torch"), args.repeats)
    t_steps = localise_stages(frames, args.repeats)

    fps_branch = args.batch / t_branch
    fps_loop = 1.0 / t_loop
    result = {
        "frames": "224x224 uint8, the six real frames preprocessed, shifted and flipped",
        "batch": args.batch,
        "repeats": args.repeats,
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
        "affinity": pinning,
        "engine": "fused",
        "branch_fps": round(fps_branch, 1),
        "branch_torch_engine_fps": round(args.batch / t_branch_torch, 1),
        "branch_single_frame_ms": round(t_single * 1e3, 3),
        "per_cell_loop_fps": round(fps_loop, 1),
        "ratio": round(fps_branch / fps_loop, 2),
        "cpu_time": {
            "branch_fps": round(args.batch / CPU_TIMES["branch"], 1),
            "per_cell_loop_fps": round(len(loop_frames) / CPU_TIMES["loop"], 1),
            "ratio": round(
                args.batch / CPU_TIMES["branch"] / (len(loop_frames) / CPU_TIMES["loop"]), 2
            ),
        },
        "load_average_1min": {
            "before": round(load_before, 2),
            "after": round(os.getloadavg()[0], 2),
        },
        "breakdown_us_per_frame": {
            "localise": round(t_loc / args.batch * 1e6, 1),
            "partition": round(t_part / args.batch * 1e6, 1),
            "pooled_features_fused": round(t_feat / args.batch * 1e6, 1),
            "torch_focus_maps": round(t_maps / args.batch * 1e6, 1),
            "torch_maps_and_pooling": round(t_feat_torch / args.batch * 1e6, 1),
        },
        # each step of localise alone, and with the fused features the sum: the
        # branch's speed without any Python between the compiled and OpenCV calls
        "localise_steps_us_per_frame": {k: round(v * 1e6, 1) for k, v in t_steps.items()},
        "steps_and_features_fps": round(1.0 / (sum(t_steps.values()) + t_feat / args.batch), 1),
        "machine": machine(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    print(
        f"\nphysics branch {fps_branch:,.0f} frames/s vs per-cell OpenCV loop "
        f"{fps_loop:,.0f} frames/s = {fps_branch / fps_loop:.1f}x  (one core, "
        f"torch threads {torch.get_num_threads()}, batch {args.batch}); "
        f"with the torch engine {args.batch / t_branch_torch:,.0f} frames/s; its compiled "
        f"and OpenCV steps alone, with nothing between them: "
        f"{result['steps_and_features_fps']:,.0f} frames/s"
    )


if __name__ == "__main__":
    main()
