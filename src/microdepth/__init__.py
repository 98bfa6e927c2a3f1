"""microdepth: depth of transparent optical microrobots from one brightfield frame.

Six focus measures pooled on an adaptive grid around the robot, fused with CNN
features before the final regression layer, plus a wave-optics simulator so
that every command runs without recorded data.
"""

import importlib
import os

__version__ = "0.1.0"

# Idle OpenMP threads of torch sleep instead of spinning, so that a thread that lost its
# core to another program does not leave the others burning theirs at every barrier
# (docs/performance.md, "Threads under load"). OpenMP reads this once, when torch loads
# it: here is before any module of the package imports torch. A value already set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


# Heavy modules (torch, torchvision) load on first use so that ``import
# microdepth`` stays light.
_LAZY = {
    "extract_features": "microdepth.physics",
    "adaptive_grid": "microdepth.physics.grids",
    "create_model": "microdepth.models",
    "list_models": "microdepth.models",
    "DepthEstimator": "microdepth.predict",
}


__all__ = ["__version__", *_LAZY]


def __dir__() -> list[str]:
    return sorted(__all__)


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'microdepth' has no attribute {name!r}")
