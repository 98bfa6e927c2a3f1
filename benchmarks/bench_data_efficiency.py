"""Test MSE against the number of labelled training frames: the plain default and the fused model.

Each run goes through the command line as `bench_accuracy.py`'s do
(``microdepth train`` on a held-out training set of `heldout_sim.py`, then
``microdepth evaluate --data`` on its separate test set), with ``--fraction``
leaving ``n`` labelled frames of the training split. Every model gets the same
budget at a given size, and the budget grows with the size: ``--steps``
(optimizer steps, one number per size; the fair budget on a shared machine,
where a time budget buys fewer steps under load) or ``--minutes`` (wall-clock
per run, one number per size). The budget is written beside every result.

Two comparisons: the fused model against its plain backbone (the default),
or, with ``--inits scratch pretrained``, the plain model from random weights
against the same model fine-tuned from the shipped simulator-pretrained start
(``--weights pretrained``). Two cases: one microscope (``--microscope-seed``:
the training and test sets share optics, light and camera, only the pose
changes per scan; every size),
and a microscope per scan (``--per-scan-sizes``, sets rendered without a
microscope seed under ``--per-scan-root``). ``--seeds`` for every size, and
``--extra-seeds`` at ``--extra-seed-sizes``. Reported per run: test MSE, R^2,
the sign error near focus and the gross sign error (sign wrong on frames
with |z| > 2 RMSE of the model). Finished runs are reused (resumable), and
the summary gives median, min and max over seeds and the fused/plain ratio.
Writes ``<results>/data_efficiency.json`` and a log-log PNG of MSE against
frames, one line per model.

    nice -n 10 python benchmarks/bench_data_efficiency.py --robots ring tripod \\
        --sizes 50 100 200 500 1000 --steps 300 400 500 800 1200 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from bench_accuracy import _cli, _spread, dataset, portable_path
from microdepth.cost import cpu_name, versions

RESULTS = Path(__file__).resolve().parent / "results" / "data_efficiency"
TRAIN_SHARE = 0.9  # of the training set in the training split (train's default fractions)
BATCH = 16
TARGET_RATIO = 0.8


def budget_args(n_train: int, budget: tuple[str, float]) -> tuple[list[str], dict[str, Any]]:
    """``microdepth train`` options of a budget, and its record for the JSON."""
    kind, value = budget
    if kind == "minutes":
        return ["--time-limit", str(value)], {"minutes": value}
    per_epoch = math.ceil(n_train / BATCH)
    epochs = max(1, math.ceil(value / per_epoch))
    return ["--epochs", str(epochs)], {"steps": epochs * per_epoch, "asked_steps": int(value),
                                       "epochs": epochs}  # fmt: skip


def _finished(run: Path) -> bool:
    """Whether ``run`` holds a finished training run (``run.json`` says so)."""
    record = run / "run.json"
    return record.is_file() and bool(json.loads(record.read_text()).get("finished"))


def variants(a: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """The compared variants, baseline first: ``(label, extra train options)``."""
    plain = a.model.removeprefix("physics-")
    if a.inits:
        return [(f"{plain}-{i}", ["--model", plain, "--weights", "none" if i == "scratch" else i])
                for i in a.inits]  # fmt: skip
    return [(plain, ["--model", plain]), (a.model, ["--model", a.model])]


def one_run(
    a: argparse.Namespace, case: dict[str, Any], variant: tuple[str, list[str]], seed: int
) -> dict[str, Any]:
    """Train ``variant`` on ``case``'s frames and evaluate it on the case's test set."""
    size, budget = case["size"], case["budget"]
    model, extra = variant
    tag = f"{budget[0][0]}{budget[1]:g}"
    run = a.results / "runs" / f"{case['name']}-n{size}-{tag}-{model}-s{seed}"
    summary = run / "bench.json"
    if summary.is_file():
        return dict(json.loads(summary.read_text()))
    train, test = case["train"], case["test"]
    total = sum(1 for line in (train / "labels.txt").read_text().splitlines() if line.strip())
    available = math.floor(TRAIN_SHARE * total)
    fraction = min(1.0, size / available)
    n_train = round(fraction * available)
    opts, record = budget_args(n_train, budget)
    log = a.results / "runs" / f"{run.name}.log"
    if not _finished(run):  # a run trained before an interrupted evaluation is kept
        _cli(
            "train", "--data", str(train), *extra, "--seed", str(seed),
            "--fraction", f"{fraction:.6f}", *opts, "--out", str(run), "--no-resume",
            threads=a.threads, log=log,
        )  # fmt: skip
    evaluate = ["evaluate", "--checkpoint", str(run), "--data", str(test), "--json", "--no-bound"]
    ev = json.loads(_cli(*evaluate, "--out", str(run / "test"), threads=a.threads, log=log))
    history = json.loads((run / "run.json").read_text()).get("history", [])
    result = {
        "case": case["name"], "robot": case["robot"], "size": size, "model": model,
        "seed": seed, "n_train": n_train, "budget": record, "epochs_run": len(history),
        "train_s": sum(float(h.get("seconds", 0.0)) for h in history),
        "mse_um2": ev["mse"], "r2": ev["r2"],
        "sign_error_near_focus": ev.get("sign_error_rate_near_focus"),
        "gross_sign_error": ev.get("gross_sign_error_rate"), "n_gross": ev.get("n_gross"),
        "test_frames": ev.get("n"),
    }  # fmt: skip
    summary.write_text(json.dumps(result, indent=1))
    return result


def cases(a: argparse.Namespace) -> list[dict[str, Any]]:
    """Every (robot, microscope case, size) to run, with its data sets and budget."""
    budgets = a.steps if a.steps else a.minutes
    if len(budgets) != len(a.sizes):
        raise SystemExit(f"give one budget per size: {len(a.sizes)} sizes, {len(budgets)} budgets")
    by_size = {
        n: ("steps" if a.steps else "minutes", float(b))
        for n, b in zip(a.sizes, budgets, strict=True)
    }
    out = []
    for robot in a.robots:
        one = {"robot": robot, "name": f"{robot}-one-microscope"}
        one["train"] = dataset(a.data_root, robot, "train", a.microscope_seed)
        one["test"] = dataset(a.data_root, robot, "test", a.microscope_seed)
        out += [one | {"size": n, "budget": by_size[n]} for n in a.sizes]
        per_scan = [n for n in a.per_scan_sizes if n in by_size]
        if per_scan:
            each = {"robot": robot, "name": f"{robot}-per-scan"}
            each["train"] = dataset(a.per_scan_root, robot, "train")
            each["test"] = dataset(a.per_scan_root, robot, "test")
            out += [each | {"size": n, "budget": by_size[n]} for n in per_scan]
    return out


def summarise(runs: list[dict[str, Any]], fused: str, plain: str) -> dict[str, Any]:
    """Per case and size: median and range over seeds per variant, and ``fused / plain``
    (the second variant over the first, baseline)."""
    out: dict[str, Any] = {}
    for name in sorted({r["case"] for r in runs}):
        for size in sorted({r["size"] for r in runs if r["case"] == name}):
            per: dict[str, Any] = {}
            for model in (plain, fused):
                rs = [r for r in runs if (r["case"], r["size"], r["model"]) == (name, size, model)]
                if rs:
                    per[model] = {k: _spread([float(r[k]) for r in rs if r[k] is not None])
                                  for k in ("mse_um2", "sign_error_near_focus")}  # fmt: skip
                    per[model]["seeds"] = [r["seed"] for r in rs]
                    per[model]["budget"] = rs[0]["budget"]
            if plain in per and fused in per:
                ratio = per[fused]["mse_um2"]["median"] / per[plain]["mse_um2"]["median"]
                spread = per[plain]["mse_um2"]["max"] - per[plain]["mse_um2"]["min"]
                worse = per[fused]["mse_um2"]["median"] - per[plain]["mse_um2"]["median"]
                per["over_baseline"] = ratio
                per["within_seed_spread"] = worse <= spread
                per["target_0.8"] = ratio <= TARGET_RATIO
            out[f"{name} n={size}"] = per
    return out


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    """Log-log test MSE against labelled frames, one line per model, one panel per case."""
    names = sorted({r["case"] for r in runs})
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        for model in sorted({r["model"] for r in runs}):
            rs = [r for r in runs if r["case"] == name and r["model"] == model]
            sizes = sorted({r["n_train"] for r in rs})
            mses = [[r["mse_um2"] for r in rs if r["n_train"] == n] for n in sizes]
            med = [statistics.median(m) for m in mses]
            err = [[m - min(v) for m, v in zip(med, mses, strict=True)],
                   [max(v) - m for m, v in zip(med, mses, strict=True)]]  # fmt: skip
            ax.errorbar(sizes, med, yerr=err, marker="o", capsize=3, label=model)
        ax.set(xscale="log", yscale="log", title=name, xlabel="labelled training frames",
               ylabel="test MSE (um^2)")  # fmt: skip
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["ring", "tripod"])
    ap.add_argument("--sizes", nargs="+", type=int, default=[50, 100, 200, 500, 1000])
    budget = ap.add_mutually_exclusive_group()
    budget.add_argument("--steps", nargs="+", type=int, help="optimizer steps, one per size")
    budget.add_argument("--minutes", nargs="+", type=float, help="minutes per run, one per size")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--extra-seeds", nargs="*", type=int, default=[2])
    ap.add_argument("--extra-seed-sizes", nargs="*", type=int, default=[100, 200])
    ap.add_argument("--model", default="physics-resnet-small", help="the fused model")
    ap.add_argument(
        "--inits", nargs=2, metavar=("BASE", "OTHER"),
        help="compare starts of the plain model instead (e.g. scratch pretrained)",
    )  # fmt: skip
    ap.add_argument("--microscope-seed", type=int, default=7, help="the one microscope")
    ap.add_argument("--data-root", type=Path, default=Path("data/heldout_one_microscope"))
    ap.add_argument("--per-scan-sizes", nargs="*", type=int, default=[200, 1000])
    ap.add_argument("--per-scan-root", type=Path, default=Path("data/heldout"))
    ap.add_argument("--threads", type=int, default=1, help="threads per run")
    ap.add_argument("--jobs", type=int, default=1, help="runs side by side")
    ap.add_argument("--results", type=Path, default=RESULTS)
    a = ap.parse_args()
    if not a.steps and not a.minutes:
        a.steps = [round(300 * (n / 100) ** 0.5) for n in a.sizes]
    return a


def main() -> None:
    a = parse()
    compared = variants(a)
    plain, fused = compared[0][0], compared[1][0]
    machine = {"cpu": cpu_name(), "cores": os.cpu_count(), "platform": platform.platform()}
    print(f"machine: {machine}\nversions: {versions()}", flush=True)
    a.results.mkdir(parents=True, exist_ok=True)
    jobs = []
    for case in cases(a):
        seeds = a.seeds + (a.extra_seeds if case["size"] in a.extra_seed_sizes else [])
        jobs += [(case, v, s) for s in seeds for v in compared]
    runs = []
    with ThreadPoolExecutor(a.jobs) as pool:
        for r in pool.map(lambda j: one_run(a, *j), jobs):
            print(f"{r['case']:22s} n={r['n_train']:4d} {r['model']:22s} seed {r['seed']}: "
                  f"MSE {r['mse_um2']:.4g} um^2, budget {r['budget']}", flush=True)  # fmt: skip
            runs.append(r)
    args = {k: (portable_path(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}
    record = {"machine": machine, "versions": versions(), "load": os.getloadavg(), "args": args,
              "summary": summarise(runs, fused, plain), "runs": runs}  # fmt: skip
    (a.results / "data_efficiency.json").write_text(json.dumps(record, indent=1))
    plot(runs, a.results / "data_efficiency.png")
    print(json.dumps(record["summary"], indent=1))


if __name__ == "__main__":
    main()
