"""Checkpoint files: safetensors tensors plus one typed JSON metadata record, never pickle.

A checkpoint is one ``.safetensors`` file. Its tensors are the model's state
dict under ``model.`` (physics normalisation statistics included, as the
buffers ``physics.feature_mean`` / ``physics.feature_std``) and, in a
training checkpoint, the optimizer state under ``optimizer.``. The file's
string metadata holds one key, ``microdepth``, whose value is a JSON object,
read and written as a `CheckpointMeta`:

``format``, ``version``
    ``"microdepth-checkpoint"`` and `VERSION`;
``model``
    `ModelSpec`: ``{"name": ..., "kwargs": {...}}`` as given to
    `create_model` (the output head among the kwargs), plus ``"ensemble": K``
    for a `microdepth.models.DeepEnsemble` of K members, whose tensors are
    ``model.members.<k>.*``;
``preprocess``
    `microdepth.data.Preprocessing`: how frames were prepared (``enabled``,
    ``roi_size``, ``image_size``);
``uncertainty``
    `microdepth.calibration.Uncertainty`: how a prediction's sigma is formed;
``depth_range_um``, ``robot_span_px``
    the smallest and largest training depth (outside which a prediction is
    refused as ``out_of_range``) and the most room one robot took in the
    training frames;
``data``, ``z_step_um``, ``split``, ``data_fingerprint``
    the training dataset (an absolute path), its z step, the split and the
    dataset's fingerprint (`microdepth.data.dataset_fingerprint`; null in
    checkpoints written before it existed);
``metrics``, ``epoch``, ``config``, ...
    `RunMetrics`, the epoch of the weights, the training settings; a
    training checkpoint adds its `ResumeState`.

Reading never executes code from the file: the safetensors header is JSON,
tensors are raw bytes, and the metadata goes through ``json.loads``. A file in
PyTorch's pickle format (``torch.save``) is refused before anything is parsed.
Every field is checked once, when the record is built (`CheckpointMeta.from_json`):
a value outside its range is a `CheckpointError` naming the file and the field.
Checkpoints written before a record existed get it there too, and only there.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from microdepth import _json
from microdepth._errors import ConfigError, FieldError, InputError
from microdepth.calibration import Uncertainty, unfitted_uncertainty
from microdepth.data import Preprocessing, Split
from microdepth.models import DepthRegressor, build_model, model_spec, resolve_model_name

FORMAT = "microdepth-checkpoint"
VERSION = 1
MODEL_FILE = "model.safetensors"
LAST_FILE = "last.safetensors"
_META_KEY = "microdepth"
_MAX_HEADER = 100 * 1024 * 1024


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


def resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    """A checkpoint file, or the ``model.safetensors`` of a run folder."""
    p = Path(path)
    if p.is_dir():
        p = p / MODEL_FILE
    if not p.is_file():
        raise CheckpointError(
            p, "no such checkpoint; give a run folder holding model.safetensors or the file itself"
        )
    return p


def is_checkpoint(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a safetensors file with microdepth metadata (read: its header only)."""
    p = Path(path)
    if not p.is_file():
        return False
    try:
        _check_header(p)
        with safe_open(str(p), framework="pt", device="cpu") as fh:
            return _META_KEY in (fh.metadata() or {})
    except Exception:
        return False


def _check_header(path: Path) -> None:
    with open(path, "rb") as fh:
        head = fh.read(16)
    if len(head) >= 9:
        (n_header,) = struct.unpack("<Q", head[:8])
        if n_header <= _MAX_HEADER and n_header + 8 <= path.stat().st_size and head[8:9] == b"{":
            return  # a safetensors header; its JSON is parsed by safetensors itself
    # torch.save writes a zip archive (PK) or, in the legacy format, a pickle
    # stream (protocol byte 0x80 followed by the protocol number).
    if head[:4] == b"PK\x03\x04" or (head[:1] == b"\x80" and head[1:2] in b"\x02\x03\x04\x05"):
        raise CheckpointError(
            path,
            "is a pickled PyTorch file (torch.save); microdepth refuses pickled checkpoints "
            "because unpickling can run arbitrary code. Save tensors with safetensors instead",
        )
    if len(head) < 9:
        raise CheckpointError(path, f"is {len(head)} bytes long, too short for a checkpoint")
    raise CheckpointError(path, "is not a safetensors file (bad header); corrupt or truncated")


