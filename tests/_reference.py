"""Plain per-cell NumPy/OpenCV focus measures: the independent reference for the tests."""

from __future__ import annotations

import cv2
import numpy as np

_R101 = cv2.BORDER_REFLECT_101


def reference_maps(frame_255: np.ndarray) -> dict[str, np.ndarray]:
    """Whole-frame maps with OpenCV, intensities in [0, 255] (float64)."""
    f = np.asarray(frame_255, np.float64)
    smooth = cv2.GaussianBlur(f, (9, 9), 1.0, borderType=_R101)
    lap = cv2.filter2D(
        smooth, -1, np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], np.float64), borderType=_R101
    )
    gx = cv2.Sobel(f, cv2.CV_64F, 1, 0, ksize=3, borderType=_R101)
    gy = cv2.Sobel(f, cv2.CV_64F, 0, 1, ksize=3, borderType=_R101)
    brenner = np.full(f.shape, np.nan)
    brenner[:, :-2] = (f[:, 2:] - f[:, :-2]) ** 2
    return {
        "log": np.abs(lap),
        "ten": gx**2 + gy**2,
        "brenner": brenner,
        "grad": np.sqrt(gx**2 + gy**2),
    }


def reference_cell(
    frame_255: np.ndarray, maps: dict[str, np.ndarray], mask: np.ndarray
) -> np.ndarray:
    """The six measures of one cell given by a boolean mask."""
    if not mask.any():
        return np.zeros(6)
    values = np.asarray(frame_255, np.float64)[mask]
    levels = np.clip(np.rint(values), 0, 255).astype(np.int64)
    p = np.bincount(levels, minlength=256) / levels.size
    p = p[p > 0]
    entropy = float(-(p * np.log2(p)).sum())
    bren = maps["brenner"][mask]
    bren = bren[~np.isnan(bren)]
    return np.array(
        [
            entropy,
            maps["log"][mask].mean(),
            maps["ten"][mask].mean(),
            bren.mean() if bren.size else 0.0,
            values.var(),
            maps["grad"][mask].max(),
        ]
    )


def reference_features(frame_255: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """(N, 6) features for cells (N, 4); each pixel goes to the first cell holding it."""
    h, w = frame_255.shape
    maps = reference_maps(frame_255)
    taken = np.zeros((h, w), bool)
    out = np.zeros((len(cells), 6))
    for k, (r0, c0, r1, c1) in enumerate(np.asarray(cells)):
        mask = np.zeros((h, w), bool)
        mask[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = True
        mask &= ~taken
        taken |= mask
        out[k] = reference_cell(frame_255, maps, mask)
    return out
