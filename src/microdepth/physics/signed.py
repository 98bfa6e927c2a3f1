"""Signed focus measures: per-cell measures that are odd in z, so they tell the side of focus.

The six focus measures of `microdepth.physics.focus` are even in the defocus z: they
say how far the robot is from focus, not on which side. Near focus a thin
phase object's intensity follows the transport-of-intensity equation,
``I(z) / I0 ~ 1 - (z / k) laplacian(phi)``: its contrast against the
background changes sign across focus. Two per-pixel maps use that, both
dimensionless, and are pooled as cell means on any `microdepth.physics.focus.Partition`:

``contrast``
    ``c = I / bg - 1``, ``bg`` the median of the frame's pixels outside the
    robot box (of the whole frame when the box covers it).
``curvature``
    ``c * T / mean|T|``, ``T = -laplacian(G_s * (G_2s * |c|))``: the contrast
    weighted by the curvature of a blurred map of where the robot is (even in
    z, as it is built from ``|c|``). ``T > 0`` over the robot's body and
    ``< 0`` just outside its edges, so the cell mean follows the sign of
    ``-z laplacian(phi)`` whatever the local sign of the curvature.

``s = max(1, S / 24)`` px for an ``S`` px frame (about 0.6 um on the 256 px
ROI at 0.055 um/px, a tenth of the robot's box there): the scale of the
robot's own body, chosen on the tuning set's near-focus Spearman correlation
against S / 56 and S / 12. Torch operations only, so the maps follow the
frames' device and trace.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from microdepth.physics.focus import Partition
from microdepth.physics.gaussian import gaussian_taps, separable_filter

__all__ = ["SIGNED_METRICS", "signed_features", "signed_maps"]

#: Names of the signed measures, in feature order.
SIGNED_METRICS = ("contrast", "curvature")

_MIN_BACKGROUND = 1e-3  # a background darker than this (in [0, 1]) is taken as this


def _blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, H, W), radius 4 sigma, borders reflected (reflect-101)."""
    radius = min(math.ceil(4.0 * sigma), x.shape[-1] - 1, x.shape[-2] - 1)
    taps = gaussian_taps(sigma, radius, dtype=x.dtype, device=x.device)
    return separable_filter(x[:, None], taps)[:, 0]


def _laplacian(x: torch.Tensor) -> torch.Tensor:
    """5-point Laplacian of (B, H, W), borders reflected."""
    kernel = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]], dtype=x.dtype)
    y = F.pad(x[:, None], (1, 1, 1, 1), mode="reflect")
    return F.conv2d(y, kernel.to(x.device).view(1, 1, 3, 3))[:, 0]


def background_level(frames: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Median intensity outside each robot box: (B, H, W), (B, 4) -> (B,).

    The median of the whole frame where the box covers every pixel.
    """
    b, h, w = frames.shape
    bx = boxes.to(device=frames.device, dtype=torch.int64)
    rows = torch.arange(h, device=frames.device)
    cols = torch.arange(w, device=frames.device)
    in_r = (rows[None] >= bx[:, :1]) & (rows[None] < bx[:, 2:3])  # (B, H)
    in_c = (cols[None] >= bx[:, 1:2]) & (cols[None] < bx[:, 3:4])  # (B, W)
    inside = in_r[:, :, None] & in_c[:, None, :]
    outside = frames.masked_fill(inside, float("nan")).reshape(b, -1)
    bg = torch.nanmedian(outside, dim=1).values
    whole = frames.reshape(b, -1).median(dim=1).values
    return torch.where(torch.isnan(bg), whole, bg)


def signed_maps(frames: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """The two signed per-pixel maps of a batch.

    Parameters
    ----------
    frames : (B, H, W) float tensor in [0, 1]
    boxes : (B, 4) int robot boxes (row0, col0, row1, col1)

    Returns
    -------
    (B, 2, H, W) float32: the contrast ``c`` and the curvature-weighted
    contrast, in `SIGNED_METRICS` order (dimensionless).
    """
    x = frames.to(torch.float32)
    bg = background_level(x, boxes).clamp(min=_MIN_BACKGROUND)
    c = x / bg[:, None, None] - 1.0
    sigma = max(1.0, min(x.shape[-2:]) / 24.0)
    where = _blur(c.abs(), 2.0 * sigma)
    t = -_laplacian(_blur(where, sigma))
    t_norm = t / t.abs().mean(dim=(1, 2), keepdim=True).clamp(min=1e-12)
    return torch.stack((c, c * t_norm), dim=1)


def cell_means(maps: torch.Tensor, partition: Partition) -> torch.Tensor:
    """Mean of (B, K, H, W) maps over each cell of a partition: (B, N, K), 0 for an empty cell.

    Block sums come from an integral image (float64) read at the block
    edges, then are summed into cells.
    """
    b, k, _, w = maps.shape
    re = partition.row_edges.to(maps.device)
    ce = partition.col_edges.to(maps.device)
    cells = partition.block_cell.to(maps.device)
    n_r, n_c, n = re.shape[1] - 1, ce.shape[1] - 1, partition.num_cells
    integ = F.pad(maps.to(torch.float64).cumsum(-1).cumsum(-2), (1, 0, 1, 0))  # (B, K, H+1, W+1)
    at_rows = integ.gather(2, re[:, None, :, None].expand(b, k, n_r + 1, w + 1))
    at = at_rows.gather(3, ce[:, None, None, :].expand(b, k, n_r + 1, n_c + 1))
    block = at[:, :, 1:, 1:] - at[:, :, :-1, 1:] - at[:, :, 1:, :-1] + at[:, :, :-1, :-1]
    area = (re[:, 1:] - re[:, :-1])[:, :, None] * (ce[:, 1:] - ce[:, :-1])[:, None, :]
    per_block = torch.cat((block, area[:, None].to(torch.float64)), 1).reshape(b, k + 1, -1)
    index = cells.reshape(b, 1, -1).expand(b, k + 1, n_r * n_c)
    sums = per_block.new_zeros((b, k + 1, n + 1)).scatter_add_(2, index, per_block)[..., :n]
    means = sums[:, :k] / sums[:, k:].clamp(min=1.0)
    return means.transpose(1, 2).to(torch.float32)


def signed_features(
    frames: torch.Tensor, partition: Partition, boxes: torch.Tensor
) -> torch.Tensor:
    """Signed measures pooled per cell: (B, H, W) frames in [0, 1] -> (B, N, 2) float32.

    ``boxes`` (B, 4) are the robot boxes the background is estimated around;
    the partition gives the cells (any grid).
    """
    return cell_means(signed_maps(frames, boxes), partition)
