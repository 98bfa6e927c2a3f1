"""Prepare a dataset once: frames through the project's one frame -> image path, kept as .npz.

For every frame of an OTMR folder: `microdepth.data.FrameDataset` (with or
without the ROI preprocessing) at one input size, plus the raw physics
features of the prepared image on the adaptive grid (what
`PhysicsFusionRegressor` computes on its input), and the frame's labels.

    python benchmarks/research/cache.py data/tune_spring_train --size 112 [--no-preprocess]

Writes ``<cache dir>/<folder name>_s<size>[_raw].npz`` with arrays ``images``
(N, S, S) float32, ``depth_um`` (N,), ``scan`` (N,), ``physics`` (N, 52, 6)
and ``boxes`` (N, 4).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from microdepth.data import FrameDataset
from microdepth.io import read_dataset
from microdepth.physics import extract_features, locate_robots

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"


def cache_path(folder: Path, size: int, preprocess: bool) -> Path:
    return CACHE_DIR / f"{folder.name}_s{size}{'' if preprocess else '_raw'}.npz"


def build(folder: Path, size: int, preprocess: bool) -> Path:
    out = cache_path(folder, size, preprocess)
    if out.exists():
        return out
    index = read_dataset(folder)
    ds = FrameDataset(index, preprocess=preprocess, image_size=size)
    t0 = time.perf_counter()
    images = np.stack([ds.frame(k) for k in tqdm(range(len(ds)), desc=folder.name)])
    t_prep = time.perf_counter() - t0
    x = torch.from_numpy(images)
    t0 = time.perf_counter()
    boxes, _found = locate_robots(x)
    phys = extract_features(x[:, None], "adaptive", boxes=boxes).numpy()
    t_phys = time.perf_counter() - t0
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    np.savez(
        out,
        images=images,
        depth_um=np.asarray(index.depth_um, np.float32),
        scan=np.asarray(index.scan, np.int64),
        physics=phys.astype(np.float32),
        boxes=boxes.numpy(),
        seconds_prepare=t_prep,
        seconds_physics=t_phys,
    )
    print(f"{out}: {len(images)} frames, prepare {t_prep:.1f} s, physics {t_phys:.1f} s")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--size", type=int, nargs="+", default=[112])
    p.add_argument("--no-preprocess", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(1)
    for f in a.folders:
        for s in a.size:
            build(f, s, not a.no_preprocess)


if __name__ == "__main__":
    main()
