"""Experiments: the paper's Table I, grid ablation and data-size study, and the demo.

`reproduce` takes a `ReproduceConfig` (built from a preset, `ReproduceConfig.preset`)
and runs, on three simulated robots or on the user's own recordings:

1. **Table I**: every method of ``methods`` on every robot, for each split
   (``random``, the OTMR protocol, and ``blocked``, whole scans on one side)
   and each seed; MSE and R^2 on the test split (mean and spread over the
   seeds), parameters, GFLOPs and throughput.
2. **Grid ablation** (Fig. 5): the fused model on the first robot with the
   uniform 2x2, 4x4, 6x6, 8x8 grids and the adaptive grid.
3. **Training-data size** (Fig. 6): the fused model and its plain backbone on
   the first robot, trained on nested 100/80/60/40/20 % subsets of the
   training split (same validation and test frames).
4. **Focus-measure diagnostics**: how each of the six measures varies with
   depth z and with |z| on each robot (what the physics branch can know).

Every training run is one `microdepth.train.train` call with its own run
folder under ``<out>/runs``; its test predictions are written next to it
(``predictions.csv``) by `microdepth.evaluate.evaluate`. A run whose folder
already holds ``predictions.csv`` and a finished ``run.json`` is not trained
again, and an interrupted one resumes after its last finished epoch, so
running the same command again continues where it stopped. Runs shared by
several studies (the fused model with the adaptive grid on 100 % of robot 1
is in all three) are trained once.

The outputs (``<out>``): ``report.md``; ``table1.csv``, ``ablation.csv``,
``datasize.csv``, ``runs.csv`` (one row per run), ``predictions.csv`` (every
test prediction of every run), ``cost.csv``, ``focus_correlation.csv``;
figures under ``figures/``; ``config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from microdepth._errors import ConfigError, InputError
from microdepth.io import atomic_write_text, write_csv
from microdepth.physics import feature_names, features_for_files
from microdepth.report import grid_overlay_for_file
from microdepth.samples import real_frame_paths

__all__ = [
    "PRESETS",
    "DemoResult",
    "ReproduceConfig",
    "ReproduceResult",
    "RunSpec",
    "plan_runs",
    "reproduce",
    "run_demo",
]

#: Robots simulated when no ``data`` is given; the first is "robot 1".
SIM_ROBOTS = ("spring", "cross4", "dumbbell")
#: The methods of Table I, then the extra rows.
TABLE_METHODS = (
    "cnn",
    "resnet18",
    "resnet50",
    "physics-resnet50",
    "physics-only",
    "physics-resnet18",
)
ABLATION_GRIDS = ("uniform:2", "uniform:4", "uniform:6", "uniform:8", "adaptive")
DATASIZE_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.2)
PHYSICS_MEASURES = ("entropy", "log", "tenengrad", "brenner", "gray_variance", "max_gradient")

PREDICTION_COLUMNS = ("index", "file", "scan", "true_um", "predicted_um")
#: Ridge penalties tried by the physics-feature probe (on standardised features).
PROBE_PENALTIES = (0.1, 1.0, 10.0, 100.0, 1000.0)


@dataclass
class ReproduceConfig:
    """Everything that defines a reproduction of the paper's experiments.

    Attributes
    ----------
    preset : str
        Name of the preset the config was built from (recorded in the report).
    out : str
        Output folder.
    data : tuple of str
        Dataset paths (`microdepth.io.read_dataset`), one per robot, in table
        order; empty: simulate ``robots``.
    robots : tuple of str
        Simulated robots (`microdepth.simulate.list_robots`) when ``data`` is empty.
    frames_per_robot, frames_per_scan, sim_size, z_range, sim_seed
        Simulated datasets: frames per robot, frames per pose (a scan),
        frame side, depth range (um) and seed.
    image_size, epochs, batch_size, lr, weights
        Training recipe for every run (`microdepth.train.TrainConfig`).
    fractions : (train, val, test)
        Split shares, for both split methods.
    splits : tuple of str
        ``"random"`` and/or ``"blocked"``.
    methods : tuple of str
        Table I rows (`microdepth.models.create_model` names).
    seeds : tuple of int
        Seeds of every Table I cell (split, initialisation, shuffling).
    method_seeds : dict
        Per-method override of ``seeds`` (fewer for expensive rows).
    method_robots : dict
        Per-method number of robots it runs on (the first N); default all.
    ablation_model, ablation_grids, ablation_seeds, ablation_splits
        Grid ablation on robot 1; empty grids skip it.
    datasize_methods, datasize_fractions, datasize_seeds, datasize_splits
        Data-size study on robot 1; empty methods skip it.
    cost_batch_size, cost_repeats
        Throughput measurement (frames per batch, timed batches).
    probe_sizes : tuple of int
        Input sides at which the physics-feature probe runs; empty: the
        training side and the paper's 224 px.
    device : {"auto", "cpu", "cuda"}
    jobs : int
        Training runs in parallel, each in its own process (CPU): on a
        machine with few cores, several one-thread runs keep the cores busier
        than one run whose small convolutions are split over all of them.
    threads : int
        Torch threads per training run; 0: all cores divided by ``jobs``
        (the torch default when ``jobs`` is 1).
    keep_checkpoints : bool
        Keep each run's ``last.safetensors`` (resume state with the optimizer)
        after it finished; the best model (``model.safetensors``) is always kept.
    progress : bool
        Progress bars.
    """

    preset: str = "quick"
    out: str = "runs/reproduce"
    data: tuple[str, ...] = ()
    robots: tuple[str, ...] = SIM_ROBOTS
    frames_per_robot: int = 300
    frames_per_scan: int = 10
    sim_size: int = 256
    z_range: tuple[float, float] = (-8.0, 8.0)
    sim_seed: int = 0
    image_size: int = 64
    epochs: int = 6
    batch_size: int = 16
    lr: float = 1e-3
    weights: str = "none"
    fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)
    splits: tuple[str, ...] = ("random", "blocked")
    methods: tuple[str, ...] = TABLE_METHODS
    seeds: tuple[int, ...] = (0, 1, 2)
    method_seeds: dict[str, tuple[int, ...]] = field(default_factory=dict)
    method_robots: dict[str, int] = field(default_factory=dict)
    ablation_model: str = "physics-resnet50"
    ablation_grids: tuple[str, ...] = ABLATION_GRIDS
    ablation_seeds: tuple[int, ...] = (0, 1, 2)
    ablation_splits: tuple[str, ...] = ("random",)
    datasize_methods: tuple[str, ...] = ("physics-resnet50", "resnet50")
    datasize_fractions: tuple[float, ...] = DATASIZE_FRACTIONS
    datasize_seeds: tuple[int, ...] = (0, 1, 2)
    datasize_splits: tuple[str, ...] = ("random",)
    cost_batch_size: int = 128
    cost_repeats: int = 5
    probe_sizes: tuple[int, ...] = ()
    device: str = "auto"
    jobs: int = 1
    threads: int = 0
    keep_checkpoints: bool = True
    progress: bool = True

    @classmethod
    def preset_config(cls, name: str, **overrides: Any) -> ReproduceConfig:
        """The config of a named preset (`PRESETS`), with options replaced by ``overrides``.

        Raises
        ------
        ConfigError
            Unknown preset or option.
        """
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        values = {**PRESETS[name], "preset": name, **overrides}
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(values) - names)
        if bad:
            raise ConfigError(f"unknown reproduce option(s) {bad}; valid: {sorted(names)}")
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Raise `ConfigError` naming the first option out of range."""
        from microdepth.grids import parse_grid
        from microdepth.models import resolve_model_name

        for m in (*self.methods, *self.datasize_methods, self.ablation_model):
            resolve_model_name(m)
        for g in self.ablation_grids:
            parse_grid(g)
        for s in (*self.splits, *self.ablation_splits, *self.datasize_splits):
            if s not in ("random", "blocked"):
                raise ConfigError(f"split must be 'random' or 'blocked', got {s!r}")
        for f in self.datasize_fractions:
            if not 0 < f <= 1:
                raise ConfigError(f"datasize_fractions must lie in (0, 1], got {f!r}")
        checks = [
            (len(self.splits) >= 1, "splits", "at least one split"),
            (len(self.seeds) >= 1, "seeds", "at least one seed"),
            (self.frames_per_robot >= 8, "frames_per_robot", "at least 8"),
            (self.frames_per_scan >= 1, "frames_per_scan", "at least 1"),
            (self.epochs >= 1, "epochs", "at least 1"),
            (self.cost_batch_size >= 1, "cost_batch_size", "at least 1"),
            (self.cost_repeats >= 1, "cost_repeats", "at least 1"),
            (self.jobs >= 1, "jobs", "at least 1"),
            (self.threads >= 0, "threads", "0 (automatic) or more"),
            (self.z_range[0] < self.z_range[1], "z_range", "LO < HI"),
        ]
        for ok, name, expected in checks:
            if not ok:
                raise ConfigError(f"{name} must be {expected}, got {getattr(self, name)!r}")
        if not self.data and not self.robots:
            raise ConfigError("give data folders or robots to simulate")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return json.loads(json.dumps(d))


