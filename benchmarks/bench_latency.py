"""Single-frame latency: raw camera frame -> filtered depth, against a bare ResNet18.

One frame at a time, as in a control loop: the raw frame goes through
`microdepth.predict.DepthEstimator` (preprocessing: Wiener, threshold,
Canny, centroid, 256x256 ROI, resize; robot localisation; the physics
branch; the ResNet18 backbone; the fused head) and then the Kalman filter
(`microdepth.tracking.DepthKalman`). The reference is torchvision's own
``resnet18()`` on a ``(1, 3, S, S)`` tensor, timed in the same run and
interleaved with the pipeline, so both see the same machine load.

The estimator predicts with the model's inference form (batch norms folded
into the convolutions, max pools over channels-last memory, the faster
memory layout timed at start-up; `microdepth.models.inference_form`). So
that what the stages add can be told apart from what these changes save, a
second reference runs the bare ResNet18 through the same changes
(`microdepth.models.inference_network`, in the layout the estimator chose):
``bare_resnet18_inference``; and
``end_to_end_plain`` is the whole path with ``optimise=False`` (the model as
trained).

Raw frames: the camera's full 488x678 (rows x cols) uint8 frame, made from a
shipped real 256x256 ROI placed on a background with camera-like noise, and
the 256x256 ROI itself. Models are randomly initialised (the time does not
depend on the weights).

Per stage (timed separately on the same frames): ``preprocess``
(`DepthEstimator.prepare`), ``localise`` (`microdepth.physics.locate_robots`),
``physics`` (grid and focus features with normalisation, given the boxes),
``backbone`` (ResNet18 features), ``model`` (the whole network, given the
boxes; these three in the inference form the estimator runs), ``filter``
(one Kalman update); ``wiener`` is the part of
``preprocess`` spent in the Wiener filter (on the window around the robot
that a camera frame is cut to first, `microdepth.physics.preprocess.robot_window`),
``rest`` what the end-to-end time holds beyond preprocess + localise +
model + filter.
Medians of ``--repeats`` timed calls after ``--warmup``; wall-clock and the
process's CPU time (all threads) are reported, and the median and quartiles
of the round-by-round ratio of the end-to-end time to the bare network's
(the two run one after the other in each round), with the load average, the
machine and versions. Results go to ``benchmarks/results/latency.json``.

    python benchmarks/bench_latency.py [--sizes 224 112] [--repeats 50] [--threads 2]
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
import torchvision

import microdepth
from microdepth.cost import cpu_name
from microdepth.io import read_image, to_gray
from microdepth.models import create_model, inference_network
from microdepth.physics import locate_robots
from microdepth.physics.preprocess import grayscale, preprocess_frame, wiener
from microdepth.predict import DepthEstimator
from microdepth.samples import real_frame_paths
from microdepth.tracking import DepthKalman

CAMERA_SHAPE = (488, 678)


def camera_frame(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(488, 678) uint8 camera frame and its (256, 256) uint8 ROI, from a real frame."""
    rng = np.random.default_rng(seed)
    roi = (to_gray(read_image(real_frame_paths()[2])) * 255.0).round().astype(np.uint8)
    border = np.concatenate([roi[:8].ravel(), roi[-8:].ravel(), roi[:, :8].ravel()])
    level = float(np.median(border))
    frame = level + rng.normal(0.0, 2.0, CAMERA_SHAPE)
    rows = np.arange(CAMERA_SHAPE[0])[:, None]
    frame += 6.0 * (rows / CAMERA_SHAPE[0] - 0.5)  # illumination gradient
    r0, c0 = 97, 251  # off-centre, so the ROI crop has work to do
    frame[r0 : r0 + 256, c0 : c0 + 256] = roi
    return np.clip(frame, 0, 255).astype(np.uint8), roi


