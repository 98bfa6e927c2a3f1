"""Gaussian head against the point head at the same training budget, on a held-out test set.

For each head (``point``, or ``gaussian:LOSS`` with LOSS one of
`microdepth.train.GAUSSIAN_LOSSES`) and each seed, one run of
`microdepth.train.train` on ``--train`` (its own 90/5/5 split: the sigma is
calibrated on its validation frames), then the best checkpoint predicts
every frame of ``--test``, a separate dataset (other scans of the same
robot), and its MSE, RMSE and the share of test frames inside the 68 % and
95 % intervals are recorded. The command line that trains each run is
printed (``microdepth train ...``), so a number can be reproduced without
this script. Runs already finished in ``--runs`` are reused.

Written to ``benchmarks/results/gaussian_head_<name>.json``: per run the
history (seconds per epoch included), the test metrics, the load average
before and after, the machine and versions; per head the median and spread
over seeds, and each Gaussian loss's median test MSE over the point
head's.

    nice -n 5 python benchmarks/bench_gaussian_head.py --train /data/held_ring_train \\
        --test /data/held_ring_test --heads point gaussian:detached --seeds 1 2 \\
        --epochs 4 --image-size 64 --threads 1 --name held_ring

(``physics-resnet18`` at 64 px, 4 epochs, one thread: about 23 s an epoch on
an idle core of the machine in the results file.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from microdepth import _checkpoint as ckpt
from microdepth.calibration import calibrated_sigma
from microdepth.cost import cpu_name, versions
from microdepth.data import frame_dataset
from microdepth.inference import predict_distribution
from microdepth.io import read_dataset
from microdepth.metrics import held_out_metrics
from microdepth.train import GAUSSIAN_LOSSES, TrainConfig, train

RESULTS = Path(__file__).resolve().parent / "results"


def _head(spec: str) -> tuple[str, str]:
    head, _, loss = spec.partition(":")
    if head == "point" and not loss:
        return "point", GAUSSIAN_LOSSES[0]
    if head == "gaussian" and loss in (*GAUSSIAN_LOSSES, ""):
        return "gaussian", loss or GAUSSIAN_LOSSES[0]
    raise SystemExit(f"--heads: expected point or gaussian[:{'|'.join(GAUSSIAN_LOSSES)}]: {spec}")


def _command(cfg: TrainConfig) -> str:
    parts = ["microdepth train", f"--data {cfg.data}", f"--model {cfg.model}"]
    parts += [f"--epochs {cfg.epochs}", f"--image-size {cfg.image_size}", f"--seed {cfg.seed}"]
    parts += [f"--head {cfg.head}"]
    if cfg.head == "gaussian":
        parts.append(f"--gaussian-loss {cfg.gaussian_loss}")
    parts += [f"--out {cfg.out}", "--device cpu", "--no-progress"]
    return " ".join(parts)


def _test(run: Path, test: Path, batch_size: int) -> dict[str, Any]:
    model, meta = ckpt.load_model(run)
    index = read_dataset(test)
    dataset = frame_dataset(index, range(len(index.depth_um)), meta.preprocessing)
    device = torch.device("cpu")
    pred, raw, true = predict_distribution(model, dataset, batch_size=batch_size, device=device)
    sigma = calibrated_sigma(raw, meta.uncertainty)
    metrics = held_out_metrics(pred, sigma, true)
    metrics["pred_range_um"] = [float(pred.min()), float(pred.max())]
    metrics["sigma_range_um"] = [float(np.nanmin(sigma)), float(np.nanmax(sigma))]
    metrics["sigma_scale"] = meta.uncertainty.scale
    return metrics


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ("mse", "coverage_68", "coverage_95"):
        values = [float(r["test"][key]) for r in runs]
        out[key] = {"median": statistics.median(values), "min": min(values), "max": max(values)}
    out["seconds_per_epoch"] = statistics.median(h["seconds"] for r in runs for h in r["history"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--train", required=True, type=Path)
    ap.add_argument("--test", required=True, type=Path)
    ap.add_argument("--heads", nargs="+", default=["point", "gaussian"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--model", default="physics-resnet18")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=Path, default=Path("runs/bench_gaussian_head"))
    ap.add_argument("--name", default=None, help="results file suffix (default: --train's name)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    name = args.name or args.train.name
    results: dict[str, Any] = {
        "train": str(args.train),
        "test": str(args.test),
        "model": args.model,
        "epochs": args.epochs,
        "image_size": args.image_size,
        "machine": {"cpu": cpu_name(), "platform": platform.platform(), "threads": args.threads},
        "versions": versions(),
        "runs": [],
    }
    for spec in args.heads:
        head, loss = _head(spec)
        for seed in args.seeds:
            tag = f"{spec.replace(':', '-')}_s{seed}"
            cfg = TrainConfig(
                out=str(args.runs / name / f"{tag}"),
                data=str(args.train),
                model=args.model,
                epochs=args.epochs,
                image_size=args.image_size,
                seed=seed,
                head=head,
                gaussian_loss=loss,
                device="cpu",
                progress=False,
            )
            print(_command(cfg), flush=True)
            load0 = os.getloadavg()
            t0 = time.perf_counter()
            result = train(cfg)
            seconds = time.perf_counter() - t0
            test = _test(result.checkpoint, args.test, batch_size=64)
            entry = {
                "head": spec,
                "seed": seed,
                "command": _command(cfg),
                "history": result.history,
                "seconds": seconds,
                "load_average": [load0[0], os.getloadavg()[0]],
                "test": test,
            }
            results["runs"].append(entry)
            print(
                f"  {spec} seed {seed}: test MSE {test['mse']:.4g} um^2, 68 % coverage "
                f"{test['coverage_68']:.3f}, 95 % {test['coverage_95']:.3f}, "
                f"predictions {test['pred_range_um'][0]:.2f}..{test['pred_range_um'][1]:.2f} um "
                f"({seconds:.0f} s)",
                flush=True,
            )
    by_head: dict[str, Any] = {}
    for spec in args.heads:
        by_head[spec] = _summary([r for r in results["runs"] if r["head"] == spec])
    if "point" in by_head:
        point = by_head["point"]["mse"]["median"]
        for s in by_head.values():
            s["mse_over_point"] = s["mse"]["median"] / point
    results["summary"] = by_head
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"gaussian_head_{name}.json"
    path.write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(json.dumps(by_head, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