#: Preset options (anything not named takes the `ReproduceConfig` default).
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's settings, meant for a GPU: 224 px, 20 epochs, OTMR 90/5/5
    # splits, about 5000 frames per robot, ImageNet weights when they are in
    # the local torch cache (see `reproduce`), three seeds everywhere.
    "paper": {
        "out": "runs/reproduce-paper",
        "frames_per_robot": 5600,
        "frames_per_scan": 40,
        "image_size": 224,
        "epochs": 20,
        "weights": "imagenet-if-available",
        "fractions": (0.9, 0.05, 0.05),
        "seeds": (0, 1, 2),
        "ablation_seeds": (0, 1, 2),
        "ablation_splits": ("random", "blocked"),
        "datasize_seeds": (0, 1, 2),
        "datasize_splits": ("random", "blocked"),
        "keep_checkpoints": True,
    },
    # For a 2-core CPU: 48 px, 200 frames per robot, 4 epochs, from scratch,
    # two one-thread runs at a time; every study with three seeds.
    "quick": {
        "out": "runs/reproduce-quick",
        "frames_per_robot": 200,
        "frames_per_scan": 10,
        "image_size": 48,
        "epochs": 4,
        "jobs": 2,
        "fractions": (0.7, 0.15, 0.15),
        "seeds": (0, 1, 2),
        "ablation_seeds": (0, 1, 2),
        "datasize_seeds": (0, 1, 2),
        "cost_batch_size": 32,
        "cost_repeats": 7,
        "keep_checkpoints": False,
    },
    # The README's demo: one robot, three methods, a few minutes on 2 cores.
    "demo": {
        "out": "runs/demo/reproduce",
        "robots": ("spring",),
        "frames_per_robot": 160,
        "frames_per_scan": 10,
        "image_size": 48,
        "epochs": 4,
        "fractions": (0.7, 0.15, 0.15),
        "methods": ("resnet18", "physics-resnet18", "physics-only"),
        "seeds": (0,),
        "jobs": 2,
        "ablation_grids": (),
        "datasize_methods": (),
        "cost_batch_size": 16,
        "cost_repeats": 2,
        "keep_checkpoints": False,
    },
    # For tests: the smallest run that exercises every study.
    "smoke": {
        "out": "runs/reproduce-smoke",
        "robots": ("spring",),
        "frames_per_robot": 48,
        "frames_per_scan": 12,
        "sim_size": 192,
        "image_size": 32,
        "epochs": 1,
        "batch_size": 8,
        "fractions": (0.5, 0.25, 0.25),
        "methods": ("physics-only", "physics-cnn"),
        "seeds": (0,),
        "ablation_model": "physics-only",
        "ablation_grids": ("uniform:2", "adaptive"),
        "ablation_seeds": (0,),
        "datasize_methods": ("physics-only",),
        "datasize_fractions": (1.0, 0.5),
        "datasize_seeds": (0,),
        "cost_batch_size": 4,
        "cost_repeats": 1,
        "probe_sizes": (32,),
        "keep_checkpoints": False,
    },
}


# ----------------------------------------------------------------------------
# the plan
# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One training run: a method on a robot with a grid, split, data fraction and seed."""

    robot: str
    method: str
    grid: str
    split: str
    fraction: float
    seed: int

    @property
    def uses_grid(self) -> bool:
        return self.method.startswith("physics")

    @property
    def name(self) -> str:
        """Folder name, unique per run: ``<method>[_<grid>]_<split>_f<pct>_s<seed>``."""
        grid = f"_{self.grid.replace(':', '')}" if self.uses_grid else ""
        return f"{self.method}{grid}_{self.split}_f{round(self.fraction * 100):03d}_s{self.seed}"


def plan_runs(cfg: ReproduceConfig, robots: Sequence[str]) -> dict[RunSpec, set[str]]:
    """Every run the config asks for, each once, with the studies that use it.

    Returns
    -------
    dict
        `RunSpec` -> set of ``"table"``, ``"ablation"``, ``"datasize"``, in
        the order the runs are trained (cheap methods first).
    """
    plan: dict[RunSpec, set[str]] = {}

    def add(spec: RunSpec, study: str) -> None:
        plan.setdefault(spec, set()).add(study)

    for method in cfg.methods:
        seeds = cfg.method_seeds.get(method, cfg.seeds)
        n_robots = cfg.method_robots.get(method, len(robots))
        for robot in robots[:n_robots]:
            for split in cfg.splits:
                for seed in seeds:
                    add(RunSpec(robot, method, "adaptive", split, 1.0, int(seed)), "table")
    robot1 = robots[0]
    for grid in cfg.ablation_grids:
        for split in cfg.ablation_splits:
            for seed in cfg.ablation_seeds:
                add(
                    RunSpec(robot1, cfg.ablation_model, grid, split, 1.0, int(seed)),
                    "ablation",
                )
    for method in cfg.datasize_methods:
        for fraction in cfg.datasize_fractions:
            for split in cfg.datasize_splits:
                for seed in cfg.datasize_seeds:
                    spec = RunSpec(robot1, method, "adaptive", split, float(fraction), int(seed))
                    add(spec, "datasize")
    return plan


# ----------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------
def _datasets(cfg: ReproduceConfig, out: Path) -> dict[str, Path]:
    """Robot label -> dataset path; simulates the robots that are not on disk yet."""
    if cfg.data:
        found: dict[str, Path] = {}
        for p in cfg.data:
            path = Path(p)
            if not path.exists():
                raise InputError(f"{path}: no such dataset (a folder, CSV manifest or TIFF stack)")
            label = path.stem if path.is_file() else path.name
            base, k = label, 2
            while label in found:
                label, k = f"{base}-{k}", k + 1
            found[label] = path
        return found
    from microdepth.simulate import simulate_dataset

    paths = {}
    for i, robot in enumerate(cfg.robots):
        target = out / "data" / robot
        meta = target / "simulation.json"
        wanted = {
            "n": cfg.frames_per_robot,
            "frames_per_scan": cfg.frames_per_scan,
            "size": cfg.sim_size,
            "z_range": list(cfg.z_range),
            "seed": cfg.sim_seed + i,
        }
        stamp = target / "reproduce-dataset.json"
        if not (meta.is_file() and stamp.is_file() and json.loads(stamp.read_text()) == wanted):
            # runs trained on the frames about to be replaced are no longer valid
            stale = out / "runs" / robot
            if stale.is_dir():
                shutil.rmtree(stale)
            simulate_dataset(
                target,
                robot=robot,
                n=cfg.frames_per_robot,
                frames_per_scan=cfg.frames_per_scan,
                size=cfg.sim_size,
                z_range=cfg.z_range,
                seed=cfg.sim_seed + i,
                overwrite=True,
                progress=cfg.progress,
            )
            atomic_write_text(stamp, json.dumps(wanted) + "\n")
        paths[robot] = target
    return paths


def _resolve_weights(cfg: ReproduceConfig, method: str) -> str:
    """``imagenet-if-available``: ImageNet weights when they are in the local torch cache."""
    if cfg.weights != "imagenet-if-available":
        return cfg.weights
    from microdepth.models import imagenet_weights_path

    backbone = method[len("physics-") :] if method.startswith("physics-") else method
    if backbone in ("cnn", "only"):
        return "none"
    try:
        return "imagenet" if imagenet_weights_path(backbone).is_file() else "none"
    except ConfigError:
        return "none"


# ----------------------------------------------------------------------------
# one run
# ----------------------------------------------------------------------------
#: TrainConfig fields that must match for a finished run to be reused.
RUN_IDENTITY = (
    "model",
    "grid",
    "weights",
    "epochs",
    "batch_size",
    "lr",
    "image_size",
    "split",
    "fractions",
    "fraction",
    "seed",
    "data",
)


def _train_config(spec: RunSpec, cfg: ReproduceConfig, data: Path, run_dir: Path) -> Any:
    from microdepth.train import TrainConfig

    return TrainConfig(
        out=str(run_dir),
        data=str(data),
        model=spec.method,
        grid=spec.grid,
        weights=_resolve_weights(cfg, spec.method),
        epochs=cfg.epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        image_size=cfg.image_size,
        split=spec.split,
        fractions=cfg.fractions,
        fraction=spec.fraction,
        seed=spec.seed,
        device=cfg.device,
        progress=cfg.progress,
    )


