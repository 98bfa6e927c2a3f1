"""The sampled Gaussian: the one builder of its taps, and the separable filter they go through.

`gaussian_taps` serves every sampled Gaussian of the package: the focus
measures' smoothing (`microdepth.physics.focus`, sigma 1 px, 9 taps), the
signed measures' blurs (`microdepth.physics.signed`) and the correlated
noise of `microdepth.augment`. (The localisation's blur is OpenCV's own
8-bit Gaussian, `microdepth.physics.threshold.gaussian_blur_u8`.)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["gaussian_taps", "separable_filter"]


def gaussian_taps(
    sigma: float = 1.0,
    radius: int | None = None,
    *,
    normalise: bool = True,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The sampled 1-D Gaussian ``exp(-(k / sigma)^2 / 2)``, ``k = -radius..radius``.

    The one builder of sampled Gaussian taps: the focus measures' smoothing
    (sigma 1, radius 4), the signed measures' blurs and the augmentation's
    correlated noise take theirs from here. Computed in ``dtype`` on
    ``device`` with torch operations, so a traced model records them.

    Parameters
    ----------
    sigma : float
        Standard deviation, pixels (> 0).
    radius : int, optional
        Taps on each side of the centre; by default ``ceil(4 sigma)`` (the
        Gaussian truncated at four standard deviations).
    normalise : bool
        Divide by the taps' sum, so they add up to 1; otherwise the centre
        tap is 1.
    dtype, device
        Of the result and of the arithmetic.

    Returns
    -------
    (2 * radius + 1,) tensor.

    Examples
    --------
    >>> taps = gaussian_taps(1.0)
    >>> taps.shape, round(float(taps.sum()), 12), int(taps.argmax())
    (torch.Size([9]), 1.0, 4)
    """
    if not sigma > 0:
        raise ValueError(f"sigma: expected a standard deviation > 0 pixels, got {sigma}")
    r = math.ceil(4.0 * sigma) if radius is None else int(radius)
    if r < 0:
        raise ValueError(f"radius: expected >= 0 taps, got {radius}")
    k = torch.arange(-r, r + 1, dtype=dtype, device=device)
    taps = torch.exp(-0.5 * (k / sigma) ** 2)
    return taps / taps.sum() if normalise else taps


def separable_filter(images: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` images through 1-D ``taps`` (odd length, centred) along rows,
    then columns; borders reflected (reflect-101). Same shape out; ``taps`` in the
    images' dtype and device."""
    r = (taps.numel() - 1) // 2
    padded = F.pad(images, (r, r, r, r), mode="reflect")
    out = F.conv2d(padded, taps.view(1, 1, 1, -1))
    return F.conv2d(out, taps.view(1, 1, -1, 1))
