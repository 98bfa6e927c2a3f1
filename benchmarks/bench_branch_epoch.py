"""What the physics branch adds to a training epoch of the accurate recipe.

Trains the same simulated frames twice with `microdepth.train.train`
(``recipe="accurate"``, its augmentation, EMA and schedule): once the plain
backbone (``resnet-small``), once its physics fusion
(``physics-resnet-small``), whose branch features are computed once before
the first epoch (the eight flips and quarter turns of every training frame)
and read from that cache in every batch. Reports the median seconds per
epoch of each (epochs after the first; an epoch is its training pass,
validation and checkpoint writing, as ``run.json`` records it), their
ratio, and the one-off set-up the cache costs (the run's time before its
first epoch, minus the plain run's). One torch thread, for a shared
machine; the load average is recorded before and after.

    python benchmarks/bench_branch_epoch.py [--frames 240] [--size 96] [--epochs 5]

Writes ``benchmarks/results/branch_epoch.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from microdepth.cost import cpu_name, versions
from microdepth.simulate import simulate_dataset
from microdepth.train import TrainConfig, train


def one_run(data: Path, out: Path, model: str, size: int, epochs: int) -> dict[str, object]:
    cfg = TrainConfig(
        out=str(out), data=str(data), recipe="accurate", model=model, image_size=size,
        epochs=epochs, device="cpu", fractions=(0.9, 0.1, 0.0), progress=False, resume=False,
    )  # fmt: skip
    t0 = time.perf_counter()
    result = train(cfg)
    total = time.perf_counter() - t0
    seconds = [float(h["seconds"]) for h in result.history]
    return {
        "model": model,
        "epoch_seconds": seconds,
        "median_epoch_s": statistics.median(seconds[1:] or seconds),
        "total_s": total,
        "outside_epochs_s": total - sum(seconds),
        "best_val_mse": result.best_val_mse,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=240)
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--epochs", type=int, default=5)
    p.add_argument("--out", default="benchmarks/results/branch_epoch.json")
    a = p.parse_args()
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        simulate_dataset(data, robot="spring", n=a.frames, seed=0, progress=False)
        plain = one_run(data, Path(tmp) / "plain", "resnet-small", a.size, a.epochs)
        fused = one_run(data, Path(tmp) / "fused", "physics-resnet-small", a.size, a.epochs)
    ratio = float(fused["median_epoch_s"]) / float(plain["median_epoch_s"])  # type: ignore[arg-type]
    cache_s = float(fused["outside_epochs_s"]) - float(plain["outside_epochs_s"])  # type: ignore[arg-type]
    record = {
        "frames": a.frames,
        "image_size": a.size,
        "epochs": a.epochs,
        "plain": plain,
        "physics": fused,
        "epoch_ratio": ratio,
        "added_per_epoch_pct": 100.0 * (ratio - 1.0),
        "one_off_cache_s": cache_s,
        "threads": torch.get_num_threads(),
        "load_before": load0,
        "load_after": os.getloadavg(),
        "machine": {"cpu": cpu_name(), "platform": platform.platform()},
        "versions": versions(),
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(
        f"median epoch: plain {plain['median_epoch_s']:.2f} s, physics "
        f"{fused['median_epoch_s']:.2f} s ({record['added_per_epoch_pct']:+.1f} %); "
        f"one-off cache {cache_s:.1f} s; load {load0[0]:.1f} -> {record['load_after'][0]:.1f}"
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