def _identity(config: dict[str, Any]) -> dict[str, Any]:
    ident = json.loads(json.dumps({k: config.get(k) for k in RUN_IDENTITY}))
    if ident["data"]:
        ident["data"] = os.path.realpath(ident["data"])
    return ident


def _run_state(run_dir: Path, wanted: dict[str, Any]) -> str:
    """``"done"``, ``"stale"`` (finished or started with other settings) or ``"todo"``."""
    record = run_dir / "run.json"
    if not record.is_file():
        return "todo"
    try:
        saved = json.loads(record.read_text())
    except (OSError, json.JSONDecodeError):
        return "todo"
    if _identity(saved.get("config", {})) != _identity(wanted):
        return "stale"
    if saved.get("finished") and (run_dir / "predictions.csv").is_file():
        return "done"
    return "todo"


def _read_predictions(path: Path) -> dict[str, np.ndarray]:
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {
        "index": np.array([int(r["index"]) for r in rows], np.int64),
        "scan": np.array([int(r["scan"]) for r in rows], np.int64),
        "true_um": np.array([float(r["true_um"]) for r in rows]),
        "predicted_um": np.array([float(r["predicted_um"]) for r in rows]),
        "file": np.array([r["file"] for r in rows]),
    }


def _train_one(spec: RunSpec, cfg: ReproduceConfig, data: Path, run_dir: Path) -> None:
    """Train (or resume) one run and write its test predictions (nothing when it is done).

    A run folder holding a run made with other settings (epochs, input size,
    data, ...) is emptied first, so a result is never reused for a config it
    was not made with.
    """
    from microdepth.data import Split
    from microdepth.evaluate import evaluate
    from microdepth.io import read_dataset
    from microdepth.train import train

    tcfg = _train_config(spec, cfg, data, run_dir)
    state = _run_state(run_dir, tcfg.to_dict())
    if state == "stale":
        shutil.rmtree(run_dir)
    if state != "done":
        train(tcfg)
        result = evaluate(run_dir, plots=False, out_dir=run_dir / "eval", device=cfg.device)
        record = json.loads((run_dir / "run.json").read_text())
        index = read_dataset(record["data"])
        split = Split.from_dict(record["split"], n=len(index))
        test = np.asarray(split.test, np.int64)
        rows = (
            [int(i), index.frame_name(int(i)), int(index.scan[i]), float(t), float(p)]
            for i, t, p in zip(test, result.true, result.predicted, strict=True)
        )
        write_csv(run_dir / "predictions.csv", PREDICTION_COLUMNS, rows)
        if not cfg.keep_checkpoints:
            (run_dir / "last.safetensors").unlink(missing_ok=True)


def _run_dir(out: Path, spec: RunSpec) -> Path:
    return out / "runs" / spec.robot / spec.name


def _threads(cfg: ReproduceConfig) -> int:
    """Torch threads for one training run (0: leave torch's default)."""
    if cfg.threads:
        return cfg.threads
    if cfg.jobs == 1:
        return 0
    return max(1, (os.cpu_count() or 1) // cfg.jobs)


def _worker_init(threads: int) -> None:
    import torch

    if threads:
        torch.set_num_threads(threads)
        torch.set_num_interop_threads(1)


def _worker_train(spec: RunSpec, cfg: ReproduceConfig, data: str, run_dir: str) -> str:
    """Train one run in a worker process (no progress bars there); return its name."""
    _train_one(spec, dataclasses.replace(cfg, progress=False), Path(data), Path(run_dir))
    return spec.name


def _train_all(
    cfg: ReproduceConfig, todo: Sequence[RunSpec], datasets: dict[str, Path], out: Path
) -> None:
    """Train the runs of ``todo``, one after another or in ``cfg.jobs`` processes."""
    import torch
    from tqdm import tqdm

    threads = _threads(cfg)
    bar = tqdm(total=len(todo), desc="reproduce", unit="run", disable=not cfg.progress)
    if cfg.jobs == 1 or len(todo) <= 1:
        before = torch.get_num_threads()
        if threads:
            torch.set_num_threads(threads)
        try:
            for spec in todo:
                bar.set_postfix_str(f"{spec.robot}/{spec.name}")
                _train_one(spec, cfg, datasets[spec.robot], _run_dir(out, spec))
                bar.update()
        finally:
            torch.set_num_threads(before)
            bar.close()
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

    # spawn, not fork: a forked child inherits torch's thread pools half set up.
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=min(cfg.jobs, len(todo)),
        mp_context=ctx,
        initializer=_worker_init,
        initargs=(threads,),
    )
    pending: set[Future[str]] = set()
    try:
        for spec in todo:
            pending.add(
                pool.submit(
                    _worker_train, spec, cfg, str(datasets[spec.robot]), str(_run_dir(out, spec))
                )
            )
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                bar.set_postfix_str(fut.result())
                bar.update()
    except BaseException:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        bar.close()
    pool.shutdown(wait=True)


def _run_record(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    from microdepth.metrics import regression_metrics

    record = json.loads((run_dir / "run.json").read_text())
    pred = _read_predictions(run_dir / "predictions.csv")
    metrics = regression_metrics(pred["predicted_um"], pred["true_um"])
    return {
        "robot": spec.robot,
        "method": spec.method,
        "grid": spec.grid if spec.uses_grid else "",
        "split": spec.split,
        "fraction": spec.fraction,
        "seed": spec.seed,
        "n_train": int(record["n_train"]),
        "n_val": int(record["n_val"]),
        "n_test": int(record["n_test"]),
        "mse": metrics["mse"],
        "r2": metrics["r2"],
        "rmse": metrics["rmse"],
        "mae": metrics["mae"],
        "bias": metrics["bias"],
        "best_epoch": int(record["best_epoch"]),
        "train_seconds": float(sum(h["seconds"] for h in record["history"])),
        "weights": str(record["config"]["weights"]),
        "run": spec.name,
        "_pred": pred,
    }


# ----------------------------------------------------------------------------
# cost
# ----------------------------------------------------------------------------
def _cost_frames(cfg: ReproduceConfig, data: Path) -> np.ndarray:
    """``cost_batch_size`` preprocessed frames of a robot, (B, 1, S, S), for timing."""
    from microdepth.data import FrameDataset
    from microdepth.io import read_dataset

    index = read_dataset(data)
    picks = np.arange(cfg.cost_batch_size) % len(index)
    ds = FrameDataset(index, picks, image_size=cfg.image_size)
    return np.stack([ds.frame(k) for k in range(len(ds))])[:, None]


def _time_model(
    model: Any, frames: np.ndarray, *, device: str, repeats: int
) -> tuple[float, float]:
    """Frames per second at the batch of ``frames`` and one-frame latency (ms), FP32.

    Medians over ``repeats`` timed passes after one untimed pass, in eval mode
    under ``torch.inference_mode``, the device synchronised before each clock
    read. Real frames rather than noise: the physics branch localises the
    robot in every frame, and on noise that finds thousands of contours.
    """
    import statistics

    import torch

    dev = torch.device(device)
    model = model.to(dev).float().eval()
    batch = torch.from_numpy(frames).to(dev)
    single = batch[:1].clone()

    def clock(x: torch.Tensor) -> float:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        model(x)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return time.perf_counter() - t0

    with torch.inference_mode():
        clock(batch)
        clock(single)
        batch_s = statistics.median(clock(batch) for _ in range(repeats))
        single_s = statistics.median(clock(single) for _ in range(max(3, repeats)))
    return len(frames) / batch_s, 1e3 * single_s


def _cost(
    cfg: ReproduceConfig, methods: Sequence[str], out: Path, data: Path
) -> dict[str, dict[str, Any]]:
    """Params, GFLOPs (at the run's size and at 224 px) and throughput per method, cached.

    Throughput is timed on frames of ``data`` (the first robot), with the
    torch threads of this process.
    """
    import torch

    from microdepth.cost import count_macs, count_parameters, cpu_name
    from microdepth.models import create_model

    cache_path = out / "cost.json"
    cache: dict[str, dict[str, Any]] = {}
    if cache_path.is_file():
        cache = json.loads(cache_path.read_text())
    device = (
        cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    )
    key_extra = f"{cfg.image_size}px-b{cfg.cost_batch_size}-r{cfg.cost_repeats}-{device}-frames"
    frames: np.ndarray | None = None
    for method in methods:
        key = f"{method}@{key_extra}"
        if key in cache:
            continue
        if frames is None:
            frames = _cost_frames(cfg, data)
        kwargs: dict[str, Any] = {"image_size": cfg.image_size}
        if method.startswith("physics"):
            kwargs["grid"] = "adaptive"
        torch.manual_seed(0)
        model = create_model(method, **kwargs)
        fps, latency = _time_model(model, frames, device=device, repeats=cfg.cost_repeats)
        big = create_model(method, **{**kwargs, "image_size": 224})
        cache[key] = {
            "params": count_parameters(model),
            "gflops": count_macs(model, cfg.image_size) / 1e9,
            "params_224": count_parameters(big),
            "gflops_224": count_macs(big, 224) / 1e9,
            "throughput_fps": fps,
            "latency_ms": latency,
            "batch_size": len(frames),
            "image_size": cfg.image_size,
            "device": device,
            "device_name": (
                torch.cuda.get_device_name(torch.device(device))
                if device.startswith("cuda")
                else cpu_name()
            ),
            "threads": torch.get_num_threads(),
            "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan"),
        }
        atomic_write_text(cache_path, json.dumps(cache, indent=2) + "\n")
    return {m: cache[f"{m}@{key_extra}"] for m in methods}


