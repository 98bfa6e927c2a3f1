"""Signed (odd in z) focus measures per cell of the adaptive grid: a prototype.

The six focus measures of the paper are even in z: they say how far from
focus, not on which side. Near focus a thin phase object's intensity
contrast follows the transport-of-intensity equation,
``I / I0 - 1 ~ -(z / k) laplacian(phi)``, which changes sign with z. Three
per-cell measures use that (maps computed on the prepared frame, pooled as
cell means on the same 52 cells as the paper's measures):

``contrast``   c = I / bg - 1, bg the median of the frame's 4-px border ring.
``curv_sign``  c * sign(T), T = -laplacian(G * d), d = G * |c| a blurred map of
               where the robot is (even in z); T > 0 inside the robot's
               bright-or-dark body, < 0 just outside its edges.
``curv_corr``  c * T / mean|T|: the same with the template's weight.

    python benchmarks/research/signed.py tune_spring_train tune_spring_test ... --size 112

writes ``<cache>/<name>_s<S>_signed.npy`` (N, 52 * 3) float32, cell-major.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from microdepth.physics.grids import adaptive_cells

CACHE_DIR = Path(__file__).resolve().parent.parent / "results" / "cache"
NAMES = ("contrast", "curv_sign", "curv_corr")


def signed_maps(image: np.ndarray) -> np.ndarray:
    """(S, S) prepared frame in [0, 1] -> (3, S, S) signed maps."""
    s = image.shape[0]
    ring = np.concatenate([image[:4].ravel(), image[-4:].ravel(), image[:, :4].ravel(),
                           image[:, -4:].ravel()])  # fmt: skip
    bg = float(np.median(ring))
    c = image.astype(np.float64) / max(bg, 1e-3) - 1.0
    sigma = max(1.0, s / 56.0)  # 2 px at 112 (about 0.25 um at the ROI's 0.055 um/px x 256/S)
    d = cv2.GaussianBlur(np.abs(c), (0, 0), 2 * sigma)
    t = -cv2.Laplacian(cv2.GaussianBlur(d, (0, 0), sigma), cv2.CV_64F)
    t_norm = t / max(float(np.abs(t).mean()), 1e-12)
    return np.stack([c, c * np.sign(t), c * t_norm])


def cell_means(maps: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """(K, S, S) maps, (N, 4) cells -> (N, K) means (0 for an empty cell)."""
    k, h, w = maps.shape
    integ = np.zeros((k, h + 1, w + 1))
    integ[:, 1:, 1:] = maps.cumsum(1).cumsum(2)
    r0, c0, r1, c1 = cells.T
    area = (r1 - r0) * (c1 - c0)
    total = integ[:, r1, c1] - integ[:, r0, c1] - integ[:, r1, c0] + integ[:, r0, c0]
    return np.where(area > 0, total / np.maximum(area, 1), 0.0).T


def signed_features(images: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, S, S) frames and (N, 4) robot boxes -> (N, 52 * 3) signed features."""
    out = []
    for img, box in zip(images, boxes, strict=True):
        cells = adaptive_cells(tuple(int(v) for v in box), img.shape)  # type: ignore[arg-type]
        out.append(cell_means(signed_maps(img), cells).ravel())
    return np.asarray(out, np.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="+")
    p.add_argument("--size", type=int, default=112)
    a = p.parse_args()
    for name in a.names:
        z = np.load(CACHE_DIR / f"{name}_s{a.size}.npz")
        feats = signed_features(z["images"], z["boxes"])
        np.save(CACHE_DIR / f"{name}_s{a.size}_signed.npy", feats)
        print(name, feats.shape)


if __name__ == "__main__":
    main()
