"""The checkpoint's metadata record: `CheckpointMeta` and the records it holds, every field checked.

`CheckpointMeta` is the typed form of the JSON object a checkpoint file
keeps under its ``microdepth`` metadata key (`microdepth._checkpoint` reads
and writes the file): the `ModelSpec`, the preprocessing and uncertainty
records, the training data and split, the `RunMetrics` and, in a training
checkpoint, the `ResumeState`. `CheckpointMeta.from_json` checks every
field once; a value outside its range is a `CheckpointError` naming the
file and the field.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, TypeVar

import numpy as np

from microdepth._errors import ConfigError, FieldError, InputError
from microdepth.calibration import Uncertainty, unfitted_uncertainty
from microdepth.data import Preprocessing, Split
from microdepth.models import DepthRegressor, model_spec

__all__ = [
    "CheckpointError",
    "CheckpointMeta",
    "EnsembleMember",
    "ModelSpec",
    "ResumeState",
    "RunMetrics",
]


class CheckpointError(InputError):
    """A checkpoint file that is missing, corrupt, pickled or does not fit the model."""

    def __init__(self, source: object, problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


# ----------------------------------------------------------------------------
# the metadata record
# ----------------------------------------------------------------------------
_R = TypeVar("_R")


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


def _optional_number(
    name: str, value: object, expected: str, *, positive: bool = False
) -> float | None:
    """None, or a finite float (> 0 with ``positive``); ``FieldError`` otherwise."""
    if value is None:
        return None
    number = float(value) if _is_number(value) else math.nan  # type: ignore[arg-type]
    if not math.isfinite(number) or (positive and number <= 0):
        raise FieldError(name, expected, value)
    return number


def _record(cls: type[_R], value: object, name: str) -> _R:
    """``cls(**value)`` for a JSON object; keys it does not know are left out."""
    if not isinstance(value, Mapping):
        raise FieldError(name, "a JSON object", value)
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    try:
        return cls(**{k: v for k, v in value.items() if k in known})
    except FieldError as exc:
        where = f"{name}.{exc.field}" if name else exc.field
        raise FieldError(where, exc.expected, exc.got) from None
    except TypeError as exc:  # a field without a default is missing
        raise FieldError(name, f"a record with {sorted(known)}", value) from exc


@dataclass(frozen=True)
class ModelSpec:
    """What rebuilds a checkpoint's architecture: `create_model` name and kwargs.

    Attributes
    ----------
    name : str
        The canonical model name (`microdepth.models.resolve_model_name`).
    kwargs : dict
        Keyword arguments of `create_model` (``image_size``, ``grid``,
        ``head``...).
    ensemble : int
        Number of members K of a `microdepth.models.DeepEnsemble`, 1 for a
        single model.
    """

    name: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    ensemble: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise FieldError("name", "a model name", self.name)
        if not isinstance(self.kwargs, Mapping):
            raise FieldError("kwargs", "a JSON object of create_model arguments", self.kwargs)
        if isinstance(self.ensemble, bool) or not isinstance(self.ensemble, int | np.integer):
            raise FieldError("ensemble", "an integer >= 1 (members)", self.ensemble)
        if self.ensemble < 1:
            raise FieldError("ensemble", "an integer >= 1 (members)", self.ensemble)
        object.__setattr__(self, "kwargs", dict(self.kwargs))
        object.__setattr__(self, "ensemble", int(self.ensemble))

    @classmethod
    def of(cls, model: DepthRegressor) -> ModelSpec:
        """The spec of a model built by `create_model` (or an ensemble of them)."""
        return _record(cls, model_spec(model), "model")

    @property
    def own_sigma(self) -> bool:
        """Whether the model gives each prediction a sigma (a Gaussian head, an ensemble)."""
        return self.kwargs.get("head", "point") == "gaussian" or self.ensemble > 1

    def to_dict(self) -> dict[str, Any]:
        """The JSON record (`microdepth.models.model_spec`'s form)."""
        out: dict[str, Any] = {"name": self.name, "kwargs": dict(self.kwargs)}
        if self.ensemble > 1:
            out["ensemble"] = self.ensemble
        return out


@dataclass(frozen=True)
class EnsembleMember:
    """One member run of an ensemble: where it is, its seed and how it did."""

    run_dir: str
    init_seed: int
    best_epoch: int
    best_val_mse: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_dir": self.run_dir,
            "init_seed": self.init_seed,
            "best_epoch": self.best_epoch,
            "best_val_mse": self.best_val_mse,
        }


