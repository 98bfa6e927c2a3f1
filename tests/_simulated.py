"""A small simulated robot and a depth model trained on it, shared by the prediction tests.

The dumbbell at 0.4 scale (3.5 um across, about 64 px) in 96x96 frames,
from the default camera, renders fast. `trained_run` trains a Gaussian-head
``physics-cnn`` at 48x48 on 96 frames at depths in 1..5 um (one side of
focus, so the depth is a function of the blur alone) once per test
session and returns the run folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from microdepth.simulate import Camera, Microscope, Optics, Pose, Sample, create_robot, render_scan

ROBOT = create_robot("dumbbell", scale=0.4)
SIZE = 96
TRAINED_RANGE = (1.0, 5.0)


def frames(
    depths: Sequence[float] | np.ndarray, *, seed: int, pose: Pose | None = None, size: int = SIZE
) -> np.ndarray:
    """(Z, size, size) uint8 frames of the small dumbbell at ``depths`` (um)."""
    return render_scan(ROBOT, depths, seed=seed, size=size, pose=pose).images


def empty(seed: int, size: int = SIZE) -> np.ndarray:
    """A frame with no robot: the camera's shading, dust and noise only."""
    camera = Camera()
    rng = np.random.default_rng(seed)
    field = camera.illumination((size, size), rng)
    return camera.expose(np.ones((size, size), np.float32), field, rng)


def pair(depth: float, *, seed: int, offset_um: float = 3.0, size: int = 192) -> np.ndarray:
    """Two small dumbbells side by side, ``2 * offset_um`` apart, one turned by 90 degrees."""
    scope = Microscope(Optics.preset("fast"), size=size)
    left = scope.intensity(Sample(ROBOT, Pose(offset_um=(0.0, -offset_um))), [depth])[0]
    right = scope.intensity(
        Sample(ROBOT, Pose(rotation_deg=90, offset_um=(0.0, offset_um))), [depth]
    )
    camera = Camera()
    rng = np.random.default_rng(seed)
    field = camera.illumination((size, size), rng)
    # Weak objects apart from each other: the transmitted intensities multiply.
    return camera.expose(left * right[0], field, rng)


def trained_run(base: Path) -> Path:
    """Train (once per ``base``) and return the run folder."""
    import torch

    from microdepth.train import TrainConfig, train

    run = base / "small_dumbbell_run"
    if (run / "run.json").is_file() and '"finished": true' in (run / "run.json").read_text():
        return run
    data = base / "small_dumbbell_data"
    data.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    depths = np.sort(rng.uniform(*TRAINED_RANGE, 96))
    lines = []
    for k in range(4):  # four recordings: other camera patterns and noise
        scan = frames(depths[k::4], seed=10 + k)
        for j, (image, z) in enumerate(zip(scan, depths[k::4], strict=True)):
            name = f"s{k}_f{j:03d}.png"
            cv2.imwrite(str(data / name), image)
            lines.append(f"{name} {k} {z:.4f}")
    (data / "labels.txt").write_text("\n".join(lines) + "\n")
    torch.set_num_threads(2)
    cfg = TrainConfig(
        out=str(run),
        data=str(data),
        model="physics-cnn",
        head="gaussian",
        image_size=48,
        epochs=10,
        batch_size=16,
        preprocess=False,
        fractions=(0.7, 0.15, 0.15),
        device="cpu",
        progress=False,
    )
    train(cfg)
    return run
