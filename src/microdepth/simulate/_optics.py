"""The optics: wave propagation through the sample and partially coherent imaging.

Scalar wave optics per wavelength, in um, on a square periodic grid:

1. `exit_spectrum`: multi-slice beam propagation of a unit plane wave
   through the robot's occupancy slices, then back to the robot's reference
   plane, giving the spectrum U(f) of the exit field there.
2. `Imager`: for that spectrum, the intensity at any defocus z of an
   objective with pupil P (NA, spherical aberration) under Koehler
   illumination: an incoherent sum over source points f_s inside the
   condenser disc, I_s = |IFFT{U(f) H_z(f + f_s)}|^2 with
   H_z(f) = P(f) exp(i (kz(f) - km) eta z). Source points sit on integer
   FFT bins so a tilt is an exact pupil shift.

Depth convention: ``depth_um`` > 0 means the focal plane lies downstream of
the robot (light reaches the robot, then the focal plane), so a ball acting as
a converging lens shows its bright focal spot at positive depths and a dark
core with bright rims at negative depths.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from microdepth._errors import ConfigError

__all__ = ["PRESETS", "Imager", "Optics", "exit_spectrum", "fast_size", "source_points"]

#: Named optics presets: the illumination spectrum and the number of source points.
PRESETS: dict[str, dict[str, object]] = {
    "fast": {"wavelengths_um": (0.55,), "wavelength_weights": (1.0,), "n_source": 7},
    "hifi": {
        "wavelengths_um": (0.50, 0.57, 0.64),
        "wavelength_weights": (0.3, 0.4, 0.3),
        "n_source": 19,
    },
}


@dataclass(frozen=True)
class Optics:
    """Microscope optics: objective, condenser, illumination spectrum, sampling.

    Parameters
    ----------
    na : float
        Objective numerical aperture (100x oil: 1.2-1.4). Light beyond the
        water's index cannot reach the objective, so the effective pupil is
        capped at ``n_medium``.
    condenser_na : float
        Condenser aperture; sets the partial coherence (fringe visibility).
    wavelengths_um, wavelength_weights : tuple of float
        Illumination spectrum, summed incoherently; weights are normalised.
    n_source : int
        Number of condenser source points (1, 7, 19 or 37 make full rings).
    n_medium : float
        Refractive index of the water round the robot.
    n_oil : float
        Immersion oil index; with ``n_medium`` gives the default defocus scale.
    pixel_um : float
        Pixel size at the sample.
    defocus_scale : float or None
        eta: optical defocus per um of stage motion; None means n_medium / n_oil.
    spherical_waves : float
        Primary spherical aberration, in waves (Zernike Z(4, 0) coefficient).
    astig_waves, astig_angle_deg : float
        Primary astigmatism, in waves (coefficient of rho^2 cos 2(phi - angle),
        Zernike Z(2, 2) turned by ``astig_angle_deg`` from the rows).
    pad_factor : float
        Padded grid side over frame side, so FFT wrap-around never reaches the frame.
    patch_blur : bool
        Spread each source point over its share of the condenser disc (see `Imager`).
    """

    na: float = 1.30
    condenser_na: float = 0.25
    wavelengths_um: tuple[float, ...] = (0.55,)
    wavelength_weights: tuple[float, ...] = (1.0,)
    n_source: int = 7
    n_medium: float = 1.333
    n_oil: float = 1.515
    pixel_um: float = 0.055
    defocus_scale: float | None = None
    spherical_waves: float = 0.0
    astig_waves: float = 0.0
    astig_angle_deg: float = 0.0
    pad_factor: float = 1.5
    patch_blur: bool = True

    def __post_init__(self) -> None:
        if not 0.1 <= self.na <= 1.5:
            raise ConfigError(f"objective na must lie in 0.1..1.5, got {self.na}")
        if not 0.0 <= self.condenser_na <= self.na:
            raise ConfigError(
                f"condenser_na must lie in 0..na ({self.na}), got {self.condenser_na}"
            )
        if not self.wavelengths_um or any(not 0.2 < w < 2.0 for w in self.wavelengths_um):
            raise ConfigError(f"wavelengths_um must be in 0.2..2 um, got {self.wavelengths_um}")
        if len(self.wavelength_weights) != len(self.wavelengths_um) or any(
            w < 0 for w in self.wavelength_weights
        ):
            raise ConfigError("wavelength_weights needs one non-negative weight per wavelength")
        if self.n_source < 1:
            raise ConfigError(f"n_source must be >= 1, got {self.n_source}")
        if not 1.0 <= self.n_medium < 2.0:
            raise ConfigError(f"n_medium must lie in 1..2, got {self.n_medium}")
        if not 0.005 <= self.pixel_um <= 1.0:
            raise ConfigError(f"pixel_um must lie in 0.005..1 um, got {self.pixel_um}")
        if self.pad_factor < 1.0:
            raise ConfigError(f"pad_factor must be >= 1, got {self.pad_factor}")

    @classmethod
    def preset(cls, name: str, **overrides: object) -> Optics:
        """Optics of a named preset (`PRESETS`), with any field overridden."""
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
        fields: dict[str, object] = {**PRESETS[name], **overrides}
        return cls(**fields)  # type: ignore[arg-type]

    @property
    def eta(self) -> float:
        """Optical defocus per um of stage defocus."""
        return self.n_medium / self.n_oil if self.defocus_scale is None else self.defocus_scale

    def with_(self, **changes: object) -> Optics:
        """A copy with some fields changed."""
        return replace(self, **changes)  # type: ignore[arg-type]


def fast_size(n: int) -> int:
    """Smallest size >= n of the form 2^a or 3 * 2^a (the fastest FFT lengths)."""
    best = 4
    while best < n:
        best *= 2
    three = 6
    while three < n:
        three *= 2
    return min(best, three)


def _freqs(n: int, pixel_um: float, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 1) row and (1, n) column spatial frequencies, cycles/um, in FFT order."""
    f = torch.fft.fftfreq(n, d=pixel_um, dtype=torch.float32, device=device)
    return f[:, None], f[None, :]