def _history(value: object, name: str) -> tuple[dict[str, float], ...]:
    if not isinstance(value, list | tuple) or not all(isinstance(h, Mapping) for h in value):
        raise FieldError(name, "a list of per-epoch records", value)
    return tuple({str(k): v for k, v in h.items()} for h in value)


@dataclass(frozen=True)
class RunMetrics:
    """How a run went: its best epoch, the selection score and the per-epoch history.

    Attributes
    ----------
    best_epoch : int
        1-based epoch of the kept weights (0: none yet).
    best_val_mse : float or None
        Validation MSE of that epoch, um^2 (None when unknown).
    selection : str
        The score the best epoch was chosen on (``val_mse`` or ``val_nll``).
    history : tuple of dict
        One record per finished epoch (``epoch``, ``train_mse``, ``val_mse``,
        ``seconds``, and the NLLs of a Gaussian head).
    best_val_nll : float or None
        Validation NLL of the best epoch (Gaussian heads).
    members : tuple of EnsembleMember
        The member runs of an ensemble.
    """

    best_epoch: int
    best_val_mse: float | None = None
    selection: str = "val_mse"
    history: tuple[dict[str, float], ...] = ()
    best_val_nll: float | None = None
    members: tuple[EnsembleMember, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.best_epoch, bool) or not isinstance(self.best_epoch, int | np.integer):
            raise FieldError("best_epoch", "an integer >= 0", self.best_epoch)
        if self.best_epoch < 0:
            raise FieldError("best_epoch", "an integer >= 0", self.best_epoch)
        object.__setattr__(self, "best_epoch", int(self.best_epoch))
        for name in ("best_val_mse", "best_val_nll"):
            value = getattr(self, name)
            if value is not None and not _is_number(value):
                raise FieldError(name, "a number or null", value)
            if value is not None:
                object.__setattr__(self, name, float(value) if math.isfinite(value) else None)
        object.__setattr__(self, "history", _history(self.history, "history"))
        members = tuple(
            m if isinstance(m, EnsembleMember) else _record(EnsembleMember, m, f"members.{k}")
            for k, m in enumerate(self.members)
        )
        object.__setattr__(self, "members", members)

    def to_dict(self) -> dict[str, Any]:
        """The JSON record (``best_val_nll`` and ``members`` only where they apply)."""
        out: dict[str, Any] = {
            "best_epoch": self.best_epoch,
            "best_val_mse": self.best_val_mse,
            "selection": self.selection,
            "history": [dict(h) for h in self.history],
        }
        if self.best_val_nll is not None:
            out["best_val_nll"] = self.best_val_nll
        if self.members:
            out["members"] = [m.to_dict() for m in self.members]
        return out