class Clock:
    """Median wall and CPU seconds of named calls."""

    def __init__(self) -> None:
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def run(self, name: str, fn: Callable[[], object]) -> object:
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        self.wall.setdefault(name, []).append(time.perf_counter() - t0)
        self.cpu.setdefault(name, []).append(time.process_time() - c0)
        return out

    def median_ms(self, name: str, cpu: bool = False) -> float:
        return statistics.median((self.cpu if cpu else self.wall)[name]) * 1e3

    def paired_ratios(self, name: str, base: str) -> list[float]:
        """Quartiles of ``name / base`` call by call: the two run one after the
        other in each round, so each ratio sees one machine speed."""
        ratios = [a / b for a, b in zip(self.wall[name], self.wall[base], strict=True)]
        return [round(q, 3) for q in statistics.quantiles(ratios, n=4)]

    def reset(self) -> None:
        self.wall.clear()
        self.cpu.clear()


def measure(size: int, frames: dict[str, np.ndarray], warmup: int, repeats: int) -> dict:
    torch.manual_seed(0)
    model = create_model("physics-resnet18", image_size=size).eval()
    meta = {"preprocess": {"enabled": True, "roi_size": 256, "image_size": size}}
    est = DepthEstimator(model, meta, device="cpu")
    plain = DepthEstimator(model, meta, device="cpu", optimise=False)
    net = est.inference_model
    bare = torchvision.models.resnet18().eval()
    # the same ResNet18 with the estimator's inference changes
    bare_folded = inference_network(bare, est.layout)
    bare_input = torch.rand(1, 3, size, size, generator=torch.Generator().manual_seed(0))
    kalman = DepthKalman(process_noise=10.0, measurement_sigma_um=0.3)
    clock = Clock()
    t_frame = [0.0]

    def end_to_end(frame: np.ndarray, est: DepthEstimator = est) -> tuple[float, float]:
        depth = est.predict_detailed([frame])[0].depth_um
        t_frame[0] += 0.05
        return kalman.update(depth, None, t_frame[0])

    def bare_resnet() -> torch.Tensor:
        with torch.inference_mode():
            return bare(bare_input)

    def bare_inference() -> torch.Tensor:
        with torch.inference_mode():
            return bare_folded(bare_input)

    result: dict[str, object] = {"image_size": size, "layout": est.layout}
    for kind, frame in frames.items():
        image, _ = est.prepare(frame)
        gray = grayscale(frame)
        window = preprocess_frame(frame, roi_size=256, out_size=size).window
        if window is not None:  # the Wiener filter runs on the window only
            gray = gray[window[0] : window[2], window[1] : window[3]]
        x = torch.from_numpy(image)[None, None]
        boxes, found = locate_robots(x[:, 0])

        def physics(x: torch.Tensor = x, boxes: torch.Tensor = boxes) -> torch.Tensor:
            with torch.inference_mode():
                return net.physics(x, boxes)

        def backbone(x: torch.Tensor = x) -> torch.Tensor:
            with torch.inference_mode():
                return net.backbone.forward_features(x)

        def model_only(x: torch.Tensor = x, boxes: torch.Tensor = boxes) -> torch.Tensor:
            with torch.inference_mode():
                return net(x, boxes)

        stages: dict[str, Callable[[], object]] = {
            "end_to_end": lambda frame=frame: end_to_end(frame),
            "bare_resnet18": bare_resnet,
            "bare_resnet18_inference": bare_inference,
            "end_to_end_plain": lambda frame=frame: end_to_end(frame, plain),
            "preprocess": lambda frame=frame: est.prepare(frame),
            "wiener": lambda gray=gray: wiener(gray),
            "localise": lambda x=x: locate_robots(x[:, 0]),
            "physics": physics,
            "backbone": backbone,
            "model": model_only,
            "filter": lambda: kalman.update(1.0, 0.3, t_frame[0] + 1e-3),
        }
        for _ in range(warmup):
            for fn in stages.values():
                fn()
        clock.reset()
        for _ in range(repeats):  # interleaved: every stage sees the same load
            for name, fn in stages.items():
                clock.run(name, fn)
        wall = {name: round(clock.median_ms(name), 3) for name in stages}
        cpu = {name: round(clock.median_ms(name, cpu=True), 3) for name in stages}
        # what the stages do not cover: conversions, the head, bookkeeping
        parts = ("preprocess", "localise", "model", "filter")
        wall["rest"] = round(wall["end_to_end"] - sum(wall[k] for k in parts), 3)
        result[kind] = {
            "frame_shape": list(frame.shape),
            "window": None if window is None else list(window),
            "robot_found": bool(found[0]),
            "ms": wall,
            "cpu_ms": cpu,
            "ratio": round(wall["end_to_end"] / wall["bare_resnet18"], 3),
            # the median of the round-by-round ratios, with its quartiles
            "ratio_paired_quartiles": clock.paired_ratios("end_to_end", "bare_resnet18"),
            "ratio_cpu": round(cpu["end_to_end"] / cpu["bare_resnet18"], 3),
            # against the bare network with the same folding and layout: what the stages add
            "ratio_inference": round(wall["end_to_end"] / wall["bare_resnet18_inference"], 3),
            "ratio_inference_paired_quartiles": clock.paired_ratios(
                "end_to_end", "bare_resnet18_inference"
            ),
            "ratio_plain": round(wall["end_to_end_plain"] / wall["bare_resnet18"], 3),
            "ratio_plain_paired_quartiles": clock.paired_ratios(
                "end_to_end_plain", "bare_resnet18"
            ),
            "inference_over_bare": round(
                wall["bare_resnet18_inference"] / wall["bare_resnet18"], 3
            ),
            "added_ms": round(wall["end_to_end"] - wall["bare_resnet18"], 3),
            # the same network twice: how far apart two equal timings land here
            "backbone_over_bare_inference": round(
                wall["backbone"] / wall["bare_resnet18_inference"], 3
            ),
        }
    return result


