"""microdepth: depth of transparent optical microrobots from one brightfield frame.

Six focus measures pooled on an adaptive grid around the robot, fused with CNN
features before the final regression layer, plus a wave-optics simulator so
that every command runs without recorded data.
"""

__version__ = "0.1.0"
