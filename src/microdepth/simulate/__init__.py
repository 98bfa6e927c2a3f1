"""Wave-optics simulator of brightfield frames of transparent microrobots at known depth.

The sample (`Robot`, `Pose`: signed-distance geometry in resist), the optics
(`Optics`: objective, condenser, spectrum, sampling) and the camera (`Camera`:
illumination field, noise, quantisation) are separate objects; a `Microscope`
combines them. `render` and `render_scan` make frames; `simulate_dataset`
writes z-scans in the OTMR layout. `depth_crlb` gives the physical limit of
depth precision, the Cramer-Rao lower bound on z of a simulated setup, built
on the generic Fisher machinery of `fisher_information`.
"""

from microdepth.simulate._camera import Camera, IlluminationField
from microdepth.simulate._crlb import (
    NUISANCE,
    BinnedBound,
    BoundSettings,
    DepthBound,
    DerivativeSteps,
    bound_per_bin,
    depth_crlb,
    plot_bound,
    write_bound,
)
from microdepth.simulate._dataset import RANGES, DatasetSummary, simulate_dataset
from microdepth.simulate._fisher import (
    PixelNoise,
    binned_fisher,
    central_jacobian,
    crlb,
    fisher_information,
    fisher_matrix,
    resize_weights,
)
from microdepth.simulate._optics import PRESETS, Imager, Optics, exit_spectrum, source_points
from microdepth.simulate._render import Microscope, Sample, Scan, render, render_scan
from microdepth.simulate._sample import (
    Box,
    Capsule,
    Cylinder,
    Helix,
    Pose,
    Robot,
    Sphere,
    create_robot,
    list_robots,
    occupancy_slices,
    register_robot,
)

__all__ = [
    "NUISANCE",
    "PRESETS",
    "RANGES",
    "BinnedBound",
    "BoundSettings",
    "Box",
    "Camera",
    "Capsule",
    "Cylinder",
    "DatasetSummary",
    "DepthBound",
    "DerivativeSteps",
    "Helix",
    "IlluminationField",
    "Imager",
    "Microscope",
    "Optics",
    "PixelNoise",
    "Pose",
    "Robot",
    "Sample",
    "Scan",
    "Sphere",
    "binned_fisher",
    "bound_per_bin",
    "central_jacobian",
    "create_robot",
    "crlb",
    "depth_crlb",
    "exit_spectrum",
    "fisher_information",
    "fisher_matrix",
    "list_robots",
    "occupancy_slices",
    "plot_bound",
    "register_robot",
    "render",
    "render_scan",
    "resize_weights",
    "simulate_dataset",
    "source_points",
    "write_bound",
]