@dataclass(frozen=True)
class ResumeState:
    """What a training checkpoint adds to resume after its epoch.

    Attributes
    ----------
    optimizer : dict
        The optimizer's JSON state (`optimizer_tensors`; its tensors are
        under ``optimizer.`` in the file).
    history : tuple of dict
        The per-epoch records so far.
    best_epoch : int
        The best epoch so far (0: none).
    best_val : float
        Its selection score (``inf`` when there is none).
    elapsed_s : float
        Seconds of the run's time budget the finished epochs used (0 for a
        run without one, or written before it was kept).
    """

    optimizer: dict[str, Any]
    history: tuple[dict[str, float], ...] = ()
    best_epoch: int = 0
    best_val: float = math.inf
    elapsed_s: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.optimizer, Mapping) or "param_groups" not in self.optimizer:
            raise FieldError("optimizer", "an optimizer state with param_groups", self.optimizer)
        object.__setattr__(self, "history", _history(self.history, "history"))
        best = math.inf if self.best_val is None else self.best_val
        if not _is_number(best):
            raise FieldError("best_val", "a number or null", self.best_val)
        object.__setattr__(self, "best_val", float(best))
        elapsed = _optional_number("elapsed_s", self.elapsed_s, "a number >= 0 (s)")
        if elapsed is None or elapsed < 0:
            raise FieldError("elapsed_s", "a number >= 0 (s)", self.elapsed_s)
        object.__setattr__(self, "elapsed_s", elapsed)


def _depth_range(value: object) -> tuple[float, float] | None:
    if value is None:
        return None
    expected = "[lo, hi] in um with lo <= hi, or null"
    if not isinstance(value, list | tuple) or len(value) != 2:
        raise FieldError("depth_range_um", expected, value)
    lo, hi = (_optional_number("depth_range_um", v, expected) for v in value)
    if lo is None or hi is None or lo > hi:
        raise FieldError("depth_range_um", expected, value)
    return (lo, hi)


