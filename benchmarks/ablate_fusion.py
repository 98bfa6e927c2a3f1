"""Ablation of how the fused model is fed and joined: what makes it worse than its backbone.

On one tuning set (train on ``<set>_train``, report on the separate
``<set>_test``: other z-scans of the same robot), each variant is trained
with the ``accurate`` recipe through `microdepth.train.train` (the library,
not the command line, so that a recipe variant can be named), for a fixed
number of optimizer steps (``--steps``; a time budget would give a loaded
machine fewer steps), on ``--frames`` labelled training frames, for each of
``--seeds``. Variants:

``plain``
    ``resnet-small``, the backbone alone.
``mlp-recorded``
    ``physics-resnet-small``, ``fusion="mlp"``, the physics features of the
    recorded frame under the augmentation's flip and turn (the recipe before
    ``physics_augmented``).
``mlp``, ``concat``, ``gated``
    The same with the features measured on the augmented image the CNN
    sees (``physics_augmented``), joined as `microdepth.models.FUSIONS` says.

Each run is evaluated with `microdepth.evaluate.evaluate` on the test set
(MSE, R^2, near-focus and gross sign errors). Finished runs are kept under
``--results`` and reused. Writes ``<results>/ablate_fusion.json``.

    nice -n 10 python benchmarks/ablate_fusion.py --data-root DIR --set tune_spring \\
        --frames 200 --steps 300 --seeds 0 1 2 --jobs 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import torch

from microdepth.cost import cpu_name, versions
from microdepth.evaluate import evaluate
from microdepth.io import read_dataset
from microdepth.train import TrainConfig, train
from microdepth.train._recipe import RECIPES

RESULTS = Path(__file__).resolve().parent / "results" / "ablate_fusion"
#: The recipe before the physics features were measured on the augmented images.
RECORDED = "accurate-recorded"
RECIPES[RECORDED] = dataclasses.replace(RECIPES["accurate"], name=RECORDED, physics_augmented=False)
VARIANTS: dict[str, dict[str, Any]] = {
    "plain": {"model": "resnet-small"},
    "mlp-recorded": {"model": "physics-resnet-small", "fusion": "mlp", "recipe": RECORDED},
    "concat": {"model": "physics-resnet-small", "fusion": "concat"},
    "mlp": {"model": "physics-resnet-small", "fusion": "mlp"},
    "gated": {"model": "physics-resnet-small", "fusion": "gated"},
}
SPLIT = (0.9, 0.05, 0.05)


def fraction_for(path: Path, frames: int) -> float:
    """The `TrainConfig.fraction` that leaves about ``frames`` of the training split."""
    total = len(read_dataset(path).depth_um)
    return min(1.0, frames / math.floor(SPLIT[0] * total))


def one_run(a: argparse.Namespace, variant: str, seed: int) -> dict[str, Any]:
    """Train one variant for ``a.steps`` steps and evaluate it on the test set."""
    run = a.results / "runs" / f"{a.set}-{variant}-n{a.frames}-st{a.steps}-s{seed}"
    summary = run / "bench.json"
    if summary.is_file():
        return dict(json.loads(summary.read_text()))
    torch.set_num_threads(a.threads)
    train_set = a.data_root / f"{a.set}_train"
    fraction = fraction_for(train_set, a.frames)
    n_train = round(fraction * math.floor(SPLIT[0] * len(read_dataset(train_set).depth_um)))
    epochs = max(1, math.ceil(a.steps / math.ceil(n_train / a.batch_size)))
    spec = dict(VARIANTS[variant])
    cfg = TrainConfig(
        out=str(run), data=str(train_set), recipe=spec.pop("recipe", "accurate"),
        fraction=fraction, epochs=epochs, seed=seed, batch_size=a.batch_size,
        fractions=SPLIT, resume=False, progress=False, device="cpu", **spec,
    )  # fmt: skip
    result = train(cfg)
    ev = evaluate(run, a.data_root / f"{a.set}_test", bound=False).to_dict()
    record = json.loads((run / "run.json").read_text())
    out = {
        "set": a.set, "variant": variant, "seed": seed, "frames": record["n_train"],
        "epochs": epochs, "steps": epochs * math.ceil(record["n_train"] / a.batch_size),
        "train_s": sum(float(h.get("seconds", 0.0)) for h in result.history),
        "best_val_mse": result.best_val_mse, "mse_um2": ev["mse"], "r2": ev["r2"],
        "sign_error_near_focus": ev.get("sign_error_rate_near_focus"),
        "gross_sign_error": ev.get("gross_sign_error_rate"), "n_gross": ev.get("n_gross"),
    }  # fmt: skip
    summary.write_text(json.dumps(out, indent=1))
    return out


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Median, min and max over seeds of the test MSE per variant, and its ratio to plain."""
    out: dict[str, Any] = {}
    for v in VARIANTS:
        mses = [r["mse_um2"] for r in runs if r["variant"] == v]
        if mses:
            out[v] = {"median": statistics.median(mses), "min": min(mses), "max": max(mses)}
    if "plain" in out:
        for s in out.values():
            s["ratio_to_plain"] = s["median"] / out["plain"]["median"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root", type=Path, required=True)
    p.add_argument("--set", default="tune_spring")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--frames", type=int, default=200, help="labelled training frames")
    p.add_argument("--steps", type=int, default=300, help="optimizer steps per run")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--threads", type=int, default=1, help="torch threads per run")
    p.add_argument("--jobs", type=int, default=1, help="runs side by side")
    p.add_argument("--results", type=Path, default=RESULTS)
    a = p.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(a.threads)
    jobs = [(v, s) for s in a.seeds for v in a.variants]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        runs = list(pool.map(one_run, [a] * len(jobs), *zip(*jobs, strict=True)))
    report = {
        "command": vars(a) | {"data_root": str(a.data_root), "results": str(a.results)},
        "machine": {"cpu": cpu_name(), "platform": platform.platform(), "load": os.getloadavg()},
        "versions": versions(),
        "runs": runs,
        "summary": summarise(runs),
    }
    a.results.mkdir(parents=True, exist_ok=True)
    (a.results / "ablate_fusion.json").write_text(json.dumps(report, indent=1))
    for v, s in report["summary"].items():
        print(f"{v:14s} test MSE median {s['median']:.4g} um^2 [{s['min']:.4g}, {s['max']:.4g}]"
              f"  x{s['ratio_to_plain']:.2f} of plain")  # fmt: skip


if __name__ == "__main__":
    main()
