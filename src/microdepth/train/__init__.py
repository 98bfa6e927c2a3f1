"""Training: fit a depth regressor on a dataset, with checkpoints, resume and DDP.

`train` takes a `TrainConfig` and returns a `RunResult`; the command line only
builds the config. The recipe defaults are the paper's: Adam, learning rate
1e-3, 20 epochs, MSE loss, batch 16, and the model of the epoch with the
lowest validation MSE is kept.

A run folder holds

``model.safetensors``
    the best model so far (self-contained: architecture, grid, physics
    statistics, preprocessing, metrics; see `microdepth._checkpoint`);
``last.safetensors``
    the last finished epoch with the optimizer state, for resuming;
``run.json``
    the final config, the split, seed, the dataset's fingerprint, library
    versions, device, per-epoch history and the test-split metrics of the
    best model (`TrainRecord`);
``.lock``
    held by the training process writing the folder; a second one is
    refused, naming the first one's pid.

Uncertainty: ``head="gaussian"`` trains a mean and a log-variance
(`gaussian_loss`: by default the mean by the squared error and the
variance by the Gaussian NLL with the mean held fixed, so the variance
cannot stall the mean) and keeps the epoch of lowest validation NLL;
``ensemble=K`` trains K members (initialisation and shuffling seeds
``seed``, ``seed + 1``, ...; one split) into ``member<k>/`` and writes them
as one checkpoint. After training the sigma is calibrated on the validation
split (`fit_uncertainty`) and the record stored in the checkpoint, together
with the training depth range, so a prediction can be refused outside it.

Every file is written atomically (a temporary file, then ``os.replace``), so
an interruption (Ctrl-C, a kill, a lost node) at any moment leaves the last
finished epoch intact; running the same command again resumes after it
(a run with a time budget resumes with the time it had left: the finished
epochs' share of the budget is kept in ``last.safetensors``). A
run is resumed only with the settings it was started with
(`TrainConfig.identity`); other settings are refused before anything is
written, and ``resume=False`` replaces the earlier run, saying so. The run
folder is made once the inputs (data, weights) have been read.

One object owns a run (`microdepth.train._run.TrainingRun`): its config,
data, fit state, device and place in a distributed run, with one method per
stage: data set-up, build or resume, the epochs (per epoch one pass over the
training frames, validation, the best weights kept in memory, saving), and
the finish (the sigma's calibration, the test split, the final checkpoint
and ``run.json``), one finish for single models and ensembles alike.

Distributed data parallel: launch with ``torchrun --nproc-per-node N
-m microdepth train ...``. ``batch_size`` is the *global* batch, split
evenly over the processes, and the shuffling is identical to a one-process
run, so N processes take the same optimisation steps as one (BatchNorm
statistics aside: they are per process unless CUDA SyncBatchNorm is used,
which this module switches on for multi-GPU runs).
"""

from microdepth.train._config import IDENTITY_FIELDS, TrainConfig, load_config
from microdepth.train._losses import GAUSSIAN_LOSSES, gaussian_loss, gaussian_nll
from microdepth.train._pretrain import PretrainSettings, pretrain, publish
from microdepth.train._record import (
    RUN_FILE,
    TrainRecord,
    TrainRecordError,
    changed_settings,
    reusable,
)
from microdepth.train._run import RunResult
from microdepth.train._setup import robot_span_px
from microdepth.train._trainer import train

__all__ = [
    "GAUSSIAN_LOSSES",
    "IDENTITY_FIELDS",
    "RUN_FILE",
    "PretrainSettings",
    "RunResult",
    "TrainConfig",
    "TrainRecord",
    "TrainRecordError",
    "changed_settings",
    "gaussian_loss",
    "gaussian_nll",
    "load_config",
    "pretrain",
    "publish",
    "reusable",
    "robot_span_px",
    "train",
]
