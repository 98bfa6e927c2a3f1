"""`run_demo`: the default training on simulated frames, judged on other simulated frames.

The demo trains the default CPU model (the ``accurate`` recipe's
resnet-small, here at 64 px to fit its few minutes) on z-scans of one simulated robot, then
measures it on z-scans of the same robot under other poses and optics
(another simulation seed, so no held-out frame shares a scan with a
training frame), draws the predicted against the true depth, and predicts
the six shipped real frames. `DemoSettings` sizes it to about three minutes
on two quiet CPU cores. The training budget is a number of epochs, not a
time, so the result does not depend on what else the machine runs (only
the time does).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from microdepth.evaluate import evaluate
from microdepth.io import write_csv
from microdepth.physics import feature_names, features_for_files
from microdepth.predict import DepthEstimator, predict_files
from microdepth.report import evaluation_figures, grid_overlay_for_file
from microdepth.samples import real_frame_paths
from microdepth.simulate import simulate_dataset
from microdepth.train import TrainConfig, train

__all__ = ["DemoResult", "DemoSettings", "run_demo"]


@dataclass(frozen=True)
class DemoSettings:
    """The size of the demo.

    Attributes
    ----------
    robot : str
        Simulated robot (`microdepth.simulate.list_robots`).
    n_train, n_heldout : int
        Frames simulated for training (90 % train, 10 % validation) and for
        the held-out measurement.
    frames_per_scan : int
        Frames per simulated z-scan (pose); fewer per scan, more poses.
    image_size : int
        Network input side, px.
    train_seed, heldout_seed : int
        Simulation seeds: each draws its own poses, optics and camera.
    epochs : int
        Training budget, in epochs of ``0.9 * n_train / 16`` steps (batch 16);
        the learning-rate schedule spans them. 80 epochs (1440 steps) are
        about 2 min at the 10.8 steps/s of one torch thread measured by
        ``benchmarks/bench_threads.py`` at load 3-4 on two cores.
    """

    robot: str = "spring"
    n_train: int = 320
    n_heldout: int = 80
    frames_per_scan: int = 4
    image_size: int = 64
    train_seed: int = 0
    heldout_seed: int = 1
    epochs: int = 80


@dataclass
class DemoResult:
    """What `run_demo` wrote: name -> path, the held-out R^2 and notes worth printing."""

    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    heldout_r2: float = float("nan")
    heldout_mse: float = float("nan")


def _real_frames(out: Path, result: DemoResult, progress: bool) -> None:
    """Physics features (``features.csv``) and grid overlays of the six real frames."""
    frames = real_frame_paths()
    table = features_for_files(frames, "adaptive", progress=progress)
    rows = (
        [p.name, *(float(v) for v in f.ravel())]
        for p, f in zip(table.files, table.features, strict=True)
    )
    result.files["features"] = write_csv(
        out / "features.csv", ["file", *feature_names("adaptive")], rows
    )
    for p in frames:
        path, found = grid_overlay_for_file(p, out / "overlays" / f"{p.stem}_grid.png")
        result.files[f"overlay:{p.stem}"] = path
        if not found:
            result.notes.append(f"{p.name}: no robot found")


def run_demo(
    out_dir: str | os.PathLike[str],
    *,
    progress: bool = True,
    settings: DemoSettings | None = None,
    threads: int | None = None,
) -> DemoResult:
    """Train the default CPU model on simulated frames and measure it on held-out ones.

    Writes, under ``out_dir``: ``data/train`` and ``data/heldout`` (the
    simulated frames), ``train/`` (the run, `microdepth.train.train` with
    the ``accurate`` recipe for ``settings.epochs``),
    ``heldout/pred_vs_true.png`` and ``heldout/evaluation.json`` (every
    held-out frame), ``real_depths.csv`` (the six shipped real frames
    predicted, with their status), ``features.csv`` and ``overlays/`` (the
    real frames' physics features and grids).

    Parameters
    ----------
    out_dir : path
    progress : bool
    settings : DemoSettings, optional
    threads : int, optional
        CPU threads of torch for the whole demo (`TrainConfig.threads`);
        None leaves the process's setting.
    """
    s = settings or DemoSettings()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out)
    data = {}
    for name, n, seed in (
        ("train", s.n_train, s.train_seed),
        ("heldout", s.n_heldout, s.heldout_seed),
    ):
        data[name] = out / "data" / name
        if not (data[name] / "labels.txt").is_file():
            simulate_dataset(
                data[name], robot=s.robot, n=n, seed=seed, frames_per_scan=s.frames_per_scan,
                progress=progress,
            )  # fmt: skip
    cfg = TrainConfig(
        out=str(out / "train"),
        data=str(data["train"]),
        device="cpu",
        image_size=s.image_size,
        epochs=s.epochs,
        threads=threads,
        fractions=(0.9, 0.1, 0.0),
        resume=False,
        progress=progress,
    )
    run = train(cfg)
    result.files["checkpoint"] = run.checkpoint
    ev = evaluate(run.checkpoint, data["heldout"], out_dir=out / "heldout", bound=False)
    result.heldout_r2, result.heldout_mse = float(ev.metrics["r2"]), float(ev.metrics["mse"])
    for p in evaluation_figures(ev):
        result.files[p.stem] = p
    result.notes.append(
        f"held-out frames (seed {s.heldout_seed}, n={len(ev.true)}): "
        f"MSE {result.heldout_mse:.3f} um^2, R^2 {result.heldout_r2:.4f}"
    )
    estimator = DepthEstimator.from_checkpoint(run.checkpoint, device="cpu")
    table = predict_files(estimator, real_frame_paths())
    result.files["real_depths"] = table.write_csv(out / "real_depths.csv")
    _real_frames(out, result, progress)
    return result
