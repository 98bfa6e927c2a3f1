"""Figure of one focus-lock run on the simulated microscope: docs/figures/focus_lock.png.

Trains a small model (physics-cnn at 64 px, 160 simulated frames of a 0.4-scale
dumbbell at 1..7 um, 5 epochs), then runs the lock on and off for 200 frames at
20 frames/s with the robot drifting 1 um/s (and a 0.1 um/sqrt(s) random walk),
target depth 4 um. Usage: python docs/make_lock_figure.py [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from microdepth.live import CoreZStage, FocusLock, LockRow, lock
from microdepth.live.microscope import TIME_TAG, Drift, SimulatedMicroscope
from microdepth.live.sources import MMCoreSource
from microdepth.predict import DepthEstimator
from microdepth.simulate import create_robot, render_scan
from microdepth.train import TrainConfig, train

ROBOT = create_robot("dumbbell", scale=0.4)


def small_model(work: Path) -> Path:
    data = work / "data"
    data.mkdir(parents=True, exist_ok=True)
    depths = np.sort(np.random.default_rng(0).uniform(1.0, 7.0, 160))
    lines = []
    for k in range(4):
        images = render_scan(ROBOT, depths[k::4], seed=10 + k, size=96).images
        for j, (image, z) in enumerate(zip(images, depths[k::4], strict=True)):
            cv2.imwrite(str(data / f"s{k}_f{j:03d}.png"), image)
            lines.append(f"s{k}_f{j:03d}.png {k} {z:.4f}")
    (data / "labels.txt").write_text("\n".join(lines) + "\n")
    cfg = {"out": str(work / "run"), "data": str(data), "model": "physics-cnn", "head": "gaussian"}
    cfg |= {"image_size": 64, "epochs": 5, "batch_size": 16, "preprocess": False}
    cfg |= {"fractions": (0.8, 0.1, 0.1), "device": "cpu", "progress": False}
    train(TrainConfig.from_dict(cfg))
    return work / "run"


def run(
    est: DepthEstimator, enabled: bool
) -> tuple[np.ndarray, list[LockRow], SimulatedMicroscope]:
    drift = Drift(z_rate_um_s=1.0, z_walk_um=0.1, xy_walk_um=0.02)
    scope = SimulatedMicroscope(ROBOT, rng=np.random.default_rng(7), size=96, stage_um=4.0,
                                drift=drift, stage_limits_um=(-50.0, 50.0))  # fmt: skip
    core = scope.install()
    rows: list[LockRow] = []
    focus = FocusLock(CoreZStage(core), target_um=4.0, enabled=enabled)
    lock(MMCoreSource(core, time_tag=TIME_TAG), est, focus, on_row=rows.append, max_frames=200)
    return np.array([h.depth_um for h in scope.history[:200]]), rows, scope


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default=str(Path(__file__).parent / "figures"))
    args = parser.parse_args()
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        est = DepthEstimator.from_checkpoint(small_model(Path(tmp)), device="cpu")
        fig, axes = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
        for enabled, colour in ((True, "tab:blue"), (False, "tab:red")):
            truth, rows, scope = run(est, enabled)
            t = np.array([r.time_s for r in rows])
            label = "lock on" if enabled else "lock off"
            rms = float(np.sqrt(np.mean((truth - 4.0) ** 2)))
            axes[0].plot(
                t, truth, color=colour, label=f"{label}: true depth (RMS error {rms:.2f} um)"
            )
            axes[0].plot(t, [r.depth_um for r in rows], ".", ms=2, color=colour, alpha=0.5)
            axes[1].plot(t, [h.stage_um for h in scope.history[:200]], color=colour,
                         label=f"{label}: stage")  # fmt: skip
            axes[1].plot(t, [h.robot_z_um + 4.0 for h in scope.history[:200]], ":", color=colour,
                         label=f"{label}: robot z + target")  # fmt: skip
            print(f"{label}: RMS depth error {rms:.3f} um")
        axes[0].axhline(4.0, color="k", lw=0.8)
        axes[0].set_ylabel("depth (um)")
        axes[0].legend(fontsize=7)
        axes[1].set_ylabel("position (um)")
        axes[1].set_xlabel("time (s)")
        axes[1].legend(fontsize=7)
        fig.suptitle("Focus lock on the simulated microscope (drift 1 um/s, target 4 um)")
        out = Path(args.out) / "focus_lock.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=120)
        print(out)


if __name__ == "__main__":
    main()