def write_checkpoint(
    path: str | os.PathLike[str], tensors: dict[str, torch.Tensor], meta: CheckpointMeta
) -> Path:
    """Write tensors and metadata atomically (temporary file in the same folder + ``os.replace``).

    Parameters
    ----------
    path : path
        Destination ``.safetensors`` file; its folder is created.
    tensors : dict of str to Tensor
        Saved as CPU, contiguous copies.
    meta : CheckpointMeta
        Written as strict JSON (`microdepth._json.dumps`), with ``format`` and
        ``version`` added.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    record = {"format": FORMAT, "version": VERSION, **meta.to_json()}
    text = _json.dumps(record, sort_keys=True)
    flat = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    try:
        save_file(flat, tmp, metadata={_META_KEY: text})
        os.replace(tmp, dest)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return dest


def read_checkpoint(path: str | os.PathLike[str]) -> tuple[dict[str, torch.Tensor], CheckpointMeta]:
    """Read a checkpoint written by `write_checkpoint`.

    Returns
    -------
    tensors : dict of str to Tensor (CPU)
    meta : CheckpointMeta
        The metadata record, every field checked (`CheckpointMeta.from_json`).

    Raises
    ------
    CheckpointError
        Missing, pickled, corrupt, or not a microdepth checkpoint, of a
        newer format version, or with a metadata field outside its range.
    """
    p = resolve_checkpoint(path)
    _check_header(p)
    try:
        with safe_open(str(p), framework="pt", device="cpu") as fh:
            raw_meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except Exception as exc:
        raise CheckpointError(
            p, f"corrupt safetensors data ({type(exc).__name__}: {exc})"
        ) from None
    if _META_KEY not in raw_meta:
        raise CheckpointError(p, "safetensors file without microdepth metadata; not a checkpoint")
    try:
        meta = json.loads(raw_meta[_META_KEY])
    except json.JSONDecodeError as exc:
        raise CheckpointError(p, f"metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(p, f"metadata does not describe a {FORMAT}")
    if not isinstance(meta.get("version", 0), int) or meta.get("version", 0) > VERSION:
        raise CheckpointError(
            p, f"format version {meta['version']} is newer than this microdepth reads ({VERSION})"
        )
    if not isinstance(meta.get("model"), dict) or "name" not in meta["model"]:
        raise CheckpointError(p, "metadata lacks the model architecture ('model': {'name': ...})")
    return tensors, CheckpointMeta.from_json(meta, source=p)


def model_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The model's state dict with keys prefixed ``model.``."""
    return {f"model.{k}": v for k, v in model.state_dict().items()}


def optimizer_tensors(
    optimizer: torch.optim.Optimizer,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split an optimizer state dict into tensors (``optimizer.<param>.<key>``) and JSON."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{pid}.{key}"] = value
            else:
                scalars[f"{pid}.{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer_state(
    optimizer: torch.optim.Optimizer,
    tensors: dict[str, torch.Tensor],
    state: Mapping[str, Any],
    *,
    source: object = "checkpoint",
) -> None:
    """Inverse of `optimizer_tensors` (``state`` is its JSON part, `ResumeState.optimizer`)."""
    groups: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if not name.startswith("optimizer."):
            continue
        _, pid, key = name.split(".", 2)
        groups.setdefault(int(pid), {})[key] = value
    for name, value in state.get("scalars", {}).items():
        pid, key = name.split(".", 1)
        groups.setdefault(int(pid), {})[key] = value
    try:
        optimizer.load_state_dict({"state": groups, "param_groups": state["param_groups"]})
    except (KeyError, ValueError) as exc:
        raise CheckpointError(source, f"optimizer state does not fit this model ({exc})") from None


def load_model_state(
    model: torch.nn.Module, tensors: dict[str, torch.Tensor], *, source: object = "checkpoint"
) -> None:
    """Load the ``model.`` tensors into ``model`` strictly, with a clear error on mismatch."""
    state = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:2]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:2]})")
        if wrong:
            parts.append(f"{len(wrong)} of another shape (e.g. {wrong[:2]})")
        raise CheckpointError(
            source,
            "weights do not fit the architecture named in the checkpoint: " + "; ".join(parts),
        )
    model.load_state_dict(state)


def load_model(
    path: str | os.PathLike[str], *, expect: str | None = None
) -> tuple[Any, CheckpointMeta]:
    """Rebuild the model a checkpoint describes and load its weights.

    Parameters
    ----------
    path : path
        Checkpoint file or run folder.
    expect : str, optional
        Model name the caller needs; a checkpoint of another architecture is
        refused with `CheckpointError`.

    Returns
    -------
    model : DepthRegressor
        In eval mode, on the CPU (a `microdepth.models.DeepEnsemble` for an
        ensemble checkpoint).
    meta : CheckpointMeta
        The checkpoint's metadata.
    """
    p = resolve_checkpoint(path)
    tensors, meta = read_checkpoint(p)
    spec = meta.model
    if expect is not None and resolve_model_name(expect) != spec.name:
        raise CheckpointError(p, f"holds a {spec.name} model, not {resolve_model_name(expect)}")
    return rebuild_model(tensors, spec, source=p), meta


def rebuild_model(
    tensors: dict[str, torch.Tensor], spec: ModelSpec, *, source: object = "checkpoint"
) -> Any:
    """The model ``spec`` describes with the ``model.`` ``tensors`` loaded, in eval mode, CPU.

    What `load_model` does once the file is read; a training run builds its
    best model from the weights it holds in memory this way.

    Raises
    ------
    CheckpointError
        ``spec`` names no architecture this microdepth builds, or the
        tensors do not fit it (``source`` named).
    """
    try:
        model = build_model(spec.to_dict())
    except ConfigError as exc:
        raise CheckpointError(source, f"cannot rebuild its architecture: {exc}") from None
    load_model_state(model, tensors, source=source)
    model.eval()
    return model