def _kz_minus_km(
    f_row: torch.Tensor, f_col: torch.Tensor, n_medium: float, wavelength_um: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """kz - km (rad/um) and the propagating mask for frequencies (cycles/um), broadcast.

    Written as -2 pi f^2 / (sqrt(k^2 - f^2) + k), k = n / lambda, which keeps float32
    accurate near f = 0 where kz and km nearly cancel.
    """
    k = n_medium / wavelength_um
    f2 = f_row * f_row + f_col * f_col
    prop = f2 < k * k
    root = torch.sqrt(torch.clamp(k * k - f2, min=0.0))
    kzm = (-2.0 * math.pi) * f2 / (root + k)
    return torch.where(prop, kzm, 0.0), prop


def exit_spectrum(
    occupancy: torch.Tensor,
    *,
    dn: float,
    dz_um: float,
    z_top_um: float,
    wavelength_um: float,
    n_medium: float,
    pixel_um: float,
) -> torch.Tensor:
    """Spectrum of the field leaving the robot, referred back to its reference plane.

    Parameters
    ----------
    occupancy : (S, N, N) float32 tensor
        Partial-volume occupancy of each slice on the padded grid, first slice
        first along the light path.
    dn : float
        Index step resist minus medium.
    dz_um, z_top_um : float
        Slice thickness and exit-face position relative to the reference plane.
    wavelength_um, n_medium, pixel_um : float

    Returns
    -------
    (N, N) complex64 tensor
        ``fft2`` of the exit field (a unit plane wave has ``N * N`` at bin 0),
        evanescent components removed.
    """
    n = occupancy.shape[-1]
    device = occupancy.device
    f_row, f_col = _freqs(n, pixel_um, device)
    kzm, prop = _kz_minus_km(f_row, f_col, n_medium, wavelength_um)
    step = torch.polar(prop.to(torch.float32), (kzm * dz_um).to(torch.float32))
    k0 = 2.0 * math.pi / wavelength_um
    field = torch.ones((n, n), dtype=torch.complex64, device=device)
    spec = torch.fft.fft2(field)
    for j in range(occupancy.shape[0]):
        phase = occupancy[j] * float(k0 * dn * dz_um)
        field = torch.fft.ifft2(spec) * torch.polar(torch.ones_like(phase), phase)
        spec = torch.fft.fft2(field) * step
    back = torch.polar(prop.to(torch.float32), (-kzm * z_top_um).to(torch.float32))
    return spec * back


def source_points(
    condenser_na: float, wavelength_um: float, *, n_points: int, df: float
) -> tuple[np.ndarray, np.ndarray]:
    """Condenser source points on integer FFT bins, with weights.

    Points fill the condenser disc of radius ``condenser_na / wavelength_um``
    in equal-area rings (1, then 6, 12, 18 ... points), each rounded to the
    nearest frequency bin; points falling on the same bin are merged.

    Parameters
    ----------
    condenser_na, wavelength_um : float
    n_points : int
        Requested number of points (rounded to full rings: 1, 7, 19, 37, ...).
    df : float
        Frequency bin, cycles/um.

    Returns
    -------
    bins : (S, 2) int64 ndarray
        (row, col) bin offsets of the source points.
    weights : (S,) float64 ndarray
        Weights summing to 1.
    """
    n_rings = 0
    while 1 + 3 * n_rings * (n_rings + 1) < n_points:
        n_rings += 1
    total = 1 + 3 * n_rings * (n_rings + 1)
    radius_bins = condenser_na / wavelength_um / df
    pts: dict[tuple[int, int], float] = {(0, 0): 1.0}
    for ring in range(1, n_rings + 1):
        inner = math.sqrt((1 + 3 * ring * (ring - 1)) / total)
        outer = math.sqrt((1 + 3 * ring * (ring + 1)) / total)
        r = radius_bins * (2.0 / 3.0) * (outer**3 - inner**3) / (outer**2 - inner**2)
        count = 6 * ring
        for k in range(count):
            a = 2.0 * math.pi * (k + 0.5 * (ring % 2 == 0)) / count
            key = (round(r * math.sin(a)), round(r * math.cos(a)))
            pts[key] = pts.get(key, 0.0) + 1.0
    bins = np.array(sorted(pts), dtype=np.int64)
    weights = np.array([pts[tuple(b)] for b in bins.tolist()], dtype=np.float64)
    return bins, weights / weights.sum()


def _aberration(
    optics: Optics, rho: torch.Tensor, f_row: torch.Tensor, f_col: torch.Tensor
) -> torch.Tensor | None:
    """Pupil phase (rad) of the spherical aberration and astigmatism on ``rho``'s grid, or None."""
    if not (optics.spherical_waves or optics.astig_waves):
        return None
    r2 = torch.clamp(rho, max=1.0) ** 2
    phase = None
    if optics.spherical_waves:
        zernike = 6.0 * r2 * r2 - 6.0 * r2 + 1.0
        phase = (2.0 * math.pi * optics.spherical_waves) * zernike
    if optics.astig_waves:
        phi = torch.atan2(f_col, f_row) - math.radians(optics.astig_angle_deg)
        astig = (2.0 * math.pi * optics.astig_waves) * r2 * torch.cos(2.0 * phi)
        phase = astig if phase is None else phase + astig
    return phase


class Imager:
    """Partially coherent imaging of one exit spectrum at many depths, one wavelength.

    Parameters
    ----------
    optics : Optics
    wavelength_um : float
    grid : int
        Side N of the padded grid of the exit spectrum.
    device : torch.device

    Notes
    -----
    The coherent field passes at most the frequencies within
    (NA + NA_c) / lambda, and the intensity twice that, far below the grid's
    Nyquist limit at 0.055 um pixels. The field is therefore formed on a
    smaller grid M (the same period, coarser pixels) holding the whole
    intensity band without aliasing, and the summed intensity is brought back
    to the N grid by exact band-limited (Fourier) interpolation, multiplied on
    the way by the pixel's integration transfer function sinc^2.

    A few source points stand for a continuous condenser disc. Tilting the
    illumination by df moves a defocused image sideways by about
    eta z lambda df / n_medium, so each point's share of the disc (radius
    NA_c / (lambda sqrt(S))) smears its image over a disc of radius
    a = |eta z| NA_c / (n_medium sqrt(S)). With ``patch_blur`` the summed
    intensity is convolved with that disc (transfer 2 J1(2 pi f a) / (2 pi f a)),
    which removes the S-fold copies of focal spots that bare points give at
    large defocus and costs nothing extra.
    """

    def __init__(self, optics: Optics, wavelength_um: float, grid: int, device: torch.device):
        self.optics = optics
        self.wavelength_um = wavelength_um
        self.grid = grid
        self.device = device
        df = 1.0 / (grid * optics.pixel_um)
        na_eff = min(optics.na, optics.n_medium)
        bins, weights = source_points(
            optics.condenser_na, wavelength_um, n_points=optics.n_source, df=df
        )
        reach = na_eff / wavelength_um / df + float(np.max(np.abs(bins)) if bins.size else 0)
        self.compute = min(grid, fast_size(math.ceil(4.0 * reach) + 4))
        m = self.compute
        # frequencies of the compute grid, in bins, FFT order
        idx = torch.fft.fftfreq(m, d=1.0 / m, dtype=torch.float64, device=device).round()
        self._idx = idx.long()
        shift = torch.as_tensor(bins, dtype=torch.float32, device=device)
        idx32 = idx.to(torch.float32)
        f_row = (idx32[None, :, None] + shift[:, 0, None, None]) * df  # (S, M, 1)
        f_col = (idx32[None, None, :] + shift[:, 1, None, None]) * df  # (S, 1, M)
        kzm, prop = _kz_minus_km(f_row, f_col, optics.n_medium, wavelength_um)
        cut = na_eff / wavelength_um
        rho = torch.sqrt(f_row * f_row + f_col * f_col) / cut
        # a one-bin soft edge keeps the pupil from ringing on the grid
        self._pupil = torch.clamp((1.0 - rho) * (cut / df) + 0.5, 0.0, 1.0) * prop
        self._kz = kzm * optics.eta
        self._ab = _aberration(optics, rho, f_row, f_col)
        self._weights = torch.as_tensor(weights, dtype=torch.float32, device=device)
        self.source_bins = bins
        self.source_weights = weights
        # transfer functions on the half spectrum of the compute grid (rows in FFT order)
        f_rows = (self._idx.to(torch.float64) * df)[:, None]
        f_cols = (torch.arange(m // 2 + 1, device=device, dtype=torch.float64) * df)[None, :]
        sinc_r = torch.special.sinc(f_rows * optics.pixel_um)
        sinc_c = torch.special.sinc(f_cols * optics.pixel_um)
        scale = (grid / m) ** 2
        self._mtf = (sinc_r * sinc_c * scale).to(torch.float32)
        self._f_abs = torch.sqrt(f_rows**2 + f_cols**2).to(torch.float32)
        n_eff = max(1, bins.shape[0])
        self._blur_per_um = (
            optics.eta * optics.condenser_na / (optics.n_medium * math.sqrt(n_eff))
            if optics.patch_blur and n_eff > 1
            else 0.0
        )

    def crop_spectrum(self, spectrum: torch.Tensor) -> torch.Tensor:
        """(N, N) spectrum -> (M, M) central frequencies, rescaled for the M-grid IFFT."""
        if self.compute == self.grid:
            return spectrum
        i = self._idx % self.grid
        scale = (self.compute / self.grid) ** 2
        return spectrum[i][:, i] * scale

    def intensity(
        self,
        spectrum: torch.Tensor,
        depths_um: torch.Tensor,
        shifts_um: torch.Tensor | None = None,
        *,
        chunk: int = 128,
    ) -> torch.Tensor:
        """Intensity images at several depths.

        Parameters
        ----------
        spectrum : (N, N) complex64 tensor
            Exit spectrum from `exit_spectrum`.
        depths_um : (Z,) float tensor
            Stage defocus of each frame.
        shifts_um : (Z, 2) float tensor, optional
            Lateral (row, col) displacement of the robot in each frame.
        chunk : int
            Largest number of (source, depth) fields in one batched FFT.

        Returns
        -------
        (Z, N, N) float32 tensor
            Intensity, 1.0 where no light is scattered.
        """
        m, n = self.compute, self.grid
        u = self.crop_spectrum(spectrum)
        depths = depths_um.to(self.device, torch.float32)
        z_count = depths.shape[0]
        if shifts_um is not None and bool(torch.any(shifts_um != 0)):
            df = 1.0 / (n * self.optics.pixel_um)
            f = (self._idx * df).to(torch.float32)
            sh = shifts_um.to(self.device, torch.float32)
            ramp = -2.0 * math.pi * (sh[:, 0, None, None] * f[None, :, None]
                                     + sh[:, 1, None, None] * f[None, None, :])  # fmt: skip
            u_z = u[None] * torch.polar(torch.ones_like(ramp), ramp)
        else:
            u_z = u[None].expand(z_count, m, m)
        n_src = self._kz.shape[0]
        per = max(1, chunk // n_src)
        out = torch.empty((z_count, n, n), dtype=torch.float32, device=self.device)
        for z0 in range(0, z_count, per):
            dz = depths[z0 : z0 + per]
            phase = self._kz[None] * dz[:, None, None, None]
            if self._ab is not None:
                phase = phase + self._ab[None]
            h = torch.polar(self._pupil[None].expand_as(phase), phase)
            fields = torch.fft.ifft2(u_z[z0 : z0 + per, None] * h)
            power = fields.real**2 + fields.imag**2
            inten = torch.einsum("zsrc,s->zrc", power, self._weights)
            out[z0 : z0 + per] = self._to_grid(inten, dz)
        return out

    def _to_grid(self, inten: torch.Tensor, depths: torch.Tensor) -> torch.Tensor:
        """(B, M, M) intensity on the compute grid -> (B, N, N), pixel and patch blur."""
        m, n = self.compute, self.grid
        transfer = self._mtf[None]
        if self._blur_per_um > 0.0:
            arg = (2.0 * math.pi * self._blur_per_um) * depths.abs()[:, None, None] * self._f_abs
            safe = torch.where(arg > 1e-6, arg, 1.0)
            jinc = torch.where(arg > 1e-6, 2.0 * torch.special.bessel_j1(safe) / safe, 1.0)
            transfer = transfer * jinc
        spec = torch.fft.rfft2(inten) * transfer
        if m == n:
            return torch.fft.irfft2(spec, s=(n, n))
        full = torch.zeros((inten.shape[0], n, n // 2 + 1), dtype=spec.dtype, device=spec.device)
        full[:, self._idx % n, : m // 2 + 1] = spec
        return torch.fft.irfft2(full, s=(n, n))
