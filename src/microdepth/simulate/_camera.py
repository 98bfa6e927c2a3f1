"""The camera: illumination field, dust, noise, gain and quantisation.

Turns a noise-free intensity image (1.0 = unobstructed illumination) into
digital numbers the way the OTMR recordings look: a background level of
about 79 DN with a smooth vertical shading and mild vignetting, a faint
low-frequency field, a few fixed dark dust spots, shot and read noise, a
slight spatial correlation of the noise (about 0.7 px, the video codec's
doing), and rounding to 8 or 16 bits with clipping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from microdepth._errors import ConfigError

__all__ = ["Camera", "IlluminationField"]


@dataclass(frozen=True)
class IlluminationField:
    """The fixed multiplicative pattern of one recording: shading, vignetting, dust.

    Attributes
    ----------
    gain : (H, W) float32 ndarray
        Relative illumination times dust transmission, about 1.0.
    dust : list of (row, col, radius_px, depth)
        The dust spots drawn into ``gain``.
    """

    gain: np.ndarray
    dust: list[tuple[float, float, float, float]]


@dataclass(frozen=True)
class Camera:
    """A scientific camera behind the microscope, in digital numbers (DN).

    Parameters
    ----------
    background_dn : float
        Mean level of the unobstructed background (8-bit DN).
    gradient : float
        Peak-to-peak linear shading across the frame, as a fraction of the level.
    gradient_angle_deg : float
        Direction of the shading (90 = top to bottom).
    vignetting : float
        Fractional darkening at the frame corners.
    low_freq : float
        Amplitude of a smooth random illumination field, as a fraction.
    n_dust : int
        Number of dark dust spots.
    dust_depth : (float, float)
        Range of the fractional darkening at a spot's centre.
    dust_radius_px : (float, float)
        Range of the spots' Gaussian radii.
    gain_e_per_dn : float
        Photo-electrons per DN (sets the shot noise).
    read_noise_e : float
        Read noise in electrons.
    correlation_px : float
        Gaussian blur (sigma, px) applied after the noise; correlates neighbours.
    bit_depth : int
        8 or 16; a 16-bit frame holds the 8-bit scale times 257.
    """

    background_dn: float = 79.0
    gradient: float = 0.10
    gradient_angle_deg: float = 90.0
    vignetting: float = 0.03
    low_freq: float = 0.01
    n_dust: int = 7
    dust_depth: tuple[float, float] = (0.12, 0.35)
    dust_radius_px: tuple[float, float] = (0.9, 1.6)
    gain_e_per_dn: float = 10.0
    read_noise_e: float = 10.0
    correlation_px: float = 0.7
    bit_depth: int = 8

    def __post_init__(self) -> None:
        if self.bit_depth not in (8, 16):
            raise ConfigError(f"camera bit_depth must be 8 or 16, got {self.bit_depth}")
        if not 0.0 < self.background_dn < 255.0:
            raise ConfigError(f"background_dn must lie in 0..255, got {self.background_dn}")
        if self.gain_e_per_dn <= 0 or self.read_noise_e < 0 or self.correlation_px < 0:
            raise ConfigError("camera gain must be > 0, read noise and correlation >= 0")
        if self.n_dust < 0:
            raise ConfigError(f"n_dust must be >= 0, got {self.n_dust}")

    def with_(self, **changes: object) -> Camera:
        """A copy with some fields changed."""
        return replace(self, **changes)  # type: ignore[arg-type]

    @property
    def max_dn(self) -> int:
        return 255 if self.bit_depth == 8 else 65535

    def illumination(self, shape: tuple[int, int], rng: np.random.Generator) -> IlluminationField:
        """Draw the fixed illumination pattern of one recording.

        Parameters
        ----------
        shape : (H, W)
        rng : numpy Generator

        Returns
        -------
        IlluminationField
        """
        n_rows, n_cols = shape
        rows = (np.arange(n_rows) - (n_rows - 1) / 2) / max(n_rows, n_cols)
        cols = (np.arange(n_cols) - (n_cols - 1) / 2) / max(n_rows, n_cols)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        a = math.radians(self.gradient_angle_deg)
        gain = 1.0 + self.gradient * (rr * math.sin(a) + cc * math.cos(a))
        gain *= 1.0 - self.vignetting * 2.0 * (rr**2 + cc**2)
        if self.low_freq:
            coarse = rng.standard_normal((4, 4))
            smooth = cv2.resize(coarse, (n_cols, n_rows), interpolation=cv2.INTER_CUBIC)
            gain *= 1.0 + self.low_freq * smooth / max(1e-9, float(np.std(smooth)))
        dust: list[tuple[float, float, float, float]] = []
        for _ in range(self.n_dust):
            r0 = float(rng.uniform(0, n_rows - 1))
            c0 = float(rng.uniform(0, n_cols - 1))
            radius = float(rng.uniform(*self.dust_radius_px))
            depth = float(rng.uniform(*self.dust_depth))
            dust.append((r0, c0, radius, depth))
            r_idx = np.arange(n_rows)[:, None]
            c_idx = np.arange(n_cols)[None, :]
            gain *= 1.0 - depth * np.exp(-((r_idx - r0) ** 2 + (c_idx - c0) ** 2) / (2 * radius**2))
        return IlluminationField(gain.astype(np.float32), dust)

    def expose(
        self,
        intensity: np.ndarray,
        field: IlluminationField,
        rng: np.random.Generator,
        *,
        flicker: float = 1.0,
    ) -> np.ndarray:
        """Record one frame.

        Parameters
        ----------
        intensity : (H, W) float ndarray
            Noise-free intensity, 1.0 = unobstructed illumination.
        field : IlluminationField
            From `illumination`, same shape.
        rng : numpy Generator
            Source of the shot and read noise.
        flicker : float
            Lamp brightness factor of this frame.

        Returns
        -------
        (H, W) uint8 or uint16 ndarray
        """
        signal_dn = np.asarray(intensity, np.float64) * field.gain * (self.background_dn * flicker)
        electrons = np.maximum(signal_dn, 0.0) * self.gain_e_per_dn
        # Gaussian approximation of Poisson shot noise: exact enough at > 100 e-
        noisy_e = electrons + rng.standard_normal(electrons.shape) * np.sqrt(
            electrons + self.read_noise_e**2
        )
        dn = noisy_e / self.gain_e_per_dn
        if self.correlation_px > 0:
            sigma = self.correlation_px
            dn = cv2.GaussianBlur(dn, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)
        if self.bit_depth == 16:
            dn = dn * 257.0
        return np.clip(np.rint(dn), 0, self.max_dn).astype(
            np.uint8 if self.bit_depth == 8 else np.uint16
        )
