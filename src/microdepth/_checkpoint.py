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
The records are `microdepth._checkpoint_meta`'s, re-exported here.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from microdepth import _json
from microdepth._checkpoint_meta import (
    CheckpointError,
    CheckpointMeta,
    EnsembleMember,
    ModelSpec,
    ResumeState,
    RunMetrics,
)
from microdepth._errors import ConfigError
from microdepth.models import build_model, resolve_model_name

FORMAT = "microdepth-checkpoint"
VERSION = 1
MODEL_FILE = "model.safetensors"
LAST_FILE = "last.safetensors"
_META_KEY = "microdepth"
_MAX_HEADER = 100 * 1024 * 1024

__all__ = [
    "FORMAT",
    "LAST_FILE",
    "MODEL_FILE",
    "VERSION",
    "CheckpointError",
    "CheckpointMeta",
    "EnsembleMember",
    "ModelSpec",
    "ResumeState",
    "RunMetrics",
    "is_checkpoint",
    "load_model",
    "load_model_state",
    "load_optimizer_state",
    "model_tensors",
    "optimizer_tensors",
    "read_checkpoint",
    "resolve_checkpoint",
    "write_checkpoint",
]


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
