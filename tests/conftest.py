"""Shared fixtures: a small depth model trained on the simulator, the CLI runner.

`small_model` trains a Gaussian-head ``physics-cnn`` at 64x64 px, once per
test session, on 160 simulated frames of a small dumbbell robot (0.4 scale,
about 64 px across in 96x96 frames, the default camera) at depths 1..7 um
(one side of focus), in four recordings with their own camera patterns and
noise; and measures its RMSE on 80 more frames from other recordings, so
that the tests that compare against it use a number no single frame decides.
"""

from __future__ import annotations

import argparse
import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from microdepth._errors import MicrodepthError
from microdepth.simulate import create_robot, render_scan

# Qt without a display, for the napari tests (set before anything imports Qt).
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


@dataclass(frozen=True)
class SmallModel:
    """A trained run and what it was trained on."""

    run: Path
    test_rmse_um: float
    depth_range_um: tuple[float, float]
    size: int
    robot_scale: float


#: The robot of `small_model`: name and scale.
SMALL_ROBOT = ("dumbbell", 0.4)


def _write_scan(folder: Path, depths: np.ndarray, seed: int, size: int) -> list[str]:
    scan = render_scan(create_robot(SMALL_ROBOT[0], scale=SMALL_ROBOT[1]), depths, seed=seed,
                       size=size)  # fmt: skip
    lines = []
    for j, (image, z) in enumerate(zip(scan.images, depths, strict=True)):
        name = f"s{seed}_f{j:03d}.png"
        cv2.imwrite(str(folder / name), image)
        lines.append(f"{name} {seed} {z:.4f}")
    return lines


@pytest.fixture(scope="session")
def small_model(tmp_path_factory: pytest.TempPathFactory) -> SmallModel:
    import torch

    from microdepth.predict import DepthEstimator
    from microdepth.train import TrainConfig, train

    base = tmp_path_factory.mktemp("small_model")
    size, lo, hi = 96, 1.0, 7.0
    data = base / "data"
    data.mkdir()
    rng = np.random.default_rng(0)
    depths = np.sort(rng.uniform(lo, hi, 160))
    lines = [line for k in range(4) for line in _write_scan(data, depths[k::4], 10 + k, size)]
    (data / "labels.txt").write_text("\n".join(lines) + "\n")
    torch.set_num_threads(2)
    cfg = {"out": str(base / "run"), "data": str(data), "model": "physics-cnn", "head": "gaussian"}
    cfg |= {"image_size": 64, "epochs": 5, "batch_size": 16, "preprocess": False}
    cfg |= {"fractions": (0.8, 0.1, 0.1), "device": "cpu", "progress": False}
    train(TrainConfig.from_dict(cfg))
    # held out: other recordings (camera seeds), depths drawn anew
    truth = np.sort(rng.uniform(lo + 0.25, hi - 0.25, 80))
    robot = create_robot(SMALL_ROBOT[0], scale=SMALL_ROBOT[1])
    scans = [render_scan(robot, truth[k::2], seed=50 + k, size=size).images for k in range(2)]
    frames = np.concatenate(scans)
    order = np.concatenate([truth[0::2], truth[1::2]])
    est = DepthEstimator.from_checkpoint(base / "run", device="cpu")
    pred = est.predict_batch(frames).depth_um
    rmse = float(np.sqrt(np.mean((pred - order) ** 2)))
    return SmallModel(base / "run", rmse, (lo, hi), size, SMALL_ROBOT[1])


@pytest.fixture(scope="session")
def run_cli() -> Callable[[str, list[str]], int]:
    """Run one sub-command the way ``microdepth.cli.main`` does: its exit status."""

    def run(module: str, argv: list[str]) -> int:
        mod = importlib.import_module(f"microdepth.cli.{module}")
        parser = argparse.ArgumentParser(prog="microdepth")
        mod.add_parser(parser.add_subparsers(dest="command", required=True))
        args = parser.parse_args(argv)
        try:
            return int(args.func(args))
        except MicrodepthError as exc:
            print(f"microdepth {args.command}: error: {exc}")
            return 2

    return run
