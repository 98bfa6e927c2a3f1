"""Reading frames and datasets from disk, and writing results.

Frames come back as float32 (H, W) gray arrays in [0, 1] whatever their file
type, bit depth or colour layout. Numbers written as text are read by one rule,
`parse_number`, by every reader here and by the command line.
"""

from microdepth.io._datasets import read_dataset
from microdepth.io._frames import (
    FRAME_SUFFIXES,
    TIFF_SUFFIXES,
    list_frames,
    quiet_opencv,
    read_frame,
    read_image,
    read_stack,
    read_tiff_page,
    stack_frames,
    tiff_page_count,
    to_gray,
)
from microdepth.io._index import DatasetIndex
from microdepth.io._numbers import looks_like_number, parse_number
from microdepth.io._writers import atomic_write_text, write_csv

__all__ = [
    "FRAME_SUFFIXES",
    "TIFF_SUFFIXES",
    "DatasetIndex",
    "atomic_write_text",
    "list_frames",
    "looks_like_number",
    "parse_number",
    "quiet_opencv",
    "read_dataset",
    "read_frame",
    "read_image",
    "read_stack",
    "read_tiff_page",
    "stack_frames",
    "tiff_page_count",
    "to_gray",
    "write_csv",
]
