"""``microdepth train``: fit a model (see `microdepth.train`)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from microdepth import _json
from microdepth.cli._args import (
    add_device_option,
    fraction,
    image_size,
    nonnegative_float,
    nonnegative_int,
    nonzero_float,
    positive_float,
    positive_int,
)
from microdepth.cli._paths import check_output_folder
from microdepth.cli._threads import add_threads_option, start_threads
from microdepth.train import GAUSSIAN_LOSSES, TrainConfig, load_config, train

# option name on the command line -> TrainConfig field
_FLAGS = {
    "data": "data",
    "z_step": "z_step_um",
    "model": "model",
    "grid": "grid",
    "measures": "measures",
    "fusion": "fusion",
    "weights": "weights",
    "out": "out",
    "recipe": "recipe",
    "epochs": "epochs",
    "time_limit": "time_limit_min",
    "image_size": "image_size",
    "batch_size": "batch_size",
    "lr": "lr",
    "weight_decay": "weight_decay",
    "split": "split",
    "fraction": "fraction",
    "seed": "seed",
    "head": "head",
    "gaussian_loss": "gaussian_loss",
    "ensemble": "ensemble",
    "device": "device",
    "amp": "amp",
    "num_workers": "num_workers",
    "threads": "threads",
    "robot": "simulate_robot",
    "n_simulated": "simulate_n",
    "no_preprocess": "preprocess",
    "roi_size": "roi_size",
    "no_resume": "resume",
    "no_progress": "progress",
}


def _data_options(p: argparse.ArgumentParser) -> None:
    """Where the frames come from and how they are split and prepared."""
    p.add_argument("--data", help="dataset: OTMR folder, CSV manifest or TIFF stack")
    p.add_argument(
        "--z-step",
        type=nonzero_float,
        help="z step (um) of a TIFF z-stack whose metadata gives none",
    )
    p.add_argument(
        "--split",
        choices=("random", "blocked"),
        help="random frames, or blocks that go to one split whole: whole z-scans, or in one "
        "scan bands of contiguous depth (5 %% of the range, at least 5 frames each) "
        "(default random)",
    )
    p.add_argument(
        "--fraction", type=fraction, help="share of the training split used, (0, 1] (default 1)"
    )
    p.add_argument(
        "--seed",
        type=nonnegative_int,
        help="seed of the split, initialisation and shuffling (default 42)",
    )
    p.add_argument("--robot", help="robot to simulate when --data is not given")
    p.add_argument(
        "--n-simulated", type=positive_int, help="frames to simulate without --data, 2 or more"
    )
    p.add_argument(
        "--roi-size", type=image_size, help="ROI cropped around the robot, px (default 256)"
    )
    p.add_argument(
        "--no-preprocess", action="store_const", const=False, help="only resize the frames"
    )


def _model_options(p: argparse.ArgumentParser) -> None:
    """The model, its input and its physics branch."""
    p.add_argument(
        "--model",
        help="model name (microdepth models); default: the recipe's (accurate on a CPU: "
        "resnet-small; otherwise resnet50; paper: physics-resnet50)",
    )
    p.add_argument("--grid", help="physics grid: adaptive (default) or uniform:N")
    p.add_argument(
        "--measures",
        choices=("paper", "signed"),
        help="physics measures per cell: paper (default: the six focus measures) or signed "
        "(those and two odd in z, which tell the side of focus)",
    )
    p.add_argument(
        "--fusion",
        choices=("concat", "mlp", "gated"),
        help="how a physics-<backbone> model joins its physics features: concat (the paper's; "
        "default of --recipe paper), mlp (LayerNorm, Linear, GELU, Linear to 64 first) or "
        "gated (mlp times a gate that starts at 0: the model starts as its backbone; "
        "default of --recipe accurate)",
    )
    p.add_argument("--weights", help="none (default), imagenet (local torch cache only) or PATH")
    p.add_argument(
        "--image-size",
        type=image_size,
        help="network input side (default: the recipe's; 96 for accurate on a CPU, else 224)",
    )


def _recipe_options(p: argparse.ArgumentParser) -> None:
    """How the run optimises and for how long."""
    p.add_argument(
        "--recipe",
        choices=("accurate", "paper"),
        help="optimisation settings: accurate (default) or paper (the paper's training)",
    )
    p.add_argument(
        "--epochs",
        type=positive_int,
        help="training epochs (default 20; accurate on a CPU: a 10 min budget instead)",
    )
    p.add_argument(
        "--time-limit",
        type=positive_float,
        metavar="MINUTES",
        help="train for this much wall-clock time (the epochs, not the set-up; at most 10080, "
        "7 days), the learning rate schedule fitted to it; validated every epoch and at the "
        "end. An interrupted run resumes with the time it had left",
    )
    p.add_argument("--batch-size", type=positive_int, help="global batch size (default 16)")
    p.add_argument(
        "--lr", type=positive_float, help="peak learning rate (default: accurate 2e-3, paper 1e-3)"
    )
    p.add_argument(
        "--weight-decay",
        type=nonnegative_float,
        help="weight decay (default: accurate 0.05, none on norms and biases; paper 0)",
    )


def _uncertainty_options(p: argparse.ArgumentParser) -> None:
    """The head and the ensemble that give each prediction a sigma."""
    p.add_argument(
        "--head",
        choices=("point", "gaussian"),
        help="point (default: depth, MSE) or gaussian (depth and log-variance)",
    )
    p.add_argument(
        "--gaussian-loss",
        choices=GAUSSIAN_LOSSES,
        help="loss of --head gaussian: detached (default: the mean by MSE, the variance by the "
        "Gaussian NLL with the mean held fixed), beta-nll (beta 0.5) or nll (plain)",
    )
    p.add_argument(
        "--ensemble",
        type=positive_int,
        metavar="K",
        help="train K members (seeds S, S+1, ...) stored as one checkpoint; sigma from their "
        "spread (and their own variances with --head gaussian)",
    )


def _run_options(p: argparse.ArgumentParser) -> None:
    """The run folder, device, resuming and output."""
    p.add_argument("--out", help="run folder (default runs/train)")
    p.add_argument("-c", "--config", help="YAML file of options; flags given here override it")
    add_device_option(p, default=None, what="training runs")
    p.add_argument("--amp", action="store_const", const=True, help="mixed precision on CUDA")
    p.add_argument("--num-workers", type=nonnegative_int, help="DataLoader workers (default 0)")
    add_threads_option(p)
    p.add_argument(
        "--no-resume",
        action="store_const",
        const=False,
        help="start a new run, replacing an earlier run in --out (its model, last checkpoint "
        "and run.json)",
    )
    p.add_argument("--no-progress", action="store_const", const=False, help="no progress bars")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train a depth model; resumes an interrupted run in --out",
        description=(
            "Train a depth regressor. --recipe accurate (default): AdamW, warm-up and cosine "
            "learning rate, standardised targets, weight averaging, depth-preserving "
            "augmentation; on a CPU resnet-small at 96 px for at most 10 min. "
            "--recipe paper: the paper's Adam, lr 1e-3, 20 epochs, physics-resnet50 at 224 px. "
            "The model of the best validation MSE is kept. Without --data, frames are "
            "simulated first. "
            "--head gaussian or --ensemble K give every prediction a sigma of its own, "
            "calibrated on the validation split. "
            "Running the same command again resumes after the last finished epoch. For "
            "several GPUs or processes: torchrun --nproc-per-node N -m microdepth train ..."
        ),
    )
    _data_options(p)
    _model_options(p)
    _recipe_options(p)
    _uncertainty_options(p)
    _run_options(p)
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """TrainConfig defaults, overridden by ``-c`` YAML, overridden by explicit flags."""
    values: dict[str, Any] = load_config(args.config) if args.config else {}
    for flag, name in _FLAGS.items():
        value = getattr(args, flag, None)
        if value is not None:
            values[name] = value
    return TrainConfig.from_dict(values, source=args.config or "options")


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    check_output_folder(cfg.out)
    cfg.threads = start_threads(cfg.threads)
    result = train(cfg)
    summary = {
        "run_dir": str(result.run_dir),
        "ensemble": [str(m.run_dir) for m in result.members],
        "checkpoint": str(result.checkpoint),
        "best_epoch": result.best_epoch,
        "best_val_mse": result.best_val_mse,
        "test": result.test_metrics,
    }
    if args.json:
        print(_json.dumps(summary))
    else:
        test = result.test_metrics
        line = f"best epoch {result.best_epoch}, val MSE {result.best_val_mse:.4g} um^2"
        if test:
            line += f"; test MSE {test['mse']:.4g} um^2, R^2 {test['r2']:.4f} (n={test['n']})"
        print(line)
        if test and test.get("n_sigma"):
            print(
                f"test calibration: {100 * test['coverage_68']:.1f} % inside the 68 % interval, "
                f"{100 * test['coverage_95']:.1f} % inside the 95 % interval"
            )
        print(f"checkpoint: {result.checkpoint}", file=sys.stderr)
    return 0
