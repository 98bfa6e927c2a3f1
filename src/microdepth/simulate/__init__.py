"""Wave-optics simulator of brightfield frames of transparent microrobots at known depth.

The sample (`Robot`, `Pose`: signed-distance geometry in resist), the optics
(`Optics`: objective, condenser, spectrum, sampling) and the camera (`Camera`:
illumination field, noise, quantisation) are separate objects; a `Microscope`
combines them. `render` and `render_scan` make frames; `simulate_dataset`
writes z-scans in the OTMR layout.
"""

from microdepth.simulate._camera import Camera, IlluminationField
from microdepth.simulate._dataset import RANGES, DatasetSummary, simulate_dataset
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
    "PRESETS",
    "RANGES",
    "Box",
    "Camera",
    "Capsule",
    "Cylinder",
    "DatasetSummary",
    "Helix",
    "IlluminationField",
    "Imager",
    "Microscope",
    "Optics",
    "Pose",
    "Robot",
    "Sample",
    "Scan",
    "Sphere",
    "create_robot",
    "exit_spectrum",
    "list_robots",
    "occupancy_slices",
    "register_robot",
    "render",
    "render_scan",
    "simulate_dataset",
    "source_points",
]
