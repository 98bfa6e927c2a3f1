"""Can the physics features of a flipped or turned frame be read from the cached ones?

For frames of a cache: features of the transformed frame (robot localised
again, grid rebuilt) against the cached features with the cells permuted as
the transform moves them (fine 6x6 and coarse 4x4 grids mirrored or turned;
Brenner's horizontal difference becomes a vertical one under a quarter turn,
so it is compared too). Prints the median relative difference per measure.

    python benchmarks/research/flipcache.py tune_spring_test --size 112 --n 200
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from microdepth.physics import extract_features, locate_robots
from microdepth.physics.focus import METRICS

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"


def cell_permutation(kind: str) -> np.ndarray:
    """perm such that features_transformed[:, k] ~ features[:, perm[k]]."""
    perm = []
    for n, off in ((6, 0), (4, 36)):
        idx = np.arange(n * n).reshape(n, n)
        t = {
            "hflip": idx[:, ::-1],
            "vflip": idx[::-1],
            "rot90": np.rot90(idx),
            "rot180": idx[::-1, ::-1],
        }[kind]
        perm.append(t.ravel() + off)
    return np.concatenate(perm)


def transform(x: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "hflip":
        return x.flip(-1)
    if kind == "vflip":
        return x.flip(-2)
    if kind == "rot90":
        return torch.rot90(x, 1, dims=(-2, -1))
    return torch.rot90(x, 2, dims=(-2, -1))


def features(x: torch.Tensor) -> np.ndarray:
    boxes, _ = locate_robots(x[:, 0])
    return extract_features(x, "adaptive", boxes=boxes).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name")
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--n", type=int, default=200)
    a = ap.parse_args()
    torch.set_num_threads(1)
    z = np.load(CACHE_DIR / f"{a.name}_s{a.size}.npz")
    x = torch.from_numpy(z["images"][: a.n])[:, None]
    base = np.log1p(features(x))
    for kind in ("hflip", "vflip", "rot180", "rot90"):
        got = np.log1p(features(transform(x, kind)))
        want = base[:, cell_permutation(kind)]
        rel = np.abs(got - want) / (np.abs(want) + 1e-3)
        cols = " ".join(
            f"{m} {np.median(rel[:, :36, i]):.4f}/{np.percentile(rel[:, :36, i], 95):.3f}"
            for i, m in enumerate(METRICS)
        )
        print(f"{kind:7s} fine cells, median/p95 rel. diff of log1p: {cols}")


if __name__ == "__main__":
    main()