# ----------------------------------------------------------------------------
# focus diagnostics
# ----------------------------------------------------------------------------
def _focus_diagnostics(
    cfg: ReproduceConfig, datasets: dict[str, Path]
) -> tuple[list[dict[str, Any]], dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
    """Correlation of each focus measure (on the robot box and the whole ROI) with z and |z|."""
    import torch
    from scipy.stats import spearmanr

    from microdepth.data import FrameDataset
    from microdepth.io import read_dataset
    from microdepth.physics import extract_features, locate_robots

    rows: list[dict[str, Any]] = []
    depths: dict[str, np.ndarray] = {}
    curves: dict[str, dict[str, np.ndarray]] = {m: {} for m in PHYSICS_MEASURES}
    for robot, path in datasets.items():
        index = read_dataset(path)
        ds = FrameDataset(index, image_size=cfg.image_size)
        images = torch.from_numpy(np.stack([ds.frame(k) for k in range(len(ds))]))[:, None]
        z = index.depth_um.astype(np.float64)
        depths[robot] = z
        boxes, found = locate_robots(images[:, 0])
        fine = extract_features(images, "adaptive:1x1", boxes=boxes).numpy()[:, 0, :]
        whole = extract_features(images, "uniform:1").numpy()[:, 0, :]
        for region, feats in (("robot box", fine), ("whole frame", whole)):
            for k, m in enumerate(PHYSICS_MEASURES):
                v = feats[:, k].astype(np.float64)
                rho_z = float(spearmanr(v, z).statistic) if v.std() > 0 else float("nan")
                rho_abs = float(spearmanr(v, np.abs(z)).statistic) if v.std() > 0 else float("nan")
                rows.append(
                    {
                        "robot": robot,
                        "region": region,
                        "measure": m,
                        "spearman_z": rho_z,
                        "spearman_abs_z": rho_abs,
                        "found_fraction": float(found.float().mean()),
                    }
                )
                if region == "robot box":
                    curves[m][robot] = v
    return rows, depths, curves


def _ridge_fit(
    x: np.ndarray, y: np.ndarray, x_val: np.ndarray, y_val: np.ndarray
) -> tuple[np.ndarray, float, float]:
    """Ridge regression with the penalty chosen on the validation frames.

    Returns the weights, the intercept and the penalty chosen.
    """
    best: tuple[float, np.ndarray, float, float] | None = None
    x_mean, y_mean = x.mean(0), float(y.mean())
    xc, yc = x - x_mean, y - y_mean
    gram, rhs = xc.T @ xc, xc.T @ yc
    for alpha in PROBE_PENALTIES:
        w = np.linalg.solve(gram + alpha * np.eye(len(gram)), rhs)
        b = y_mean - float(x_mean @ w)
        err = float(np.mean((x_val @ w + b - y_val) ** 2)) if len(y_val) else 0.0
        if best is None or err < best[0]:
            best = (err, w, b, alpha)
    assert best is not None
    return best[1], best[2], best[3]


def _physics_probe(
    cfg: ReproduceConfig, datasets: dict[str, Path], sizes: Sequence[int]
) -> list[dict[str, Any]]:
    """How much of z and of |z| a linear model reads from the physics features.

    For each robot, input side and split (seed 0, the same split the runs of
    seed 0 use): the 312 adaptive-grid features (log1p, standardised on the
    training frames, as in `microdepth.physics.PhysicsBranch`), a ridge
    regression fitted on the training frames with its penalty chosen on the
    validation frames, scored on the test frames. A focus measure is even in z
    (it peaks at focus), so a large gap between the |z| and the z scores means
    the features know the distance from focus but not the side.
    """
    import torch

    from microdepth.data import FrameDataset, split_indices
    from microdepth.io import read_dataset
    from microdepth.metrics import regression_metrics
    from microdepth.physics import extract_features

    rows: list[dict[str, Any]] = []
    for robot, path in datasets.items():
        index = read_dataset(path)
        z = index.depth_um.astype(np.float64)
        for size in sizes:
            ds = FrameDataset(index, image_size=size)
            images = torch.from_numpy(np.stack([ds.frame(k) for k in range(len(ds))]))[:, None]
            raw = extract_features(images, "adaptive").numpy().astype(np.float64)
            x = np.log1p(np.clip(raw.reshape(len(raw), -1), 0.0, None))
            for split in cfg.splits:
                sp = split_indices(index, method=split, fractions=cfg.fractions, seed=0)
                tr, va, te = (np.asarray(a, np.int64) for a in (sp.train, sp.val, sp.test))
                mu, sd = x[tr].mean(0), x[tr].std(0)
                sd = np.where(sd > 1e-6, sd, 1.0)
                xs = (x - mu) / sd
                for target, y in (("z", z), ("|z|", np.abs(z))):
                    w, b, alpha = _ridge_fit(xs[tr], y[tr], xs[va], y[va])
                    m = regression_metrics(xs[te] @ w + b, y[te])
                    rows.append(
                        {
                            "robot": robot,
                            "image_size": size,
                            "split": split,
                            "target": target,
                            "mse": float(m["mse"]),
                            "r2": float(m["r2"]),
                            "penalty": alpha,
                            "n_train": len(tr),
                            "n_test": len(te),
                        }
                    )
    return rows


def _fusion_knockout(
    cfg: ReproduceConfig, out: Path, records: Sequence[dict[str, Any]]
) -> list[dict[str, Any]]:
    """What the fused models take from their physics features, on their test frames.

    The head is linear, ``depth = w_deep . deep + w_phys . phys + b``, and the
    physics features are standardised on the training frames, so setting them
    to 0 replaces them by their training mean. Per fused Table I run: the test
    MSE as trained and with the physics features at 0, and the spread over the
    test frames of each part's contribution to the prediction.
    """
    import torch

    from microdepth import _checkpoint as ckpt
    from microdepth.data import frame_dataset
    from microdepth.io import read_dataset
    from microdepth.metrics import regression_metrics

    fused = [
        r
        for r in records
        if "table" in r["studies"]
        and r["method"].startswith("physics-")
        and r["method"] != "physics-only"
    ]
    per_run: list[dict[str, Any]] = []
    indexes: dict[str, Any] = {}
    for r in fused:
        run_dir = out / "runs" / r["robot"] / r["run"]
        model, meta = ckpt.load_model(run_dir)
        model.eval()
        data = str(meta["data"])
        if data not in indexes:
            indexes[data] = read_dataset(data)
        ds = frame_dataset(indexes[data], r["_pred"]["index"], meta)
        images = torch.stack([ds[k][0] for k in range(len(ds))])
        true = np.asarray([float(ds[k][1]) for k in range(len(ds))])
        with torch.no_grad():
            deep = model.backbone.forward_features(images)
            phys = model.physics(images)
            weight = model.head.weight[0]
            n_deep = deep.shape[1]
            part_deep = (deep @ weight[:n_deep]).numpy().astype(np.float64)
            part_phys = (phys @ weight[n_deep:]).numpy().astype(np.float64)
            bias = float(model.head.bias[0])
        pred = part_deep + part_phys + bias
        pred_ko = part_deep + bias
        per_run.append(
            {
                "robot": r["robot"],
                "split": r["split"],
                "method": r["method"],
                "seed": r["seed"],
                "mse": float(regression_metrics(pred, true)["mse"]),
                "mse_physics_off": float(regression_metrics(pred_ko, true)["mse"]),
                "sd_deep_um": float(part_deep.std()),
                "sd_physics_um": float(part_phys.std()),
            }
        )
    rows = []
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for row in per_run:
        groups.setdefault((row["robot"], row["split"], row["method"]), []).append(row)
    for (robot, split, method), rs in groups.items():
        agg: dict[str, Any] = {"robot": robot, "split": split, "method": method, "n_seeds": len(rs)}
        for key in ("mse", "mse_physics_off", "sd_deep_um", "sd_physics_um"):
            agg[key] = float(np.mean([x[key] for x in rs]))
        rows.append(agg)
    return rows


# ----------------------------------------------------------------------------
# aggregation
# ----------------------------------------------------------------------------
def _mean_spread(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (0 for one value) and count."""
    v = np.asarray([x for x in values if math.isfinite(x)], np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def _aggregate(records: Sequence[dict[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        mse, mse_sd, n = _mean_spread([r["mse"] for r in rs])
        r2, r2_sd, _ = _mean_spread([r["r2"] for r in rs])
        out.append(
            {
                **dict(zip(keys, key, strict=True)),
                "n_seeds": n,
                "seeds": " ".join(str(r["seed"]) for r in rs),
                "mse_mean": mse,
                "mse_std": mse_sd,
                "r2_mean": r2,
                "r2_std": r2_sd,
                "n_train": rs[0]["n_train"],
                "n_test": rs[0]["n_test"],
            }
        )
    return out


def _pm(mean: float, sd: float, digits: int = 3) -> str:
    if not math.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


# ----------------------------------------------------------------------------
# reproduce
# ----------------------------------------------------------------------------
@dataclass
class ReproduceResult:
    """What `reproduce` produced."""

    out_dir: Path
    report: Path
    files: dict[str, Path] = field(default_factory=dict)
    runs: list[dict[str, Any]] = field(default_factory=list)
    table: list[dict[str, Any]] = field(default_factory=list)
    ablation: list[dict[str, Any]] = field(default_factory=list)
    datasize: list[dict[str, Any]] = field(default_factory=list)
    claims: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    trained: int = 0
    skipped: int = 0
    invocations: list[dict[str, Any]] = field(default_factory=list)


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished worker processes."""
    try:
        import resource
    except ImportError:  # not on Windows
        return float("nan")
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        use = resource.getrusage(who)
        total += use.ru_utime + use.ru_stime
    return total


def _log_invocation(
    out: Path, result: ReproduceResult, command: str | None
) -> list[dict[str, Any]]:
    """Append this invocation to ``invocations.jsonl``; return every invocation so far.

    A reproduction that was interrupted and run again is the sum of its
    invocations; the report states them all.
    """
    path = out / "invocations.jsonl"
    past: list[dict[str, Any]] = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                past.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    past.append(
        {
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "seconds": round(result.seconds, 1),
            "cpu_seconds": round(_cpu_seconds(), 1),
            "trained": result.trained,
            "skipped": result.skipped,
            "load_average_15min": round(load[2], 2),
            "command": command or "",
        }
    )
    atomic_write_text(path, "".join(json.dumps(p) + "\n" for p in past))
    return past


def reproduce(config: ReproduceConfig, *, command: str | None = None) -> ReproduceResult:
    """Run the paper's experiments as ``config`` says and write the report.

    Parameters
    ----------
    config : ReproduceConfig
        Usually `ReproduceConfig.preset_config` of ``"quick"`` or ``"paper"``.
    command : str, optional
        The command line that made the run, quoted in the report.

    Returns
    -------
    ReproduceResult
        Tables, per-run records, the claims checked and the files written.

    Raises
    ------
    ConfigError
        Options out of range.
    InputError
        A dataset that cannot be read or is too small for the split.
    """
    cfg = config
    cfg.validate()
    t0 = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
    datasets = _datasets(cfg, out)
    robots = list(datasets)
    plan = plan_runs(cfg, robots)
    result = ReproduceResult(out_dir=out, report=out / "report.md")
    todo = [
        s
        for s in plan
        if _run_state(
            _run_dir(out, s),
            _train_config(s, cfg, datasets[s.robot], _run_dir(out, s)).to_dict(),
        )
        != "done"
    ]
    result.skipped = len(plan) - len(todo)
    _train_all(cfg, todo, datasets, out)
    result.trained = len(todo)
    records: list[dict[str, Any]] = []
    for spec, studies in plan.items():
        rec = _run_record(spec, _run_dir(out, spec))
        rec["studies"] = " ".join(sorted(studies))
        records.append(rec)
    result.runs = records

    table_methods = list(dict.fromkeys(cfg.methods))
    cost = _cost(cfg, table_methods, out, datasets[robots[0]]) if table_methods else {}
    focus_rows, focus_depth, focus_curves = _focus_diagnostics(cfg, datasets)
    probe_sizes = list(dict.fromkeys(cfg.probe_sizes or (cfg.image_size, 224)))
    probe_rows = _physics_probe(cfg, datasets, probe_sizes)
    knockout_rows = _fusion_knockout(cfg, out, records)

    # -- tables
    table_recs = [r for r in records if "table" in r["studies"]]
    table = _aggregate(table_recs, ("robot", "split", "method"))
    for row in table:
        c = cost.get(row["method"], {})
        row.update(
            {
                "params_m": c.get("params", 0) / 1e6,
                "gflops": c.get("gflops", float("nan")),
                "params_m_224": c.get("params_224", 0) / 1e6,
                "gflops_224": c.get("gflops_224", float("nan")),
                "throughput_fps": c.get("throughput_fps", float("nan")),
            }
        )
    abl_recs = [
        r
        for r in records
        if "ablation" in r["studies"]
        and r["method"] == cfg.ablation_model
        and r["split"] in cfg.ablation_splits
        and r["seed"] in cfg.ablation_seeds
    ]
    ablation = _aggregate(abl_recs, ("robot", "split", "grid"))
    ds_recs = [
        r
        for r in records
        if "datasize" in r["studies"]
        and r["split"] in cfg.datasize_splits
        and r["seed"] in cfg.datasize_seeds
    ]
    datasize = _aggregate(ds_recs, ("robot", "split", "method", "fraction"))
    result.table, result.ablation, result.datasize = table, ablation, datasize

    files = result.files
    run_cols = [
        "robot", "method", "grid", "split", "fraction", "seed", "n_train", "n_val", "n_test",
        "mse", "r2", "rmse", "mae", "bias", "best_epoch", "train_seconds", "weights", "studies",
        "run",
    ]  # fmt: skip
    files["runs"] = write_csv(
        out / "runs.csv", run_cols, ([r[c] for c in run_cols] for r in records)
    )
    pred_rows = (
        [
            r["robot"],
            r["run"],
            r["method"],
            r["grid"],
            r["split"],
            r["fraction"],
            r["seed"],
            int(i),
            str(f),
            int(s),
            float(t),
            float(p),
        ]
        for r in records
        for i, f, s, t, p in zip(
            r["_pred"]["index"],
            r["_pred"]["file"],
            r["_pred"]["scan"],
            r["_pred"]["true_um"],
            r["_pred"]["predicted_um"],
            strict=True,
        )
    )
    files["predictions"] = write_csv(
        out / "predictions.csv",
        ["robot", "run", "method", "grid", "split", "fraction", "seed", *PREDICTION_COLUMNS],
        pred_rows,
    )
    t_cols = [
        "robot", "split", "method", "n_seeds", "seeds", "mse_mean", "mse_std", "r2_mean",
        "r2_std", "n_train", "n_test", "params_m", "gflops", "params_m_224", "gflops_224",
        "throughput_fps",
    ]  # fmt: skip
    files["table1"] = write_csv(out / "table1.csv", t_cols, ([r[c] for c in t_cols] for r in table))
    a_cols = ["robot", "split", "grid", "n_seeds", "seeds", "mse_mean", "mse_std", "r2_mean",
              "r2_std", "n_train", "n_test"]  # fmt: skip
    files["ablation"] = write_csv(
        out / "ablation.csv", a_cols, ([r[c] for c in a_cols] for r in ablation)
    )
    d_cols = ["robot", "split", "method", "fraction", "n_seeds", "seeds", "mse_mean", "mse_std",
              "r2_mean", "r2_std", "n_train", "n_test"]  # fmt: skip
    files["datasize"] = write_csv(
        out / "datasize.csv", d_cols, ([r[c] for c in d_cols] for r in datasize)
    )
    c_cols = ["method", "params", "gflops", "params_224", "gflops_224", "throughput_fps",
              "latency_ms", "batch_size", "image_size", "device", "device_name",
              "threads", "load_average"]  # fmt: skip
    files["cost"] = write_csv(
        out / "cost.csv",
        c_cols,
        ([m, *(cost[m].get(c) for c in c_cols[1:])] for m in cost),
    )
    f_cols = ["robot", "region", "measure", "spearman_z", "spearman_abs_z", "found_fraction"]
    files["focus_correlation"] = write_csv(
        out / "focus_correlation.csv", f_cols, ([r[c] for c in f_cols] for r in focus_rows)
    )

    p_cols = ["robot", "image_size", "split", "target", "mse", "r2", "penalty", "n_train",
              "n_test"]  # fmt: skip
    files["physics_probe"] = write_csv(
        out / "physics_probe.csv", p_cols, ([r[c] for c in p_cols] for r in probe_rows)
    )
    k_cols = ["robot", "split", "method", "n_seeds", "mse", "mse_physics_off", "sd_deep_um",
              "sd_physics_um"]  # fmt: skip
    files["fusion_knockout"] = write_csv(
        out / "fusion_knockout.csv", k_cols, ([r[c] for c in k_cols] for r in knockout_rows)
    )

    # -- figures
    files.update(
        _figures(cfg, out, records, ablation, datasize, datasets, focus_depth, focus_curves)
    )

    # -- claims and report
    result.claims = _claims(cfg, robots, table, ablation, datasize, records)
    result.seconds = time.perf_counter() - t0
    result.invocations = _log_invocation(out, result, command)
    result.report = _write_report(
        cfg,
        out,
        result,
        datasets,
        cost,
        focus_rows,
        probe_rows,
        knockout_rows,
        command=command,
    )
    files["report"] = result.report
    return result


# ----------------------------------------------------------------------------
# figures
# ----------------------------------------------------------------------------
def _figures(
    cfg: ReproduceConfig,
    out: Path,
    records: Sequence[dict[str, Any]],
    ablation: Sequence[dict[str, Any]],
    datasize: Sequence[dict[str, Any]],
    datasets: dict[str, Path],
    focus_depth: dict[str, np.ndarray],
    focus_curves: dict[str, dict[str, np.ndarray]],
) -> dict[str, Path]:
    from microdepth.report import (
        plot_focus_vs_depth,
        plot_grid_comparison,
        plot_metric_bars,
        plot_metric_curves,
        plot_prediction_panels,
    )

    fig_dir = out / "figures"
    files: dict[str, Path] = {}
    table_recs = [r for r in records if "table" in r["studies"]]
    for split in cfg.splits:
        panels: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        for robot in datasets:
            for method in cfg.methods:
                rs = [
                    r
                    for r in table_recs
                    if r["robot"] == robot and r["method"] == method and r["split"] == split
                ]
                if rs:
                    r = min(rs, key=lambda x: x["seed"])
                    panels[(robot, method)] = (r["_pred"]["true_um"], r["_pred"]["predicted_um"])
        if not panels:
            continue
        for kind, stem in (("pred_vs_true", "pred_vs_true"), ("residual", "residual_vs_depth")):
            files[f"{stem}_{split}"] = plot_prediction_panels(
                panels,
                fig_dir / f"{stem}_{split}.png",
                kind=kind,
                title=f"test split, {split} split, lowest seed per cell",
            )
    if ablation:
        grids = list(dict.fromkeys(r["grid"] for r in ablation))
        splits = list(dict.fromkeys(r["split"] for r in ablation))
        by = {(r["split"], r["grid"]): r for r in ablation}
        values = {
            metric: {
                s: [
                    (by[(s, g)][f"{key}_mean"], by[(s, g)][f"{key}_std"])
                    if (s, g) in by
                    else (float("nan"), 0.0)
                    for g in grids
                ]
                for s in splits
            }
            for metric, key in (("MSE (um^2)", "mse"), ("R^2", "r2"))
        }
        files["ablation"] = plot_metric_bars(
            [g.replace("uniform:", "uniform ") for g in grids],
            values,
            fig_dir / "ablation_grids.png",
            title=f"{cfg.ablation_model} on {next(iter(datasets))}: grids (mean ± sd over seeds)",
        )
    if datasize:
        fracs = sorted({r["fraction"] for r in datasize}, reverse=True)
        by_d = {(r["split"], r["method"], r["fraction"]): r for r in datasize}
        series = list(dict.fromkeys((r["split"], r["method"]) for r in datasize))
        curves = {
            metric: {
                f"{m} ({s})": [
                    (by_d[(s, m, f)][f"{key}_mean"], by_d[(s, m, f)][f"{key}_std"])
                    if (s, m, f) in by_d
                    else (float("nan"), 0.0)
                    for f in fracs
                ]
                for s, m in series
            }
            for metric, key in (("MSE (um^2)", "mse"), ("R^2", "r2"))
        }
        files["datasize"] = plot_metric_curves(
            [100 * f for f in fracs],
            curves,
            fig_dir / "datasize.png",
            title=f"training-set size on {next(iter(datasets))} (mean ± sd over seeds)",
        )
    files["focus_vs_depth"] = plot_focus_vs_depth(
        focus_depth,
        focus_curves,
        fig_dir / "focus_vs_depth.png",
        title="focus measures on the robot box vs depth (each robot standardised)",
    )
    files["grids"] = plot_grid_comparison(
        _overlay_frames(cfg, datasets), ABLATION_GRIDS, fig_dir / "grids.png"
    )
    return files


def _overlay_frames(
    cfg: ReproduceConfig, datasets: dict[str, Path]
) -> list[tuple[str, np.ndarray]]:
    """Two real frames, robot 1 near focus and defocused, the others near focus; preprocessed."""
    from microdepth.io import read_dataset, read_frame
    from microdepth.preprocess import preprocess_frame

    frames: list[tuple[str, np.ndarray]] = []
    real = real_frame_paths()
    for p in (real[0], real[-1]):
        frames.append((f"real {p.stem}", preprocess_frame(read_frame(p), source=p).image))
    for k, (robot, path) in enumerate(datasets.items()):
        index = read_dataset(path)
        z = index.depth_um
        # robot 1 near focus and defocused, the others near focus (keeps the figure small)
        for target in (0.0, float(z.max()) * 0.6) if k == 0 else (0.0,):
            i = int(np.argmin(np.abs(z - target)))
            img = preprocess_frame(index.load(i), source=index.frame_name(i)).image
            frames.append((f"{robot} z={z[i]:.1f} um", img))
    return frames


# ----------------------------------------------------------------------------
# claims
# ----------------------------------------------------------------------------
def _per_seed(records: Sequence[dict[str, Any]], **match: Any) -> dict[int, float]:
    """Seed -> test MSE of the runs whose fields equal ``match``."""
    return {
        int(r["seed"]): float(r["mse"]) for r in records if all(r[k] == v for k, v in match.items())
    }


def _count(pairs: Sequence[bool]) -> str:
    return f"{sum(pairs)} of {len(pairs)}" if pairs else "-"


def _claims(
    cfg: ReproduceConfig,
    robots: Sequence[str],
    table: Sequence[dict[str, Any]],
    ablation: Sequence[dict[str, Any]],
    datasize: Sequence[dict[str, Any]],
    records: Sequence[dict[str, Any]],
) -> list[dict[str, Any]]:
    """The paper's three headline claims, checked on robot 1 for each split.

    ``holds`` compares the means over the seeds; ``seeds`` counts the seeds
    for which the claim holds run against run (a seed fixes the split, so the
    two runs compared are scored on the same test frames).
    """
    claims: list[dict[str, Any]] = []
    r1 = robots[0]
    t = {(r["robot"], r["split"], r["method"]): r for r in table}
    for split in cfg.splits:
        fused, base = t.get((r1, split, "physics-resnet50")), t.get((r1, split, "resnet50"))
        if fused and base:
            red = 1 - fused["mse_mean"] / base["mse_mean"]
            f_s = _per_seed(records, robot=r1, split=split, method="physics-resnet50",
                            grid="adaptive", fraction=1.0)  # fmt: skip
            b_s = _per_seed(records, robot=r1, split=split, method="resnet50", fraction=1.0)
            both = sorted(set(f_s) & set(b_s))
            claims.append(
                {
                    "claim": "fused model lowers MSE by more than 60 % vs ResNet50 on robot 1",
                    "paper": "0.027 vs 0.075 um^2 (-64 %)",
                    "split": split,
                    "observed": (
                        f"{fused['mse_mean']:.3g} vs {base['mse_mean']:.3g} um^2 "
                        f"({-100 * red:+.0f} %)"
                    ),
                    "holds": bool(red > 0.6),
                    "direction": bool(red > 0),
                    "seeds": _count([f_s[k] < 0.4 * b_s[k] for k in both]),
                    "seeds_lower": _count([f_s[k] < b_s[k] for k in both]),
                }
            )
        abl = [r for r in ablation if r["split"] == split]
        ad = [r for r in abl if r["grid"] == "adaptive"]
        uni = [r for r in abl if r["grid"].startswith("uniform")]
        if ad and uni:
            best = min(uni, key=lambda r: r["mse_mean"])
            by_grid = {
                g: _per_seed(
                    records, robot=r1, split=split, method=cfg.ablation_model, grid=g, fraction=1.0
                )
                for g in {r["grid"] for r in abl}
            }
            seeds = sorted(set.intersection(*(set(v) for v in by_grid.values())))
            wins = [
                all(by_grid["adaptive"][k] < v[k] for g, v in by_grid.items() if g != "adaptive")
                for k in seeds
            ]
            claims.append(
                {
                    "claim": "adaptive grid beats every uniform grid",
                    "paper": "0.027 vs best uniform 0.034 um^2 (4x4)",
                    "split": split,
                    "observed": (
                        f"{ad[0]['mse_mean']:.3g} vs best uniform {best['mse_mean']:.3g} um^2 "
                        f"({best['grid']})"
                    ),
                    "holds": bool(ad[0]["mse_mean"] < best["mse_mean"]),
                    "direction": bool(ad[0]["mse_mean"] < best["mse_mean"]),
                    "seeds": _count(wins),
                    "seeds_lower": _count(wins),
                }
            )
        d = {(r["method"], r["fraction"]): r for r in datasize if r["split"] == split}
        fmin = min((f for _, f in d), default=None)
        if fmin is not None and ("physics-resnet50", fmin) in d and ("resnet50", 1.0) in d:
            a, b = d[("physics-resnet50", fmin)], d[("resnet50", 1.0)]
            a_s = _per_seed(records, robot=r1, split=split, method="physics-resnet50",
                            grid="adaptive", fraction=fmin)  # fmt: skip
            b_s = _per_seed(records, robot=r1, split=split, method="resnet50", fraction=1.0)
            both = sorted(set(a_s) & set(b_s))
            wins = [a_s[k] < b_s[k] for k in both]
            claims.append(
                {
                    "claim": (
                        f"fused model on {100 * fmin:.0f} % of the training data beats "
                        "ResNet50 on 100 %"
                    ),
                    "paper": "holds (MSE rises by 0.038 vs 0.099 um^2 from 100 to 20 %)",
                    "split": split,
                    "observed": f"{a['mse_mean']:.3g} vs {b['mse_mean']:.3g} um^2",
                    "holds": bool(a["mse_mean"] < b["mse_mean"]),
                    "direction": bool(a["mse_mean"] < b["mse_mean"]),
                    "seeds": _count(wins),
                    "seeds_lower": _count(wins),
                }
            )
    return claims


# ----------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------
def _write_report(
    cfg: ReproduceConfig,
    out: Path,
    result: ReproduceResult,
    datasets: dict[str, Path],
    cost: dict[str, dict[str, Any]],
    focus_rows: Sequence[dict[str, Any]],
    probe_rows: Sequence[dict[str, Any]],
    knockout_rows: Sequence[dict[str, Any]],
    *,
    command: str | None,
) -> Path:
    import torch

    from microdepth import __version__
    from microdepth.report import markdown_table

    robots = list(datasets)
    n_runs = len(result.runs)
    weights = sorted({r["weights"] for r in result.runs})
    lines = [f"# Reproduction of the paper's experiments ({cfg.preset} preset)", ""]
    if command:
        lines += ["Made by:", "", "```bash", command, "```", ""]
    lines += [
        f"{n_runs} training runs ({result.trained} trained now, {result.skipped} found done); "
        f"wall time of this invocation {result.seconds / 60:.1f} min"
        + _invocations_note(result.invocations)
        + f"; microdepth {__version__}, "
        f"torch {torch.__version__}, {platform.machine()} {platform.system()}, "
        f"{torch.get_num_threads()} threads"
        + (f", {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", CPU only")
        + ".",
        "",
        "## Settings",
        "",
    ]
    if cfg.data:
        data_line = "the user's recordings: " + ", ".join(f"`{p}`" for p in datasets.values())
    else:
        data_line = (
            f"simulated (`microdepth.simulate.simulate_dataset`): robots "
            f"{', '.join(robots)} ({robots[0]} is robot 1), {cfg.frames_per_robot} frames each, "
            f"{cfg.frames_per_scan} frames per scan (one random pose per scan, depths uniform in "
            f"{cfg.z_range[0]:g}..{cfg.z_range[1]:g} um), {cfg.sim_size} px frames"
        )
    lines += [
        f"- Data: {data_line}.",
        f"- Input: preprocessing chain (ROI around the robot) then {cfg.image_size}x"
        f"{cfg.image_size} px (paper: 224x224).",
        f"- Training: Adam, lr {cfg.lr:g}, batch {cfg.batch_size}, {cfg.epochs} epochs (paper: "
        "20), model of the epoch with the lowest validation MSE kept; initial weights: "
        f"{', '.join(weights)}"
        + (
            " (everything trained from scratch: ImageNet weights are not used)."
            if weights == ["none"]
            else "."
        ),
        f"- Splits: {', '.join(cfg.splits)}, train/val/test "
        f"{'/'.join(f'{f:g}' for f in cfg.fractions)}. "
        "`random` is the OTMR protocol (frames shuffled), so neighbouring frames of a scan "
        "fall on both sides; `blocked` keeps whole scans (or runs of consecutive frames) on "
        "one side. A seed sets the split, the initialisation and the shuffling, so the spread "
        "over seeds includes the choice of test frames.",
        "- MSE in um^2 and R^2 on the test split; mean ± sample standard deviation over the "
        "seeds listed.",
        f"- Runs: {cfg.jobs} at a time"
        + (f", {_threads(cfg)} torch thread(s) each" if _threads(cfg) else "")
        + f"; their training clocks (epochs only) add up to "
        f"{sum(r['train_seconds'] for r in result.runs) / 60:.1f} min.",
    ]
    reduced = []
    for m in cfg.methods:
        s = cfg.method_seeds.get(m)
        n_rob = cfg.method_robots.get(m)
        if s is not None or n_rob is not None:
            reduced.append(
                f"`{m}`: seeds {', '.join(map(str, s or cfg.seeds))}"
                + (f", first {n_rob} robot(s) only" if n_rob is not None else "")
            )
    if reduced:
        lines.append("- Fewer runs for the expensive rows: " + "; ".join(reduced) + ".")
    lines.append("")

    # Table I
    lines += ["## Table I: depth regression", ""]
    t = {(r["robot"], r["split"], r["method"]): r for r in result.table}
    for split in cfg.splits:
        header = ["method", *(f"{rb} MSE" for rb in robots), *(f"{rb} R^2" for rb in robots)]
        rows = []
        for m in cfg.methods:
            row: list[object] = [m]
            row += [_pm(*_get(t, (rb, split, m), "mse")) for rb in robots]
            row += [_pm(*_get(t, (rb, split, m), "r2")) for rb in robots]
            rows.append(row)
        seeds_note = ", ".join(
            f"{m} n={t[(robots[0], split, m)]['n_seeds']}"
            for m in cfg.methods
            if (robots[0], split, m) in t
        )
        lines += [f"### {split} split", "", markdown_table(header, rows), ""]
        lines += [f"Seeds per cell: {seeds_note}.", ""]
    lines += [
        f"Model size and speed ({cfg.image_size} px input; throughput on batches of "
        f"{cfg.cost_batch_size} frames of {robots[0]}, FP32, {_cost_device(cost)}, physics "
        "branch (robot localisation included) counted; GFLOPs are thop multiply-accumulates, "
        "the paper's convention; the paper's throughput is on an A100 at batch 128):",
        "",
    ]
    crow = [
        [
            m,
            f"{c['params'] / 1e6:.2f}",
            f"{c['gflops']:.3f}",
            f"{c['params_224'] / 1e6:.2f}",
            f"{c['gflops_224']:.2f}",
            f"{c['throughput_fps']:.0f}",
        ]
        for m, c in cost.items()
    ]
    lines += [
        markdown_table(
            [
                "method",
                "params (M)",
                "GFLOPs",
                "params at 224 (M)",
                "GFLOPs at 224",
                "throughput (frames/s)",
            ],
            crow,
        ),
        "",
    ]
    for split in cfg.splits:
        key = f"pred_vs_true_{split}"
        if key in result.files:
            lines += [
                f"![predicted vs true, {split} split](figures/pred_vs_true_{split}.png)",
                "",
                f"![residual vs depth, {split} split](figures/residual_vs_depth_{split}.png)",
                "",
            ]

    if result.ablation:
        lines += [
            f"## Grid ablation ({cfg.ablation_model}, {robots[0]})",
            "",
        ]
        rows = [
            [r["split"], r["grid"], r["n_seeds"], _pm(r["mse_mean"], r["mse_std"]),
             _pm(r["r2_mean"], r["r2_std"], 4)]
            for r in result.ablation
        ]  # fmt: skip
        lines += [
            markdown_table(["split", "grid", "seeds", "MSE", "R^2"], rows),
            "",
            "![grid ablation](figures/ablation_grids.png)",
            "",
        ]
    if result.datasize:
        lines += [f"## Training-data size ({robots[0]})", ""]
        rows = [
            [r["split"], r["method"], f"{100 * r['fraction']:.0f} %", r["n_train"], r["n_seeds"],
             _pm(r["mse_mean"], r["mse_std"]), _pm(r["r2_mean"], r["r2_std"], 4)]
            for r in result.datasize
        ]  # fmt: skip
        lines += [
            markdown_table(
                ["split", "method", "data", "train frames", "seeds", "MSE", "R^2"], rows
            ),
            "",
            "![data size](figures/datasize.png)",
            "",
        ]
    if result.claims:
        lines += ["## The paper's claims, checked", ""]
        lines += [
            "`holds` compares the means over the seeds; `seeds` counts the seeds for which it "
            "holds run against run (the same seed gives both runs the same test frames); for "
            "the first claim the count of seeds where the fused model is lower at all is in "
            "brackets.",
            "",
        ]
        rows = [
            [
                c["claim"],
                c["split"],
                c["paper"],
                c["observed"],
                "yes" if c["holds"] else "no",
                c["seeds"]
                + (f" ({c['seeds_lower']} lower)" if c["seeds_lower"] != c["seeds"] else ""),
            ]
            for c in result.claims
        ]
        lines += [
            markdown_table(["claim", "split", "paper", "here", "holds", "seeds"], rows),
            "",
        ]

    lines += [
        "## What the focus measures know about depth",
        "",
        "Spearman correlation of each measure, pooled on the robot box, with the depth z and "
        "with |z| over all frames of each robot. A focus measure peaks at focus and falls off on "
        "both sides, so it tracks |z|; the sign of z must come from elsewhere (the asymmetry of "
        "the defocused image: bright focal spot on one side, dark core on the other).",
        "",
    ]
    rows = [
        [r["robot"], r["measure"], f"{r['spearman_z']:+.2f}", f"{r['spearman_abs_z']:+.2f}"]
        for r in focus_rows
        if r["region"] == "robot box"
    ]
    lines += [
        markdown_table(["robot", "measure", "rho(z)", "rho(|z|)"], rows),
        "",
        "![focus measures vs depth](figures/focus_vs_depth.png)",
        "",
        "### A linear probe of the physics features",
        "",
        "Ridge regression from the 312 adaptive-grid features (log1p, standardised on the "
        "training frames) to z and to |z|, fitted on the training frames of seed 0, penalty "
        "chosen on its validation frames, scored on its test frames; at the training input "
        "side and at the paper's 224 px. A focus measure is even in z, so a high |z| score "
        "beside a low z score means the features tell the distance from focus, not the side.",
        "",
    ]
    rows = [
        [r["robot"], r["image_size"], r["split"], r["target"], f"{r['mse']:.3f}",
         f"{r['r2']:.3f}"]
        for r in probe_rows
    ]  # fmt: skip
    lines += [
        markdown_table(["robot", "input (px)", "split", "target", "test MSE (um^2)", "R^2"], rows),
        "",
    ]
    if knockout_rows:
        lines += [
            "### What the fused models use",
            "",
            "The fused head is linear: depth = w_deep . deep + w_phys . phys + b. On each fused "
            "Table I run's test frames: the MSE as trained, the MSE with the physics features "
            "set to 0 (their training mean), and the spread (sd over the test frames, um) of "
            "each part's contribution to the prediction; means over the seeds.",
            "",
        ]
        rows = [
            [r["method"], r["robot"], r["split"], r["n_seeds"], f"{r['mse']:.3f}",
             f"{r['mse_physics_off']:.3f}", f"{r['sd_deep_um']:.2f}", f"{r['sd_physics_um']:.2f}"]
            for r in knockout_rows
        ]  # fmt: skip
        lines += [
            markdown_table(
                [
                    "method",
                    "robot",
                    "split",
                    "seeds",
                    "MSE",
                    "MSE, physics at 0",
                    "sd deep part",
                    "sd physics part",
                ],
                rows,
            ),
            "",
        ]
    lines += [
        "## Grids (Fig. 4)",
        "",
        "Uniform and adaptive grids on two shipped real frames (OTMR robot 16) and on simulated "
        "frames, preprocessed as the model sees them (fine cells cyan, coarse cells amber, robot "
        "box red).",
        "",
        "![grids](figures/grids.png)",
        "",
        "## Files",
        "",
        "`table1.csv`, `ablation.csv`, `datasize.csv` (aggregates), `runs.csv` (one row per "
        "run), `predictions.csv` (every test prediction), `cost.csv`, `focus_correlation.csv`, "
        "`config.json`; every run's folder (config, split, history, checkpoint) under `runs/`.",
        "",
    ]
    return atomic_write_text(out / "report.md", "\n".join(lines))


def _invocations_note(invocations: Sequence[dict[str, Any]]) -> str:
    """This invocation's CPU time and load; earlier invocations that trained runs."""
    if not invocations:
        return ""
    now = invocations[-1]
    text = (
        f" (CPU time {now.get('cpu_seconds', float('nan')) / 60:.1f} min; 15-min load "
        f"average {now['load_average_15min']:.1f} on {os.cpu_count()} cores at the end)"
    )
    earlier = [p for p in invocations[:-1] if p["trained"]]
    if earlier:
        text += "; earlier invocations that trained runs: " + ", ".join(
            f"{p['finished']}: {p['trained']} run(s) in {p['seconds'] / 60:.1f} min "
            f"(CPU {p.get('cpu_seconds', float('nan')) / 60:.0f} min, load "
            f"{p['load_average_15min']:.1f})"
            for p in earlier
        )
    return text


def _cost_device(cost: dict[str, dict[str, Any]]) -> str:
    if not cost:
        return "-"
    c = next(iter(cost.values()))
    text = f"on {c['device_name']}, {c['threads']} torch thread(s)"
    load = c.get("load_average", float("nan"))
    if c["device"] == "cpu" and math.isfinite(load):
        text += f", 1-min load average {load:.1f} while timing"
    return text


def _get(
    table: dict[tuple[str, str, str], dict[str, Any]], key: tuple[str, str, str], metric: str
) -> tuple[float, float]:
    r = table.get(key)
    if r is None:
        return float("nan"), float("nan")
    return r[f"{metric}_mean"], r[f"{metric}_std"]


# ----------------------------------------------------------------------------
# demo
# ----------------------------------------------------------------------------
@dataclass
class DemoResult:
    """What `run_demo` wrote."""

    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def run_demo(
    out_dir: str | os.PathLike[str],
    *,
    progress: bool = True,
    experiment: ReproduceConfig | None = None,
) -> DemoResult:
    """The main job on the built-in data.

    Physics branch on the six shipped real frames: preprocessing, adaptive
    grid, 52 x 6 features to ``features.csv`` and one grid overlay per frame
    under ``overlays/``. Then a small version of the paper's experiment
    (`reproduce` with the ``demo`` preset: one simulated robot, ResNet-18
    with and without the physics branch and the physics branch alone, both
    splits, a few minutes on two CPU cores) under ``reproduce/``, with its
    ``report.md``.

    Parameters
    ----------
    out_dir : path
    progress : bool
    experiment : ReproduceConfig, optional
        Replaces the demo preset (its ``out`` is set to ``<out_dir>/reproduce``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out)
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
    cfg = experiment or ReproduceConfig.preset_config("demo")
    cfg = dataclasses.replace(cfg, out=str(out / "reproduce"), progress=progress)
    rep = reproduce(cfg, command=f"microdepth demo --out {out}")
    result.files["report"] = rep.report
    result.files["table1"] = rep.files["table1"]
    for key in ("pred_vs_true_random", "pred_vs_true_blocked"):
        if key in rep.files:
            result.files[key] = rep.files[key]
    for c in rep.claims:
        result.notes.append(f"{c['claim']} ({c['split']}): {c['observed']}")
    for r in rep.table:
        result.notes.append(
            f"{r['robot']} {r['split']:>7} {r['method']:>18}: MSE {r['mse_mean']:.3f} um^2, "
            f"R^2 {r['r2_mean']:.3f}"
        )
    return result
