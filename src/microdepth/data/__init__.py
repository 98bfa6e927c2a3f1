"""Torch datasets of labelled frames, train/val/test splits and training fractions.

A split is a set of index arrays into a `microdepth.io.DatasetIndex`, made in
one of two ways:

- ``random``: the OTMR protocol, a seeded permutation cut 90/5/5 (seed 42).
- ``blocked``: frames are grouped into blocks that go to one split whole: one
  block per z-scan when the dataset holds several scans, otherwise bands of
  contiguous depth, each 5 % of the depth range and at least 5 frames (or
  runs of consecutive frames in recording order). Neighbouring
  frames of a z-stepped recording are near-duplicates; a random split puts
  them on both sides and flatters the test error.

`training_subset` draws the nested 100/80/60/40/20 % training sets of the
data-size study from the training split only. Every draw takes an explicit
seed; nothing touches a global random state.

`prepare_frame` is the one path from a frame to a network image, driven by a
`Preprocessing` record (the one a checkpoint stores): training's
`FrameDataset`, the deployed `microdepth.predict.DepthEstimator` and the ONNX
export all prepare frames through it.
"""

from __future__ import annotations

from microdepth.data._fingerprint import dataset_fingerprint
from microdepth.data._frames import (
    FrameDataset,
    PreparedFrame,
    PreprocessChain,
    Preprocessing,
    frame_dataset,
    prepare_frame,
    split_datasets,
)
from microdepth.data._splits import (
    MIN_BLOCK_FRAMES,
    OTMR_FRACTIONS,
    SPLIT_NAMES,
    TRAINING_FRACTIONS,
    BlockedSplitError,
    Split,
    block_ids,
    split_indices,
    training_subset,
)

__all__ = [
    "MIN_BLOCK_FRAMES",
    "OTMR_FRACTIONS",
    "SPLIT_NAMES",
    "TRAINING_FRACTIONS",
    "BlockedSplitError",
    "FrameDataset",
    "PreparedFrame",
    "PreprocessChain",
    "Preprocessing",
    "Split",
    "block_ids",
    "dataset_fingerprint",
    "frame_dataset",
    "prepare_frame",
    "split_datasets",
    "split_indices",
    "training_subset",
]
