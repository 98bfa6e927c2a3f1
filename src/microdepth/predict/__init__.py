"""Prediction: depth, sigma and status of raw frames from a checkpoint, and CSV output.

`DepthEstimator` runs exactly the path of training: the frame goes through
`microdepth.data.prepare_frame` with the preprocessing record the checkpoint
holds (`microdepth.physics.preprocess.preprocess_frame` with its ROI and output
size, or a plain resize), then the model, physics branch included, in its
inference form (`microdepth.models.inference_form`: batch norms folded into
the convolutions, the faster memory layout; the same depths to float32
rounding). Every prediction carries

``depth_um``
    the model's depth;
``sigma_um``
    its standard deviation, as the checkpoint's ``uncertainty`` record
    says (`microdepth.calibration.calibrated_sigma`): a Gaussian head's or an
    ensemble's own sigma calibrated on the validation split, or a point
    model's validation RMSE;
``status``
    ``ok``, or why the depth should not steer a robot: ``no_robot``,
    ``multiple``, ``cut_by_edge`` (`microdepth.physics.quality.assess_frame`, judged
    on the raw frame before the model runs); ``no_robot`` also when the
    physics branch's localisation (`microdepth.physics.locate_robots`) finds
    no robot on the network image, whatever the raw frame showed, so that
    ``ok`` always comes with ``found``; or ``out_of_range`` (the depth lies
    beyond the training depth range stored in the checkpoint by more than
    its sigma explains: `microdepth.physics.quality.out_of_range_status` at a tail
    probability of 1 %). The checks apply in that order, the first refusal
    wins. The depth and sigma are reported either way, for inspection; a
    controller reads them only when the status is ``ok``.

With a z-stack reference of the robot (``reference=``, a
`microdepth.reference.ZStackReference`), each frame's depth is also refined
against the stack from the network's depth (``refined_depth_um``,
``refined_sigma_um``, ``match_chi2``, ``match_r2``, ``refined``); a poor
match keeps the network's depth with ``refined=False``. The status is the
network's either way.

`DepthEstimator.stream` is the one path of frames to predictions: frames
as they come (a list, a generator, a live source), prepared one by one and
run through the model in batches, a frame that cannot be used reported in
its place, with a constant-velocity Kalman filter (`microdepth.tracking`)
optional. `DepthEstimator.track` runs it with the filter over a sequence of
frames, refused frames only predicting.

`predict_files` reads frame files, folders and TIFF stacks page by page,
keeps every good row when some files or pages are bad and lists the bad
ones. The records it returns live in `microdepth._predictions`; the ONNX
export in `microdepth.export`.

Modules: ``_estimator`` (`DepthEstimator`), ``_stream`` (the batching loop,
`StreamFrame`, `Streamed`), ``_frames`` (raw frames checked, files read
page by page, the frame check's thread), ``_files`` (`predict_files`).
"""

from microdepth._predictions import (
    CSV_COLUMNS,
    TRACK_COLUMNS,
    BatchPrediction,
    FailedInput,
    FramePrediction,
    PredictionTable,
)
from microdepth.predict._estimator import DepthEstimator, Frame
from microdepth.predict._files import predict_files
from microdepth.predict._stream import Streamed, StreamFrame, StreamPrediction, stream_frames

__all__ = [
    "CSV_COLUMNS",
    "TRACK_COLUMNS",
    "BatchPrediction",
    "DepthEstimator",
    "FailedInput",
    "Frame",
    "FramePrediction",
    "PredictionTable",
    "StreamFrame",
    "StreamPrediction",
    "Streamed",
    "predict_files",
    "stream_frames",
]
