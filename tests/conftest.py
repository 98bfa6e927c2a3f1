"""Shared test fixtures, in blocks; test modules take them as arguments.

`small_model` trains a Gaussian-head ``physics-cnn`` at 64x64 px, once per
test session, on 160 simulated frames of a small dumbbell robot (0.4 scale,
about 64 px across in 96x96 frames, the default camera) at depths 1..7 um
(one side of focus), in four recordings with their own camera patterns and
noise; and measures its RMSE on 80 more frames from other recordings, so
that the tests that compare against it use a number no single frame decides.
`run_cli` runs a sub-command. The blocks below them give blur-vs-depth
datasets, tiny training configs, trained-looking batch norms, a constructed
robot frame, and a smaller simulated robot with a model trained on it
(`sim_robot`, `sim_run`).

``MICRODEPTH_TEST_THREADS=n`` runs the session on n torch threads: set at the
start, and taken by the fixtures and tests that choose a thread count for speed
(`threads_for`) in place of their own; the tests that compare thread counts
keep theirs. CI runs the ``numerics`` tests a second time with 1 (docs/testing.md).
"""

from __future__ import annotations

import argparse
import importlib
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from microdepth._errors import MicrodepthError
from microdepth.simulate import Camera, Microscope, Optics, Pose, Sample, create_robot, render_scan
from microdepth.train import TrainConfig, train

# Qt without a display, for the napari tests (set before anything imports Qt).
os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

#: Environment variable: torch threads for the whole test session.
THREADS_ENV = "MICRODEPTH_TEST_THREADS"


def _env_threads() -> int | None:
    """``MICRODEPTH_TEST_THREADS`` as a thread count, None when unset or empty."""
    text = os.environ.get(THREADS_ENV, "").strip()
    if not text:
        return None
    if not text.isdigit() or int(text) < 1:
        raise pytest.UsageError(f"{THREADS_ENV}={text!r}: expected an integer >= 1")
    return int(text)


def threads_for(default: int) -> int:
    """The torch thread count for a test or fixture that would use ``default``:
    ``MICRODEPTH_TEST_THREADS`` where it is set."""
    env = _env_threads()
    return default if env is None else env


def pytest_configure(config: pytest.Config) -> None:
    env = _env_threads()
    if env is not None:
        torch.set_num_threads(env)


def pytest_report_header(config: pytest.Config) -> str:
    return f"torch threads: {torch.get_num_threads()} ({THREADS_ENV}={os.environ.get(THREADS_ENV)})"


# ---------------------------------------------------------------------------
# the small model, the command line
# ---------------------------------------------------------------------------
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
    torch.set_num_threads(threads_for(2))
    cfg = {"out": str(base / "run"), "data": str(data), "model": "physics-cnn", "head": "gaussian"}
    cfg |= {"recipe": "paper"}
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


# ---------------------------------------------------------------------------
# blur datasets, tiny training configs, trained-looking batch norms, a
# constructed robot frame
# ---------------------------------------------------------------------------
def _make_blur_dataset(folder: Path, n: int = 96, size: int = 64, seed: int = 0) -> np.ndarray:
    """Write an OTMR-layout folder of a ring target whose blur grows with depth.

    The Gaussian blur sigma is 0.4 + 0.35 z px for depths z uniform in
    [0, 10] um, so sharpness alone determines the depth. Returns the depths.
    """
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    depths = rng.uniform(0.0, 10.0, n)
    rows, cols = np.mgrid[:size, :size]
    lines = []
    for i, z in enumerate(depths):
        r0, c0 = size / 2 + rng.uniform(-4, 4, 2)
        radius = np.hypot(rows - r0, cols - c0)
        target = np.full((size, size), 200.0)
        target[(radius > size * 0.12) & (radius < size * 0.22)] = 60.0
        target[(np.abs(rows - r0) < 1.5) & (radius < size * 0.12)] = 90.0
        image = cv2.GaussianBlur(target, (0, 0), 0.4 + 0.35 * z)
        image += rng.normal(0.0, 2.0, image.shape)
        name = f"frame_{i:04d}.png"
        cv2.imwrite(str(folder / name), np.clip(image, 0, 255).astype(np.uint8))
        lines.append(f"{name} 0 {z:.4f}")
    (folder / "labels.txt").write_text("\n".join(lines) + "\n")
    return depths


