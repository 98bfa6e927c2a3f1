"""Wave-optics simulator of brightfield frames of transparent microrobots at known depth.

The sample (`Robot`, `Pose`: signed-distance geometry in resist), the optics
(`Optics`: objective, condenser, spectrum, sampling) and the camera (`Camera`:
illumination field, noise, quantisation) are separate objects; a `Microscope`
combines them. `render` and `render_scan` make frames; `simulate_dataset`
writes z-scans in the OTMR layout. `depth_crlb` gives the physical limit of
depth precision, the Cramer-Rao lower bound on z of a simulated setup, built
on the generic Fisher machinery of `fisher_information`; `dataset_setup`
says which simulated setup a dataset's bound is for (its `simulation.json`,
or the nearest simulated robot to real frames) and `setup_bound` computes it.
"""

from microdepth.simulate._bins import BinnedBound, bin_depths, bound_per_bin, depths_in_bins
from microdepth.simulate._camera import Camera, IlluminationField
from microdepth.simulate._crlb import (
    NUISANCE,
    BoundSettings,
    DepthBound,
    DerivativeSteps,
    depth_crlb,
    write_bound,
)
from microdepth.simulate._dataset import RANGES, DatasetSummary, simulate_dataset
from microdepth.simulate._fisher import (
    ROUNDING_EPS,
    PixelNoise,
    binned_fisher,
    central_difference,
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
from microdepth.simulate._setups import (
    SIMULATION_RECORD,
    FrameShape,
    RobotMatch,
    SimulatedSetup,
    dataset_setup,
    frame_shape,
    nearest_setup,
    recorded_setup,
    setup_bound,
)

__all__ = [
    "NUISANCE",
    "PRESETS",
    "RANGES",
    "ROUNDING_EPS",
    "SIMULATION_RECORD",
    "BinnedBound",
    "BoundSettings",
    "Box",
    "Camera",
    "Capsule",
    "Cylinder",
    "DatasetSummary",
    "DepthBound",
    "DerivativeSteps",
    "FrameShape",
    "Helix",
    "IlluminationField",
    "Imager",
    "Microscope",
    "Optics",
    "PixelNoise",
    "Pose",
    "Robot",
    "RobotMatch",
    "Sample",
    "Scan",
    "SimulatedSetup",
    "Sphere",
    "bin_depths",
    "binned_fisher",
    "bound_per_bin",
    "central_difference",
    "central_jacobian",
    "create_robot",
    "crlb",
    "dataset_setup",
    "depth_crlb",
    "depths_in_bins",
    "exit_spectrum",
    "fisher_information",
    "fisher_matrix",
    "frame_shape",
    "list_robots",
    "nearest_setup",
    "occupancy_slices",
    "recorded_setup",
    "register_robot",
    "render",
    "render_scan",
    "resize_weights",
    "setup_bound",
    "simulate_dataset",
    "source_points",
    "write_bound",
]
