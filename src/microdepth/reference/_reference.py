"""`ZStackReference`: a recorded z-stack of one robot pose that refines depths of frames."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from microdepth._errors import ConfigError, FieldError, InputError, with_source
from microdepth.io import to_gray
from microdepth.reference._build import (
    MAX_DRIFT_PX,
    SMOOTH_UM,
    WORK_PX,
    StackModel,
    bin_patch,
    border_level,
    build_stack,
    crop,
    read_stack_frames,
    robot_centroid,
)
from microdepth.reference._meta import ReferenceMeta
from microdepth.reference._refine import Refinement, StackSampler, refine_patch

__all__ = ["FLOOR_STEPS", "MAX_CHI2", "SEARCH_UM", "ReferenceError", "ZStackReference"]

#: A match whose residual variance exceeds this many times the noise's is poor.
MAX_CHI2 = 5.0
#: How far (um) from the start depth the entries are searched.
SEARCH_UM = 1.5
#: The table's own error, in z steps, added to the noise's sigma in quadrature
#: (interpolation between entries, smoothing, the camera's fixed pattern).
FLOOR_STEPS = 0.05
_META_KEY = "reference"


class ReferenceError(InputError):
    """A reference file that cannot be read, with the file named."""

    def __init__(self, source: object, problem: str) -> None:
        self.source, self.problem = str(source), problem
        super().__init__(with_source(source, problem))


class ZStackReference:
    """A robot's z-stack, registered and smoothed: refines the depth of frames of that robot.

    Build one with `from_arrays` (frames and their depths), `from_stack` (a
    TIFF z-stack or an OTMR folder of one pose) or `load` (a file written by
    `save`), then call `refine` on raw frames.

    Parameters
    ----------
    model : StackModel
        Entries, z-slopes and metadata (`microdepth.reference.build_stack`).
    max_chi2 : float
        A match with a larger residual-to-noise variance ratio keeps the start.
    search_um : float
        With a start depth, the entries within this distance are searched.
    floor_steps : float
        The table's own error in z steps, added to each sigma in quadrature.
    """

    def __init__(
        self,
        model: StackModel,
        *,
        max_chi2: float = MAX_CHI2,
        search_um: float = SEARCH_UM,
        floor_steps: float = FLOOR_STEPS,
    ) -> None:
        if not (math.isfinite(floor_steps) and floor_steps >= 0):
            raise ConfigError(f"floor_steps must be a number >= 0, got {floor_steps!r}")
        self.floor_steps = float(floor_steps)
        if not (math.isfinite(max_chi2) and max_chi2 > 0):
            raise ConfigError(f"max_chi2 must be a positive number, got {max_chi2!r}")
        if not (math.isfinite(search_um) and search_um > 0):
            raise ConfigError(f"search_um must be a positive number of um, got {search_um!r}")
        m = model.meta
        shape = (m.n_entries, m.patch_px, m.patch_px)
        if model.entries.shape != shape or model.slopes.shape != shape:
            raise InputError(
                f"reference tensors {model.entries.shape}, {model.slopes.shape} do not match "
                f"the metadata's {shape}"
            )
        self.model = model
        self.meta = m
        self.max_chi2 = float(max_chi2)
        self.search_um = float(search_um)
        self._sampler = StackSampler(model.entries, model.slopes, m)

    @classmethod
    def from_arrays(
        cls,
        frames: np.ndarray,
        z_um: np.ndarray | list[float],
        *,
        source: object = "arrays",
        patch_px: int | None = None,
        smooth_um: float = SMOOTH_UM,
        max_drift_px: float = MAX_DRIFT_PX,
        work_px: int = WORK_PX,
        **options: Any,
    ) -> ZStackReference:
        """A reference from a (K, H, W) stack and its (K,) depths in um (`build_stack`);
        ``options`` go to the constructor."""
        model = build_stack(
            frames,
            np.asarray(z_um, np.float64),
            source=source,
            patch_px=patch_px,
            smooth_um=smooth_um,
            max_drift_px=max_drift_px,
            work_px=work_px,
        )
        return cls(model, **options)

    @classmethod
    def from_stack(
        cls,
        path: str | os.PathLike[str],
        *,
        z_step_um: float | None = None,
        z0_um: float = 0.0,
        **options: Any,
    ) -> ZStackReference:
        """A reference from a TIFF z-stack (z from its metadata or ``z_step_um``) or an OTMR
        folder of one pose; ``options`` as `from_arrays`."""
        frames, z = read_stack_frames(path, z_step_um=z_step_um, z0_um=z0_um)
        return cls.from_arrays(frames, z, source=Path(path).name, **options)

    @property
    def z_range_um(self) -> tuple[float, float]:
        """Depths of the first and last entry, um."""
        return self.meta.z0_um, self.meta.z_max_um

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the reference as one ``.safetensors`` file with its metadata as JSON."""
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        meta = {_META_KEY: json.dumps(self.meta.to_json())}
        save_file({"entries": self.model.entries, "slopes": self.model.slopes}, tmp, metadata=meta)
        os.replace(tmp, p)
        return p

    @classmethod
    def load(cls, path: str | os.PathLike[str], **options: Any) -> ZStackReference:
        """Read a file of `save`; `ReferenceError` naming the file and its problem."""
        p = Path(path)
        if not p.is_file():
            raise ReferenceError(p, "no such reference file")
        try:
            with safe_open(str(p), framework="numpy") as f:
                record = (f.metadata() or {}).get(_META_KEY)
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as exc:  # safetensors raises several types for a bad header
            raise ReferenceError(p, f"not a reference file ({exc})") from None
        if record is None or set(tensors) != {"entries", "slopes"}:
            raise ReferenceError(p, "not a reference file (no reference metadata or tensors)")
        try:
            meta = ReferenceMeta.from_json(json.loads(record))
        except (FieldError, json.JSONDecodeError) as exc:
            raise ReferenceError(p, f"bad metadata: {exc}") from None
        try:
            return cls(StackModel(tensors["entries"], tensors["slopes"], meta), **options)
        except InputError as exc:
            raise ReferenceError(p, str(exc)) from None

    def patch_of(self, frame: np.ndarray) -> tuple[np.ndarray, tuple[int, int]] | None:
        """The (P, P) patch about the robot of a raw frame and its centre, None without a robot.

        The frame is scaled to the stack's background level by its border median.
        """
        gray = to_gray(np.asarray(frame), source="frame")
        level = border_level(gray)
        if not level > 0:
            return None
        scaled = gray * np.float32(self.meta.background / level)
        cr, cc = robot_centroid(scaled, self.meta.background)
        if cr != cr:  # NaN: nothing departs from the background
            return None
        centre = (round(cr), round(cc))
        m = self.meta
        native = crop(scaled, centre, m.patch_px * m.bin_px, m.background)
        return bin_patch(native, m.bin_px), centre

    def refine(
        self, frame: np.ndarray, start_um: float | None = None, start_sigma_um: float = math.nan
    ) -> Refinement:
        """The depth of a raw (H, W) frame of the reference's robot, refined against the stack.

        Parameters
        ----------
        frame : (H, W) or (H, W, C) array, any dtype
        start_um : float, optional
            The network's depth; the entries within ``search_um`` of it are
            searched. None searches the whole stack.
        start_sigma_um : float
            The start's sigma, reported when the frame is not refined.

        Returns
        -------
        Refinement
            ``refined=False`` (the start kept) when no robot is found, the
            start lies outside the stack, the depth lands on an end of the
            stack, or the match is poor (chi-square above ``max_chi2``).
        """
        keep = float(start_um) if start_um is not None else math.nan
        m = self.meta
        if start_um is not None and not (
            m.z0_um - self.search_um <= start_um <= m.z_max_um + self.search_um
        ):
            return Refinement(keep, start_sigma_um, False, detail="start outside the stack")
        got = self.patch_of(frame)
        if got is None:
            return Refinement(keep, start_sigma_um, False, detail="no robot found")
        patch = got[0]
        fit, chi2, r2, noise = refine_patch(self._sampler, patch, start_um, self.search_um)
        edge = 0.5 * m.z_step_um
        detail = ""
        if not fit.ok or not math.isfinite(fit.sigma_um):
            detail = "the fit did not converge"
        elif not (m.z0_um + edge <= fit.z_um <= m.z_max_um - edge):
            detail = "the depth lies at an end of the stack"
        elif chi2 > self.max_chi2:
            detail = f"poor match (chi2 {chi2:.2f} > {self.max_chi2:g})"
        pose = fit.pose
        if detail:
            return Refinement(keep, start_sigma_um, False, chi2, r2, pose, detail)
        # the noise's part; the residual's when the match is worse than the noise explains
        from_noise = fit.sigma_um * noise
        sigma = math.hypot(from_noise * math.sqrt(max(chi2, 1.0)), self.floor_steps * m.z_step_um)
        return Refinement(fit.z_um, sigma, True, chi2, r2, pose, sigma_noise_um=from_noise)
