"""Accuracy of the default CPU model and of its plain backbone on robots never used for tuning.

Each run goes through the command line, as a user's would: ``microdepth
train`` on a held-out training set (1000 frames of
``benchmarks/heldout_sim.py``, an independent simulator, depths uniform in
-5..5 um) with a wall-clock budget (``--time-limit``), then ``microdepth
evaluate --data`` on a separate test set (300 frames, other poses and
noise). The fused model and its backbone get the same recipe, budget and
seeds. Reported per run: test MSE (um^2), RMSE, R^2, the sign error for
|z| < 1 um, training wall time, training frames per second, and the RMSE
of each depth band beside the Cramer-Rao bound of the nearest simulated
robot (`microdepth evaluate`'s bound). The summary gives the median and
range over seeds and the verdicts on the targets (MSE <= 0.008 um^2, sign
error <= 2 %, fused <= 0.8x its backbone). Plots: validation RMSE against
training time, and test RMSE per band against the bound.

    python benchmarks/bench_accuracy.py [--robots ring tripod] [--seeds 0 1]
        [--time-limit 15] [--model physics-resnet-small] [--data-root DIR] [--jobs 2]

Missing datasets are rendered first into ``--data-root`` (minutes per
robot): by default every z-scan has its own optics, camera and pose drawn;
with ``--microscope-seed S`` one microscope (optics, camera, robot) serves
both sets and only the pose changes from scan to scan, as in one lab's
recordings. Finished runs are kept and reused, so an interrupted benchmark
goes on where it stopped; results go to ``--results`` (default
``benchmarks/results/accuracy/``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from heldout_sim import write_dataset
from microdepth.cost import cpu_name, versions

RESULTS = Path(__file__).resolve().parent / "results" / "accuracy"
TARGET_MSE = 0.008
TARGET_SIGN = 0.02
TARGET_RATIO = 0.8


def portable_path(path: Path) -> str:
    """``path`` as a record stores it: relative to the repository when inside it, else its name."""
    repo = Path(__file__).resolve().parent.parent
    resolved = path.resolve()
    return str(resolved.relative_to(repo)) if resolved.is_relative_to(repo) else resolved.name


def dataset(root: Path, robot: str, part: str, microscope_seed: int | None = None) -> Path:
    """The held-out set ``held_<robot>_<part>`` under ``root``, rendered if missing.

    With ``microscope_seed`` the optics, camera and robot are drawn once for
    both sets (one microscope, poses varying); without, per scan.
    """
    path = root / f"held_{robot}_{part}"
    if not (path / "labels.txt").is_file():
        n, seed = (1000, 11) if part == "train" else (300, 12)
        write_dataset(
            robot, n, path, seed=seed, frames_per_scan=20, jpeg_quality=95,
            microscope_seed=microscope_seed,
        )  # fmt: skip
    return path


def _cli(*args: str, threads: int, log: Path) -> str:
    """Run ``microdepth ARGS`` on ``threads`` threads; its progress goes to ``log``."""
    cmd = [sys.executable, "-m", "microdepth", *args]
    env = os.environ | {"OMP_NUM_THREADS": str(threads)}
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as err:
        done = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}, see {log}): {' '.join(cmd)}")
    return done.stdout


def one_run(
    a: argparse.Namespace, robot: str, model: str, seed: int, threads: int
) -> dict[str, Any]:
    """Train ``model`` on ``robot``'s training set and evaluate it on its test set."""
    root, minutes, extra = a.data_root, a.time_limit, a.train_args.split()
    run = a.results / "runs" / f"{robot}-{model}-s{seed}"
    summary = run / "bench.json"
    if summary.is_file():
        return dict(json.loads(summary.read_text()))
    train, test = dataset(root, robot, "train"), dataset(root, robot, "test")
    log = a.results / "runs" / f"{run.name}.log"
    _cli(
        "train", "--data", str(train), "--model", model, "--seed", str(seed),
        "--time-limit", str(minutes), "--out", str(run), "--no-resume", *extra,
        threads=threads, log=log,
    )  # fmt: skip
    evaluate = ["evaluate", "--checkpoint", str(run), "--data", str(test), "--json"]
    ev = json.loads(_cli(*evaluate, "--out", str(run / "test"), threads=threads, log=log))
    record = json.loads((run / "run.json").read_text())
    history = record.get("history", [])
    elapsed, curve = 0.0, []
    for h in history:
        elapsed += float(h.get("seconds", 0.0))
        if h.get("val_mse") is not None:
            curve.append((elapsed, float(h["val_mse"]) ** 0.5))
    epochs = len(history)
    result = {
        "robot": robot,
        "model": model,
        "seed": seed,
        "time_limit_min": minutes,
        "test_frames": ev.get("n"),
        "mse_um2": ev["mse"],
        "rmse_um": ev["rmse"],
        "r2": ev["r2"],
        "sign_error_near_focus": ev.get("sign_error_rate_near_focus"),
        "n_near_focus": ev.get("n_near_focus"),
        "train_s": elapsed,
        "epochs": epochs,
        "train_frames_per_s": record.get("n_train", 0) * epochs / elapsed if elapsed else None,
        "val_rmse_vs_s": curve,
        "bound_bands": (ev.get("bound") or {}).get("bands", []),
        "bound_label": (ev.get("bound") or {}).get("label"),
    }
    summary.write_text(json.dumps(result, indent=1))
    return result