def machine() -> dict[str, object]:
    return {
        "platform": platform.platform(),
        "cpu": cpu_name(),
        "logical_cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "microdepth": microdepth.__version__,
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[224, 112])
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "latency.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    camera, roi = camera_frame()
    frames = {"camera_488x678": camera, "roi_256x256": roi}
    load_before = os.getloadavg()
    results = [measure(s, frames, args.warmup, args.repeats) for s in args.sizes]
    load_after = os.getloadavg()
    report = {
        "what": "batch-1 latency, raw uint8 frame -> filtered depth, physics-resnet18 vs "
        "torchvision resnet18, FP32 CPU, medians",
        "repeats": args.repeats,
        "target_ratio": 1.15,
        "load_average_1_5_15min": {
            "before": [round(v, 2) for v in load_before],
            "after": [round(v, 2) for v in load_after],
        },
        "results": results,
        "machine": machine(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    print()
    for res in results:
        for kind in frames:
            r = res[kind]
            ms = r["ms"]
            print(
                f"{res['image_size']}px {kind}: end-to-end {ms['end_to_end']:.1f} ms vs bare "
                f"resnet18 {ms['bare_resnet18']:.1f} ms = {r['ratio']:.2f}x (round by round "
                f"{r['ratio_paired_quartiles'][1]:.2f}x, quartiles "
                f"{r['ratio_paired_quartiles'][0]:.2f}-{r['ratio_paired_quartiles'][2]:.2f}; "
                f"CPU time {r['ratio_cpu']:.2f}x); against the same ResNet18 folded, "
                f"{res['layout']} ({ms['bare_resnet18_inference']:.1f} ms): "
                f"{r['ratio_inference']:.2f}x (round by round "
                f"{r['ratio_inference_paired_quartiles'][1]:.2f}x); with optimise=False "
                f"{ms['end_to_end_plain']:.1f} ms = {r['ratio_plain']:.2f}x (round by round "
                f"{r['ratio_plain_paired_quartiles'][1]:.2f}x); preprocess "
                f"{ms['preprocess']:.1f} (Wiener "
                f"{ms['wiener']:.1f}), localise "
                f"{ms['localise']:.1f}, physics {ms['physics']:.1f}, backbone "
                f"{ms['backbone']:.1f}, filter {ms['filter'] * 1e3:.0f} us"
            )
    print(
        f"load average {load_before[0]:.2f} -> {load_after[0]:.2f}, "
        f"{torch.get_num_threads()} torch threads, {os.cpu_count()} logical CPUs"
    )


if __name__ == "__main__":
    main()