@pytest.fixture(scope="session")
def make_blur_dataset() -> Callable[..., np.ndarray]:
    """``make_blur_dataset(folder, n=96, size=64, seed=0)``: a blur-vs-depth dataset
    written to ``folder``; returns its depths."""
    return _make_blur_dataset


@pytest.fixture(scope="session")
def blur_data(
    tmp_path_factory: pytest.TempPathFactory, make_blur_dataset: Callable[..., np.ndarray]
) -> Path:
    """72 frames of 48 px written by ``make_blur_dataset`` (depths 0-10 um)."""
    folder = tmp_path_factory.mktemp("blur") / "data"
    make_blur_dataset(folder, n=72, size=48)
    return folder


def _tiny_config(data: Path, out: Path, **kw: object) -> TrainConfig:
    values: dict[str, object] = {
        "out": str(out),
        "data": str(data),
        "recipe": "paper",
        "model": "cnn",
        "image_size": 32,
        "epochs": 2,
        "batch_size": 8,
        "preprocess": False,
        "fractions": (0.6, 0.2, 0.2),
        "device": "cpu",
        "progress": False,
    }
    values.update(kw)
    return TrainConfig.from_dict(values)


@pytest.fixture(scope="session")
def tiny_config() -> Callable[..., TrainConfig]:
    """``tiny_config(data, out, **changes)``: a CPU training config that runs in seconds
    (a 32 px ``cnn``, 2 epochs, batch 8, no preprocessing)."""
    return _tiny_config


@pytest.fixture
def interrupt_at_step(
    monkeypatch: pytest.MonkeyPatch,
) -> Callable[[type[torch.optim.Optimizer], int], AbstractContextManager[None]]:
    """``with interrupt_at_step(torch.optim.Adam, 9): ...``: the 9th ``step`` of that
    optimizer class raises KeyboardInterrupt (as Ctrl-C would); the real ``step`` is
    back after the block."""

    @contextmanager
    def interrupted(optimizer: type[torch.optim.Optimizer], at: int) -> Iterator[None]:
        calls = {"n": 0}
        real_step: Callable[..., object] = optimizer.step

        def step_then_interrupt(self: torch.optim.Optimizer, *a: object, **k: object) -> object:
            calls["n"] += 1
            if calls["n"] == at:
                raise KeyboardInterrupt
            return real_step(self, *a, **k)

        monkeypatch.setattr(optimizer, "step", step_then_interrupt)
        try:
            yield
        finally:
            monkeypatch.setattr(optimizer, "step", real_step)

    return interrupted


def _trained_like(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))
    return model.eval()


@pytest.fixture(scope="session")
def trained_like() -> Callable[..., torch.nn.Module]:
    """``trained_like(model, seed=0)``: give every batch norm running statistics and an
    affine map away from the identity, as training leaves them, so that folding them
    has something to fold; returns the model in eval mode."""
    return _trained_like


def _synthetic_robot(
    shape: tuple[int, int], centre: tuple[int, int], radius: int, seed: int = 0
) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows, cols = np.indices(shape)
    rr = np.hypot(rows - centre[0], cols - centre[1])
    img = 80.0 + np.linspace(-4, 4, shape[0])[:, None]
    img = img - 45.0 * ((rr < radius) & (rr > radius / 3)) + 90.0 * (rr <= radius / 3)
    img += rng.normal(0, 1.2, shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="session")
def synthetic_robot() -> Callable[..., np.ndarray]:
    """``synthetic_robot(shape, centre, radius, seed=0)``: a uint8 frame of a transparent
    'ball' (dark halo, bright core) on a shaded, noisy background."""
    return _synthetic_robot


