"""Reading frames and datasets from disk, and writing results.

Frames come back as float32 (H, W) gray arrays in [0, 1] whatever their file
type, bit depth or colour layout.
"""

from microdepth.io._datasets import (
    DatasetIndex,
    read_dataset,
    read_stack,
    read_tiff_page,
)
from microdepth.io._frames import (
    FRAME_SUFFIXES,
    list_frames,
    read_frame,
    read_image,
    stack_frames,
    to_gray,
)
from microdepth.io._writers import atomic_write_text, write_csv

__all__ = [
    "FRAME_SUFFIXES",
    "DatasetIndex",
    "atomic_write_text",
    "list_frames",
    "read_dataset",
    "read_frame",
    "read_image",
    "read_stack",
    "read_tiff_page",
    "stack_frames",
    "to_gray",
    "write_csv",
]
