"""The typed, frozen metadata record of a z-stack reference file, validated on read."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from microdepth._errors import FieldError

__all__ = ["FORMAT", "VERSION", "ReferenceMeta"]

#: The ``format`` field every reference file carries.
FORMAT = "microdepth-zstack-reference"
#: Version of the record; a file of a later version is refused.
VERSION = 1


def _finite(name: str, value: object, *, positive: bool = False) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (positive and float(value) <= 0):  # type: ignore[arg-type]
        raise FieldError(name, "a positive finite number" if positive else "a finite number", value)
    return float(value)  # type: ignore[arg-type]


def _count(name: str, value: object, low: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise FieldError(name, f"an integer >= {low}", value)
    return value


@dataclass(frozen=True)
class ReferenceMeta:
    """What a reference file says about its stack, besides the tensors.

    Attributes
    ----------
    z0_um, z_step_um : float
        Depth of entry 0 and the step between entries (> 0), um; entry k is
        at ``z0_um + k * z_step_um``.
    n_entries : int
        Number of stack entries (>= 7).
    patch_px : int
        Side of the square patch each entry holds, working px (even, >= 32).
    bin_px : int
        Frame px per working px along each side (the patch covers
        ``patch_px * bin_px`` frame px).
    centre_px : (float, float)
        (row, col) of the patch centre in the stack's frames.
    frame_shape : (int, int)
        (H, W) of the stack's frames.
    background : float
        Background level of the stack, gray in [0, 1].
    noise : float
        Per-pixel noise standard deviation of one stack frame (working px), gray, measured
        from the frames' departure from the z-smoothed stack.
    noise_acf : tuple of 49 floats
        The noise's spatial correlation coefficients over lags of -3..3 px
        in rows and columns, row-major (1 at the centre; 0 elsewhere for
        white noise): the covariance of the least-squares sigma.
    smoothing_window : int
        Savitzky-Golay window along z, entries (odd; 1: none).
    smoothing_order : int
        Its polynomial order.
    smoothed_gain : float
        The filter's centre coefficient: the fraction of the stack noise
        variance left in a smoothed entry.
    drift_px : float
        Largest distance of the robot's centroid from its median over the
        stack, frame px.
    focus_um : float
        Depth of least RMS contrast of the stack (the focus, for a phase object).
    source : str
        Where the stack came from (a file name, "arrays").
    """

    z0_um: float
    z_step_um: float
    n_entries: int
    patch_px: int
    bin_px: int
    centre_px: tuple[float, float]
    frame_shape: tuple[int, int]
    background: float
    noise: float
    noise_acf: tuple[float, ...]
    smoothing_window: int
    smoothing_order: int
    smoothed_gain: float
    drift_px: float
    focus_um: float
    source: str = "arrays"

    def __post_init__(self) -> None:
        _finite("z0_um", self.z0_um)
        _finite("z_step_um", self.z_step_um, positive=True)
        _count("n_entries", self.n_entries, 7)
        if _count("patch_px", self.patch_px, 32) % 2:
            raise FieldError("patch_px", "an even number of pixels", self.patch_px)
        _count("bin_px", self.bin_px, 1)
        for name in ("centre_px", "frame_shape"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or len(value) != 2:
                raise FieldError(name, "a pair of numbers", value)
        for v in self.centre_px:
            _finite("centre_px", v)
        for v in self.frame_shape:
            _count("frame_shape", v, 1)
        _finite("background", self.background, positive=True)
        _finite("noise", self.noise, positive=True)
        if not isinstance(self.noise_acf, tuple) or len(self.noise_acf) != 49:
            raise FieldError(
                "noise_acf", "49 correlation coefficients (7 x 7 lags)", self.noise_acf
            )
        for v in self.noise_acf:
            _finite("noise_acf", v)
        if _count("smoothing_window", self.smoothing_window, 1) % 2 == 0:
            raise FieldError("smoothing_window", "an odd number of entries", self.smoothing_window)
        _count("smoothing_order", self.smoothing_order, 0)
        gain = _finite("smoothed_gain", self.smoothed_gain, positive=True)
        if gain > 1.0:
            raise FieldError("smoothed_gain", "a number in (0, 1]", self.smoothed_gain)
        _finite("drift_px", self.drift_px)
        _finite("focus_um", self.focus_um)
        if not isinstance(self.source, str):
            raise FieldError("source", "a string", self.source)

    @property
    def z_max_um(self) -> float:
        """Depth of the last entry, um."""
        return self.z0_um + (self.n_entries - 1) * self.z_step_um

    def to_json(self) -> dict[str, Any]:
        """The record as a JSON object, ``format`` and ``version`` first."""
        record = asdict(self)
        record["centre_px"] = list(self.centre_px)
        record["frame_shape"] = list(self.frame_shape)
        record["noise_acf"] = list(self.noise_acf)
        return {"format": FORMAT, "version": VERSION, **record}

    @classmethod
    def from_json(cls, record: Mapping[str, Any]) -> ReferenceMeta:
        """The record of `to_json`; `FieldError` naming the first bad or missing field."""
        if not isinstance(record, Mapping):
            raise FieldError("metadata", "a JSON object", record)
        if record.get("format") != FORMAT:
            raise FieldError("format", f"'{FORMAT}'", record.get("format"))
        version = record.get("version")
        if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= VERSION:
            raise FieldError("version", f"an integer from 1 to {VERSION}", version)
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(record) - set(names) - {"format", "version"})
        if unknown:
            raise FieldError(unknown[0], f"one of the fields {names}", record[unknown[0]])
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in record:
                if f.name == "source":
                    continue
                raise FieldError(f.name, "present", None)
            value = record[f.name]
            if f.name in ("centre_px", "frame_shape", "noise_acf"):
                if not isinstance(value, list | tuple):
                    raise FieldError(f.name, "a list of numbers", value)
                value = tuple(value)
            values[f.name] = value
        return cls(**values)