# ---------------------------------------------------------------------------
# a small simulated robot, and a Gaussian-head model trained on it
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SimulatedRobot:
    """The dumbbell at 0.4 scale (3.5 um across, about 64 px) in ``size`` x ``size``
    frames from the default camera, which renders fast."""

    size: int = 96
    #: Depths, um, of the frames `sim_run` is trained on (one side of focus, so the
    #: depth is a function of the blur alone).
    trained_range: tuple[float, float] = (1.0, 5.0)

    @property
    def robot(self) -> object:
        return create_robot("dumbbell", scale=0.4)

    def frames(
        self,
        depths: Sequence[float] | np.ndarray,
        *,
        seed: int,
        pose: Pose | None = None,
        size: int | None = None,
    ) -> np.ndarray:
        """(Z, size, size) uint8 frames of the robot at ``depths`` (um)."""
        side = self.size if size is None else size
        return render_scan(self.robot, depths, seed=seed, size=side, pose=pose).images

    def empty(self, seed: int, size: int | None = None) -> np.ndarray:
        """A frame with no robot: the camera's shading, dust and noise only."""
        side = self.size if size is None else size
        camera = Camera()
        rng = np.random.default_rng(seed)
        field = camera.illumination((side, side), rng)
        return camera.expose(np.ones((side, side), np.float32), field, rng)

    def pair(
        self, depth: float, *, seed: int, offset_um: float = 3.0, size: int = 192
    ) -> np.ndarray:
        """Two robots side by side, ``2 * offset_um`` apart, one turned by 90 degrees."""
        robot = self.robot
        scope = Microscope(Optics.preset("fast"), size=size)
        left = scope.intensity(Sample(robot, Pose(offset_um=(0.0, -offset_um))), [depth])[0]
        right = scope.intensity(
            Sample(robot, Pose(rotation_deg=90, offset_um=(0.0, offset_um))), [depth]
        )
        camera = Camera()
        rng = np.random.default_rng(seed)
        field = camera.illumination((size, size), rng)
        # Weak objects apart from each other: the transmitted intensities multiply.
        return camera.expose(left * right[0], field, rng)


@pytest.fixture(scope="session")
def sim_robot() -> SimulatedRobot:
    """The small simulated dumbbell (`SimulatedRobot`)."""
    return SimulatedRobot()


@pytest.fixture(scope="session")
def sim_run(tmp_path_factory: pytest.TempPathFactory, sim_robot: SimulatedRobot) -> Path:
    """Run folder of a Gaussian-head ``physics-cnn`` at 48x48 trained once per session
    on 96 frames of `sim_robot` in its trained range, in four recordings (their own
    camera patterns and noise)."""
    base = tmp_path_factory.mktemp("sim_run")
    data = base / "data"
    data.mkdir()
    rng = np.random.default_rng(0)
    depths = np.sort(rng.uniform(*sim_robot.trained_range, 96))
    lines = []
    for k in range(4):
        scan = sim_robot.frames(depths[k::4], seed=10 + k)
        for j, (image, z) in enumerate(zip(scan, depths[k::4], strict=True)):
            name = f"s{k}_f{j:03d}.png"
            cv2.imwrite(str(data / name), image)
            lines.append(f"{name} {k} {z:.4f}")
    (data / "labels.txt").write_text("\n".join(lines) + "\n")
    torch.set_num_threads(threads_for(2))
    cfg = TrainConfig(
        out=str(base / "run"),
        data=str(data),
        recipe="paper",
        model="physics-cnn",
        head="gaussian",
        gaussian_loss="nll",  # the tests' figures (tracking's gain among them) were set on it
        image_size=48,
        epochs=10,
        batch_size=16,
        preprocess=False,
        fractions=(0.7, 0.15, 0.15),
        device="cpu",
        progress=False,
    )
    train(cfg)
    return base / "run"
