"""The paper's physics branch, one module per section of the method.

- `microdepth.physics.preprocess`: Wiener denoise, threshold, Canny, centroid,
  the ROI around the robot and its resize (the paper's preprocessing).
- `microdepth.physics.threshold`: the threshold on the deviation from the
  background, the rough look at a shrunk copy, and `LocalisationSettings`,
  the one record of the localisation's settings.
- `microdepth.physics.grids`: robot localisation and the adaptive grid (fine
  cells on the robot, coarse on the background) or a uniform one.
- `microdepth.physics.focus`: the six focus measures, their definitions and
  torch reference; `microdepth.physics._kernels` is their compiled pooled kernel.
- `microdepth.physics.gaussian`: the one builder of sampled Gaussian taps.
- `microdepth.physics.signed`: the two measures odd in z (the side of focus).
- `microdepth.physics.branch`: frames to boxes to cells to features, and the
  `PhysicsBranch` module the fused models use (fusion itself:
  `microdepth.models`).
- `microdepth.physics.quality`: the refusal checks (`no_robot`, `multiple`,
  `cut_by_edge`) on the same localisation, and `out_of_range` (from
  `microdepth.physics._range`).
"""

from microdepth.physics.branch import (
    MEASURES,
    FeatureTable,
    PhysicsBranch,
    extract_features,
    feature_names,
    features_for_files,
    locate_robots,
    measure_names,
)

__all__ = [
    "MEASURES",
    "FeatureTable",
    "PhysicsBranch",
    "extract_features",
    "feature_names",
    "features_for_files",
    "locate_robots",
    "measure_names",
]
