"""Depth near the physical limit from a recorded z-stack of the robot (a look-up table).

Optical tweezers hold a robot at a fixed tilt: it turns in the plane and
shifts, but a z-stack of it taken by stepping the stage is then an exact
model of what the camera sees at every depth. `ZStackReference` registers a
stack to the robot, checks it, smooths it along z and stores it
(safetensors plus `ReferenceMeta`); `ZStackReference.refine` registers a
frame to it (turn and shift), finds the misfit's minimum over depth and
returns the refined depth with its own sigma and the match quality, or the
start depth when the match is poor. See docs/reference.md.
"""

from microdepth.reference._build import StackModel, build_stack, read_stack_frames
from microdepth.reference._checks import MIN_ENTRIES, StackError
from microdepth.reference._meta import ReferenceMeta
from microdepth.reference._reference import MAX_CHI2, SEARCH_UM, ReferenceError, ZStackReference
from microdepth.reference._refine import Refinement
from microdepth.reference._register import Pose2D

__all__ = [
    "MAX_CHI2",
    "MIN_ENTRIES",
    "SEARCH_UM",
    "Pose2D",
    "ReferenceError",
    "ReferenceMeta",
    "Refinement",
    "StackError",
    "StackModel",
    "ZStackReference",
    "build_stack",
    "read_stack_frames",
]
