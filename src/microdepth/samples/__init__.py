"""Six real brightfield frames of one OTMR microrobot, shipped for checks and demos.

Robot 16 ("Body-Ball with long spring") of the OTMR dataset (Wei & Zhang,
"A Dataset and Benchmarks for Deep Learning-Based Optical Microrobot Pose
and Depth Perception", MARSS 2025), as published in its public repository:
256x256 regions of interest of a z-stepped recording with a 100x oil
objective. Frame numbers are positions in the recording; depth labels are
not published, so these frames check preprocessing, localisation and the
simulator's realism, not depth accuracy.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["real_frame_paths"]


def real_frame_paths() -> list[Path]:
    """Paths of the six shipped real frames, in recording order."""
    root = resources.files(__name__)
    return sorted(Path(str(p)) for p in root.iterdir() if p.name.endswith(".jpg"))