def _spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def summarise(runs: list[dict[str, Any]], fused: str, plain: str) -> dict[str, Any]:
    """Median and range over seeds per robot and model, and the verdicts on the targets."""
    out: dict[str, Any] = {}
    for robot in sorted({r["robot"] for r in runs}):
        per: dict[str, Any] = {}
        for model in (fused, plain):
            rs = [r for r in runs if r["robot"] == robot and r["model"] == model]
            if rs:
                keys = ("mse_um2", "r2", "sign_error_near_focus", "train_s", "train_frames_per_s")
                per[model] = {k: _spread([float(r[k]) for r in rs]) for k in keys}
                per[model]["seeds"] = [r["seed"] for r in rs]
        if fused in per and plain in per:
            f, p = per[fused], per[plain]
            ratio = f["mse_um2"]["median"] / p["mse_um2"]["median"]
            per["verdicts"] = {
                "mse_target": f["mse_um2"]["median"] <= TARGET_MSE,
                "sign_target": f["sign_error_near_focus"]["median"] <= TARGET_SIGN,
                "fused_over_plain_mse": ratio,
                "fused_target": ratio <= TARGET_RATIO,
            }
        out[robot] = per
    return out


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    """Validation RMSE against training time, and test RMSE per band against the bound."""
    robots = sorted({r["robot"] for r in runs})
    fig, axes = plt.subplots(2, len(robots), figsize=(4.2 * len(robots), 7), squeeze=False)
    for j, robot in enumerate(robots):
        top, bottom = axes[0, j], axes[1, j]
        for r in (r for r in runs if r["robot"] == robot):
            label = f"{r['model']} s{r['seed']}"
            if r["val_rmse_vs_s"]:
                t, v = zip(*r["val_rmse_vs_s"], strict=True)
                top.plot([x / 60 for x in t], v, marker=".", label=label)
            bands = r["bound_bands"]
            if bands:
                mid = [(b["lo_um"] + b["hi_um"]) / 2 for b in bands]
                bottom.plot(mid, [b["rmse_um"] for b in bands], marker="o", label=label)
        bands = next(
            (r["bound_bands"] for r in runs if r["robot"] == robot and r["bound_bands"]), []
        )
        if bands:
            mid = [(b["lo_um"] + b["hi_um"]) / 2 for b in bands]
            bottom.plot(mid, [b["bound_full_um"] for b in bands], "k--", label="CRLB, pose unknown")
        top.set(title=f"{robot}", xlabel="training time (min)", ylabel="validation RMSE (um)")
        top.set_yscale("log")
        bottom.set(xlabel="true depth (um)", ylabel="test RMSE per band (um)", yscale="log")
        top.legend(fontsize=7)
        bottom.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["ring", "tripod", "lrod", "helix"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--time-limit", type=float, default=15.0, help="minutes per run")
    ap.add_argument("--model", default="physics-resnet-small", help="the fused model")
    ap.add_argument("--data-root", type=Path, default=Path("data/heldout"))
    ap.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs at once (the fused and plain model of a pair "
        "side by side with 2), each on cores/jobs threads",
    )
    ap.add_argument(
        "--microscope-seed", type=int, help="render missing sets on one microscope (this seed)"
    )
    ap.add_argument("--results", type=Path, default=RESULTS, help="folder for runs and JSON")
    ap.add_argument("--train-args", default="", help="more `microdepth train` options")
    a = ap.parse_args()
    fused, plain = a.model, a.model.removeprefix("physics-")
    machine = {"cpu": cpu_name(), "cores": os.cpu_count(), "platform": platform.platform()}
    print(f"machine: {machine}\nversions: {versions()}", flush=True)
    a.results.mkdir(parents=True, exist_ok=True)
    for robot in a.robots:  # render missing datasets before any training starts
        for part in ("train", "test"):
            dataset(a.data_root, robot, part, a.microscope_seed)
    threads = max(1, (os.cpu_count() or 1) // a.jobs)
    jobs = [(r, s, m) for r in a.robots for s in a.seeds for m in (fused, plain)]
    runs = []
    with ThreadPoolExecutor(a.jobs) as pool:
        done = pool.map(lambda j: one_run(a, j[0], j[2], j[1], threads), jobs)
        for (robot, seed, model), r in zip(jobs, done, strict=True):
            print(
                f"{robot:7s} {model:22s} seed {seed}: MSE {r['mse_um2']:.4f} um^2, "
                f"R^2 {r['r2']:.4f}, sign error near focus {r['sign_error_near_focus']:.3f}, "
                f"{r['epochs']} epochs in {r['train_s'] / 60:.1f} min",
                flush=True,
            )
            runs.append(r)
    summary = summarise(runs, fused, plain)
    args = vars(a) | {"data_root": portable_path(a.data_root), "results": portable_path(a.results)}
    record = {"machine": machine, "versions": versions(), "args": args, "summary": summary}
    record["runs"] = runs
    (a.results / "accuracy.json").write_text(json.dumps(record, indent=1))
    plot(runs, a.results / "accuracy.png")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