@dataclass(frozen=True)
class CheckpointMeta:
    """A checkpoint's metadata record (see the module docstring for the JSON keys).

    Attributes
    ----------
    model : ModelSpec
    preprocessing : Preprocessing
        JSON key ``preprocess``.
    uncertainty : Uncertainty
    grid : str or None
        Physics grid of a physics model.
    depth_range_um : (lo, hi) or None
        Smallest and largest training depth, um.
    robot_span_px : float or None
        The most room one robot takes in the training frames, frame px.
    data : str or None
        The training dataset, an absolute path.
    z_step_um : float or None
        The z step given for a TIFF z-stack without one.
    split : Split or None
        The run's train/val/test split.
    data_fingerprint : str or None
        `microdepth.data.dataset_fingerprint` of ``data`` when the run was
        trained (None: unknown).
    metrics : RunMetrics or None
    epoch : int or None
        The epoch the weights are from.
    weights_init : str or None
        Where the initial weights came from.
    versions : dict of str to str
        Library versions of the writer.
    config : dict or None
        The training settings (`microdepth.train.TrainConfig.to_dict`).
    resume : ResumeState or None
        Set in a training checkpoint (``last.safetensors``).
    """

    model: ModelSpec
    preprocessing: Preprocessing
    uncertainty: Uncertainty
    grid: str | None = None
    depth_range_um: tuple[float, float] | None = None
    robot_span_px: float | None = None
    data: str | None = None
    z_step_um: float | None = None
    split: Split | None = None
    data_fingerprint: str | None = None
    metrics: RunMetrics | None = None
    epoch: int | None = None
    weights_init: str | None = None
    versions: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] | None = None
    resume: ResumeState | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "depth_range_um", _depth_range(self.depth_range_um))
        span = _optional_number(
            "robot_span_px", self.robot_span_px, "a number > 0 (px) or null", positive=True
        )
        object.__setattr__(self, "robot_span_px", span)
        step = _optional_number(
            "z_step_um", self.z_step_um, "a number > 0 (um) or null", positive=True
        )
        object.__setattr__(self, "z_step_um", step)
        for name in ("grid", "data", "weights_init", "data_fingerprint"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, str):
                raise FieldError(name, "a string or null", value)
        if self.epoch is not None and (
            isinstance(self.epoch, bool) or not isinstance(self.epoch, int) or self.epoch < 0
        ):
            raise FieldError("epoch", "an integer >= 0 or null", self.epoch)

    def replace(self, **changes: Any) -> CheckpointMeta:
        """A copy with some fields changed (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_json(cls, record: Mapping[str, Any], *, source: object = "metadata") -> CheckpointMeta:
        """The record of a parsed JSON object; every field checked, older records completed.

        Raises
        ------
        CheckpointError
            Naming ``source``, the field and what it may hold.
        """
        try:
            return cls._from_json(record)
        except FieldError as exc:
            raise CheckpointError(
                source, f"metadata field '{exc.field}' must be {exc.expected}, got {exc.got!r}"
            ) from None

    @classmethod
    def _from_json(cls, record: Mapping[str, Any]) -> CheckpointMeta:
        model = _record(ModelSpec, record.get("model"), "model")
        # Checkpoints of the first versions had no preprocessing record: the defaults.
        pre_record = record.get("preprocess")
        if pre_record is None:
            pre_record = {"image_size": model.kwargs.get("image_size", 224)}
        metrics = record.get("metrics")
        metrics = None if metrics is None else _record(RunMetrics, metrics, "metrics")
        # ... and none of how their sigma was formed (nor one written during training).
        uncertainty = record.get("uncertainty")
        if uncertainty is None:
            best = None if metrics is None else metrics.best_val_mse
            uncertainty = unfitted_uncertainty(own_sigma=model.own_sigma, best_val_mse=best)
        else:
            uncertainty = _record(Uncertainty, uncertainty, "uncertainty")
        split = record.get("split")
        if split is not None:
            try:
                split = Split.from_dict(split)
            except (ConfigError, TypeError, ValueError) as exc:
                raise FieldError("split", "a train/val/test split", f"({exc})") from None
        resume = None
        if record.get("optimizer") is not None:
            resume = _record(ResumeState, record, "")
        versions = record.get("versions") or {}
        if not isinstance(versions, Mapping):
            raise FieldError("versions", "a JSON object of library versions", versions)
        config = record.get("config")
        if config is not None and not isinstance(config, Mapping):
            raise FieldError("config", "a JSON object of training settings", config)
        return cls(
            model=model,
            preprocessing=_record(Preprocessing, pre_record, "preprocess"),
            uncertainty=uncertainty,
            grid=record.get("grid"),
            depth_range_um=record.get("depth_range_um"),
            robot_span_px=record.get("robot_span_px"),
            data=record.get("data"),
            z_step_um=record.get("z_step_um"),
            split=split,
            data_fingerprint=record.get("data_fingerprint"),
            metrics=metrics,
            epoch=record.get("epoch"),
            weights_init=record.get("weights_init"),
            versions={str(k): str(v) for k, v in versions.items()},
            config=None if config is None else dict(config),
            resume=resume,
        )

    def to_json(self) -> dict[str, Any]:
        """The JSON object `from_json` reads back (``format`` and ``version`` left out)."""
        out: dict[str, Any] = {
            "model": self.model.to_dict(),
            "preprocess": self.preprocessing.to_dict(),
            "uncertainty": self.uncertainty.to_dict(),
            "grid": self.grid,
            "depth_range_um": None if self.depth_range_um is None else list(self.depth_range_um),
            "robot_span_px": self.robot_span_px,
            "data": self.data,
            "z_step_um": self.z_step_um,
            "split": None if self.split is None else self.split.to_dict(),
            "data_fingerprint": self.data_fingerprint,
            "metrics": None if self.metrics is None else self.metrics.to_dict(),
            "epoch": self.epoch,
            "weights_init": self.weights_init,
            "versions": dict(self.versions),
            "config": self.config,
        }
        if self.resume is not None:
            out["optimizer"] = self.resume.optimizer
            out["history"] = [dict(h) for h in self.resume.history]
            out["best_epoch"] = self.resume.best_epoch
            out["best_val"] = self.resume.best_val
            out["elapsed_s"] = self.resume.elapsed_s
        return out
