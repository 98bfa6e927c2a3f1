"""Batched prediction of a model over a dataset of ``(image, depth_um)`` pairs.

Training (validation, calibration, test), evaluation and the studies all
run a model over a dataset the same way: `predict_distribution`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from microdepth.models import DepthRegressor

__all__ = ["autocast", "predict_arrays", "predict_distribution"]


@contextmanager
def autocast(device: torch.device, enabled: bool) -> Iterator[None]:
    """Mixed precision (float16) on CUDA when ``enabled``; nothing on other devices."""
    if enabled and device.type == "cuda":
        with torch.autocast(device_type="cuda", dtype=torch.float16):
            yield
    else:
        yield


def predict_arrays(model: nn.Module, dataset: Any, **options: Any) -> tuple[np.ndarray, np.ndarray]:
    """Run ``model`` over a dataset of ``(image, depth_um)`` pairs: the depths only.

    ``options`` are `predict_distribution`'s keywords (``batch_size`` and
    ``device`` required; ``amp``, ``progress``, ``desc``), without ``with_sigma``.

    Returns
    -------
    predicted, true : (N,) float64 ndarrays, in dataset order.
    """
    pred, _, true = predict_distribution(model, dataset, with_sigma=False, **options)
    return pred, true


def predict_distribution(
    model: nn.Module,
    dataset: Any,
    *,
    batch_size: int,
    device: torch.device,
    amp: bool = False,
    progress: bool = False,
    desc: str = "predict",
    with_sigma: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depths and the model's own sigmas over a dataset of ``(image, depth_um)`` pairs.

    Returns
    -------
    predicted, sigma, true : (N,) float64 ndarrays, in dataset order
        ``sigma`` is `DepthRegressor.predict_with_sigma`'s (NaN for a point
        head; all NaN when ``with_sigma`` is False), before calibration
        (`calibrated_sigma`).
    """
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    preds: list[np.ndarray] = []
    sigmas: list[np.ndarray] = []
    trues: list[np.ndarray] = []
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for images, depth in tqdm(loader, desc=desc, disable=not progress, leave=False):
            with autocast(device, amp):
                x = images.to(device)
                if with_sigma and isinstance(model, DepthRegressor):
                    out, sig = model.predict_with_sigma(x)
                else:
                    out = model(x)
                    sig = torch.full_like(out, float("nan"))
            preds.append(out.float().cpu().numpy())
            sigmas.append(sig.float().cpu().numpy())
            trues.append(np.asarray(depth, dtype=np.float64))
    model.train(was_training)
    if not preds:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    return (
        np.concatenate(preds).astype(np.float64),
        np.concatenate(sigmas).astype(np.float64),
        np.concatenate(trues),
    )
