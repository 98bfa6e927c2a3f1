"""What the physics branch and the augmentation cost per training step, on the fly vs cached.

Per batch of 16 prepared frames (from a cache): a training step of the
backbone (forward, backward, Adam), the physics branch on the fly
(localisation + six focus measures on the adaptive grid, no gradient), the
lookup of cached features with their normalisation, and `augment_batch`.
Rounds alternate the parts (A/B), so load from other jobs hits them alike;
medians over rounds, CPU time of this process next to wall time.

    python benchmarks/research/branch_cost.py --size 112 --models resnet18 nrn-32-64-128-256-1-1-1-1
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from lab import make_backbone, physics_of
from torch import nn

from microdepth.augment import AugmentConfig, augment_batch

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"


def timed(fn: Callable[[], object], n: int) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n, (time.process_time() - c) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="tune_spring_train")
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--models", nargs="+", default=["resnet18"])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument(
        "--json",
        type=Path,
        default=Path(__file__).resolve().parent.parent / "results" / "branch_cost.json",
    )
    a = ap.parse_args()
    torch.set_num_threads(1)
    z = np.load(CACHE_DIR / f"{a.cache}_s{a.size}.npz")
    images = torch.from_numpy(z["images"])[:, None]
    cached = torch.from_numpy(z["physics"]).reshape(len(images), -1)
    mean, std = torch.log1p(cached).mean(0), torch.log1p(cached).std(0).clamp(min=1e-6)
    g = torch.Generator().manual_seed(0)
    batch = lambda: torch.randint(0, len(images), (16,), generator=g)  # noqa: E731
    parts: dict[str, Callable[[], object]] = {
        "physics_on_the_fly": lambda: physics_of(images[batch()]),
        "physics_cached": lambda: (torch.log1p(cached[batch()]) - mean) / std,
        "augment": lambda: augment_batch(images[batch()], g, AugmentConfig()),
    }
    for name in a.models:
        bb, d = make_backbone(name, a.size)
        head = nn.Linear(d, 1)
        opt = torch.optim.Adam([*bb.parameters(), *head.parameters()], 1e-3)

        def step(bb: nn.Module = bb, head: nn.Module = head, opt=opt) -> None:
            x = images[batch()]
            loss = head(bb(x)).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

        parts[f"step_{name}"] = step
    for fn in parts.values():  # warm-up (numba compilation, allocator)
        timed(fn, 1)
    wall: dict[str, list[float]] = {k: [] for k in parts}
    cpu: dict[str, list[float]] = {k: [] for k in parts}
    for _ in range(a.rounds):
        for k, fn in parts.items():
            w, c = timed(fn, a.steps)
            wall[k].append(w)
            cpu[k].append(c)
    res = {
        "machine": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "size": a.size,
        "load_after": os.getloadavg(),
        "ms_per_batch16_wall": {k: 1000 * statistics.median(v) for k, v in wall.items()},
        "ms_per_batch16_cpu": {k: 1000 * statistics.median(v) for k, v in cpu.items()},
    }
    c = res["ms_per_batch16_cpu"]
    for name in a.models:
        s = c[f"step_{name}"]
        print(f"{name} s{a.size}: step {s:.0f} ms CPU; physics on the fly "
              f"{c['physics_on_the_fly']:.1f} ms (+{100 * c['physics_on_the_fly'] / s:.1f} %), "
              f"cached {c['physics_cached']:.2f} ms (+{100 * c['physics_cached'] / s:.2f} %), "
              f"augment {c['augment']:.1f} ms (+{100 * c['augment'] / s:.1f} %)")  # fmt: skip
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
