"""What measuring the physics features on the augmented batch adds to a training step.

The ``accurate`` recipe used to read a fused model's physics features from a
cache of the recorded frames; with ``physics_augmented`` it pools them on the
augmented batch in every step (only the robot boxes are cached). This script
times, interleaved in one process on one thread, for batches of a dataset's
prepared frames: the batch as the cache gave it (augmentation and a lookup),
the batch with its features measured (augmentation and the pooled kernel),
and the optimizer step of ``physics-resnet-small`` (forward, backward, AdamW).
CPU time (`time.process_time`), which a shared machine disturbs less than
wall-clock time; medians over ``--repeats`` rounds. The added share of a
step is ``(measured - cached) / (cached + step)``.

It also reports how far the augmentation moves the standardised features
(the branch's log1p and training-set standardisation): the RMS over frames
of measured minus cached, per measure, for the robot's fine cells and the
background's coarse cells, in units of the training set's standard deviation.

    python benchmarks/bench_fused_step.py --data DIR [--size 96] [--batch 16] [--repeats 30]

Writes ``benchmarks/results/fused_step.json``.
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

import torch

from microdepth.data import Preprocessing, frame_dataset
from microdepth.io import read_dataset
from microdepth.models import create_model
from microdepth.physics.focus import METRICS
from microdepth.train._recipe import RECIPES, camera_noise, make_optimizer
from microdepth.train._regime import Regime, physics_cache, standardised_cache

RESULTS = Path(__file__).resolve().parent / "results" / "fused_step.json"


def cpu_seconds(fn: Callable[..., object], *args: object) -> float:
    """CPU seconds of ``fn(*args)``."""
    t0 = time.process_time()
    fn(*args)
    return time.process_time() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--repeats", type=int, default=30)
    a = p.parse_args()
    torch.set_num_threads(1)
    prep = Preprocessing(True, 256, a.size)
    ds = frame_dataset(read_dataset(a.data), list(range(a.frames)), prep)
    model = create_model("physics-resnet-small", image_size=a.size, fusion="gated")
    raw, boxes = physics_cache(model.physics, ds, variants=8, batch_size=a.batch,
                               device=torch.device("cpu"), progress=False)  # fmt: skip
    model.physics.fit_normalisation(raw[:, 0])
    recipe = RECIPES["accurate"]
    assert recipe.augment is not None
    augment = recipe.augment.config(*camera_noise(prep))
    cached = Regime(recipe, augment=augment, cache=standardised_cache(model.physics, raw))
    measured = Regime(recipe, augment=augment, cache=cached.cache)
    measured.physics, measured.boxes = model.physics, boxes
    opt = make_optimizer(model, recipe, lr=1e-3, weight_decay=0.05)
    images = torch.stack([ds[k][0] for k in range(a.frames)])
    target = torch.randn(a.batch)
    times: dict[str, list[float]] = {"cached": [], "measured": [], "step": []}

    def step(x: torch.Tensor, phys: torch.Tensor) -> None:
        opt.zero_grad()
        torch.nn.functional.mse_loss(model(x, physics=phys), target).backward()
        opt.step()

    model.train()
    for r in range(a.repeats):
        idx = torch.randint(0, a.frames, (a.batch,), generator=torch.Generator().manual_seed(r))
        x = images[idx]
        times["cached"].append(cpu_seconds(cached.batch, x, idx))
        times["measured"].append(cpu_seconds(measured.batch, x, idx))
        xb, phys = measured.batch(x, idx)
        assert phys is not None
        times["step"].append(cpu_seconds(step, xb, phys))
    med = {k: statistics.median(v[1:]) for k, v in times.items()}  # first round warms up
    fine = model.physics.spec.fine**2 if model.physics.spec.kind == "adaptive" else 0
    idx = torch.arange(a.frames)
    cached.start_epoch(0, 1)
    measured.start_epoch(0, 1)  # the same draws for both
    shift = (measured.batch(images, idx)[1] - cached.batch(images, idx)[1]).view(
        a.frames, model.physics.num_cells, -1
    )
    rms = {
        "fine": shift[:, :fine].pow(2).mean((0, 1)).sqrt().tolist(),
        "coarse": shift[:, fine:].pow(2).mean((0, 1)).sqrt().tolist(),
        "measures": list(METRICS),
    }
    added = (med["measured"] - med["cached"]) / (med["cached"] + med["step"])
    report = {
        "args": {k: str(v) for k, v in vars(a).items()},
        "machine": {"platform": platform.platform(), "load": os.getloadavg()},
        "median_cpu_s": med,
        "added_share_of_step": added,
        "feature_shift_rms_in_train_std": rms,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
