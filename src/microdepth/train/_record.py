"""A run folder's record ``run.json`` (`TrainRecord`) and the one rule for "is this the same run?".

`TrainRecord` is what `microdepth.train.train` writes after every epoch and at
the end, and what `microdepth.experiments` reads back. Its JSON object is
flat: the config, the recipe, the dataset (path, fingerprint, frame count,
split and split sizes, training depth range), where it ran (device,
processes, threads, versions), the `microdepth._checkpoint.RunMetrics` keys
(``best_epoch``, ``best_val_mse``, ``selection``, ``history``...), the
sigma's record, the test metrics and ``finished``. `TrainRecord.from_json`
checks every field it reads and names the file and the field of the first
bad one; records written before a field existed get its default.

`reusable` is the reuse rule both training (resume) and the studies (skip
a finished run) apply: the run in a folder is the same run as a config when
its `TrainConfig.identity` is the same. `locked_run_folder` keeps a second
training process out of a run folder while one is writing it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microdepth import _json
from microdepth._checkpoint import RunMetrics
from microdepth._errors import ConfigError, FieldError, InputError
from microdepth.calibration import Uncertainty
from microdepth.data import Split
from microdepth.io import atomic_write_text
from microdepth.train._config import IDENTITY_FIELDS, TrainConfig

if sys.platform != "win32":
    import fcntl

#: The record's file name in a run folder.
RUN_FILE = "run.json"
#: The lock a training process holds on its run folder (`locked_run_folder`).
LOCK_FILE = ".lock"

#: Settings of records written before the option existed: the value those runs trained with.
_EARLIER_DEFAULTS = {"gaussian_loss": "nll", "recipe": "paper"}


class TrainRecordError(InputError):
    """A ``run.json`` that cannot be read, or with a field outside its allowed values."""


def _count(name: str, value: object, *, minimum: int = 0, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise FieldError(name, f"an integer >= {minimum}" + (" or null" if optional else ""), value)
    return int(value)


def _text(name: str, value: object, *, optional: bool = True) -> str | None:
    if (value is None and optional) or isinstance(value, str):
        return value
    raise FieldError(name, "a string" + (" or null" if optional else ""), value)


def _mapping(name: str, value: object) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise FieldError(name, "a JSON object", value)
    return dict(value)


def _range(value: object) -> tuple[float, float] | None:
    if value is None:
        return None
    pair = list(value) if isinstance(value, list | tuple) else []
    numbers = [float(v) for v in pair if isinstance(v, int | float) and not isinstance(v, bool)]
    if len(pair) != 2 or len(numbers) != 2 or not all(map(math.isfinite, numbers)):
        raise FieldError("depth_range_um", "[lo, hi] in um with lo <= hi, or null", value)
    if numbers[0] > numbers[1]:
        raise FieldError("depth_range_um", "[lo, hi] in um with lo <= hi, or null", value)
    return (numbers[0], numbers[1])


@dataclass(frozen=True)
class TrainRecord:
    """The record of one training run, ``run.json`` in its folder.

    Attributes
    ----------
    config : dict
        The run's `TrainConfig.to_dict` (the recipe's values filled in).
    finished : bool
        Whether the run got to the end (calibration and test split).
    recipe : dict
        The recipe's settings (`microdepth.train._recipe.Recipe.to_dict`).
    data, data_fingerprint, n_frames : str, str, int or None
        The dataset's absolute path, `microdepth.data.dataset_fingerprint`
        and frame count.
    split : Split or None
    n_train, n_val, n_test : int
        Frames of each split (``n_train`` after ``fraction``).
    depth_range_um : (lo, hi) or None
        Smallest and largest training depth, um.
    device, world_size, threads, versions
        Where it ran: torch device, processes, torch threads, library versions.
    metrics : RunMetrics
        Best epoch, its scores, the per-epoch history (flattened into the JSON).
    uncertainty : Uncertainty or None
        The sigma's record, once fitted.
    test_metrics : dict
        `microdepth.metrics.held_out_metrics` of the test split.
    ensemble : int or None
        Number of members of an ensemble run (None: a single model).
    """

    config: dict[str, Any]
    finished: bool = False
    recipe: dict[str, Any] = field(default_factory=dict)
    data: str | None = None
    data_fingerprint: str | None = None
    n_frames: int | None = None
    split: Split | None = None
    n_train: int = 0
    n_val: int = 0
    n_test: int = 0
    depth_range_um: tuple[float, float] | None = None
    device: str = ""
    world_size: int = 1
    threads: int | None = None
    versions: dict[str, str] = field(default_factory=dict)
    metrics: RunMetrics = field(default_factory=lambda: RunMetrics(best_epoch=0))
    uncertainty: Uncertainty | None = None
    test_metrics: dict[str, Any] = field(default_factory=dict)
    ensemble: int | None = None

    def replace(self, **changes: Any) -> TrainRecord:
        """A copy with some fields changed (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    @property
    def train_seconds(self) -> float:
        """The epochs' clocks added up, s."""
        return float(sum(float(h.get("seconds", 0.0)) for h in self.metrics.history))

    def to_json(self) -> dict[str, Any]:
        """The flat JSON object `from_json` reads back (``ensemble`` only for an ensemble)."""
        out: dict[str, Any] = {
            "config": dict(self.config),
            "finished": self.finished,
            "recipe": dict(self.recipe),
            "data": self.data,
            "data_fingerprint": self.data_fingerprint,
            "n_frames": self.n_frames,
            "split": None if self.split is None else self.split.to_dict(),
            "n_train": self.n_train,
            "n_val": self.n_val,
            "n_test": self.n_test,
            "depth_range_um": None if self.depth_range_um is None else list(self.depth_range_um),
            "device": self.device,
            "world_size": self.world_size,
            "threads": self.threads,
            "versions": dict(self.versions),
            **self.metrics.to_dict(),
            "uncertainty": None if self.uncertainty is None else self.uncertainty.to_dict(),
            "test_metrics": dict(self.test_metrics),
        }
        if self.ensemble is not None:
            out["ensemble"] = self.ensemble
        return out

    @classmethod
    def from_json(cls, record: object, *, source: object = RUN_FILE) -> TrainRecord:
        """The record of a parsed JSON object, every field checked.

        Raises
        ------
        TrainRecordError
            ``"<source>: field '<name>' must be ..., got ..."`` for the first bad field.
        """
        try:
            return cls._from_json(_mapping("(the record)", record))
        except FieldError as exc:
            raise TrainRecordError(
                f"{source}: field '{exc.field}' must be {exc.expected}, got {exc.got!r}"
            ) from None

    @classmethod
    def _from_json(cls, r: dict[str, Any]) -> TrainRecord:
        if "config" not in r:
            raise FieldError("config", "a JSON object of training settings", None)
        split = r.get("split")
        if split is not None:
            try:
                split = Split.from_dict(_mapping("split", split), n=r.get("n_frames"))
            except (ConfigError, TypeError, ValueError) as exc:
                raise FieldError("split", "a train/val/test split", f"({exc})") from None
        metrics = {k: r[k] for k in (f.name for f in dataclasses.fields(RunMetrics)) if k in r}
        metrics.setdefault("best_epoch", 0)
        try:
            run_metrics = RunMetrics(**metrics)
        except TypeError as exc:
            raise FieldError("metrics", "best_epoch, history, ...", f"({exc})") from None
        uncertainty = r.get("uncertainty")
        if uncertainty is not None:
            known = {f.name for f in dataclasses.fields(Uncertainty)}
            values = _mapping("uncertainty", uncertainty)
            try:
                uncertainty = Uncertainty(**{k: v for k, v in values.items() if k in known})
            except FieldError as exc:
                raise FieldError(f"uncertainty.{exc.field}", exc.expected, exc.got) from None
            except TypeError as exc:
                raise FieldError("uncertainty", "a sigma record", f"({exc})") from None
        finished = r.get("finished", False)
        if not isinstance(finished, bool):
            raise FieldError("finished", "true or false", finished)
        versions = _mapping("versions", r.get("versions") or {})
        return cls(
            config=_mapping("config", r["config"]),
            finished=finished,
            recipe=_mapping("recipe", r.get("recipe") or {}),
            data=_text("data", r.get("data")),
            data_fingerprint=_text("data_fingerprint", r.get("data_fingerprint")),
            n_frames=_count("n_frames", r.get("n_frames"), optional=True),
            split=split,
            n_train=_count("n_train", r.get("n_train", 0)) or 0,
            n_val=_count("n_val", r.get("n_val", 0)) or 0,
            n_test=_count("n_test", r.get("n_test", 0)) or 0,
            depth_range_um=_range(r.get("depth_range_um")),
            device=_text("device", r.get("device", ""), optional=False) or "",
            world_size=_count("world_size", r.get("world_size", 1), minimum=1) or 1,
            threads=_count("threads", r.get("threads"), minimum=1, optional=True),
            versions={str(k): str(v) for k, v in versions.items()},
            metrics=run_metrics,
            uncertainty=uncertainty,
            test_metrics=_mapping("test_metrics", r.get("test_metrics") or {}),
            ensemble=_count("ensemble", r.get("ensemble"), minimum=1, optional=True),
        )

    @classmethod
    def read(cls, folder: str | os.PathLike[str]) -> TrainRecord | None:
        """The record in run folder ``folder``; None when it has none.

        Raises
        ------
        TrainRecordError
            The file is unreadable, not JSON, or has a bad field.
        """
        path = Path(folder) / RUN_FILE
        if not path.is_file():
            return None
        try:
            values = json.loads(path.read_text())
        except OSError as exc:
            raise TrainRecordError(f"{path}: cannot read ({exc.strerror})") from None
        except json.JSONDecodeError as exc:
            raise TrainRecordError(f"{path}: not valid JSON ({exc})") from None
        return cls.from_json(values, source=path)

    def write(self, folder: str | os.PathLike[str]) -> Path:
        """Write ``<folder>/run.json`` atomically, as strict JSON (non-finite numbers: null)."""
        path = Path(folder) / RUN_FILE
        atomic_write_text(path, _json.dumps(self.to_json(), indent=2, sort_keys=True) + "\n")
        return path


def changed_settings(saved: Mapping[str, Any], config: TrainConfig) -> list[tuple[str, Any, Any]]:
    """The identity settings (`IDENTITY_FIELDS`) in which ``config`` differs from ``saved``.

    ``saved`` is a run's recorded `TrainConfig.to_dict`; keys it lacks get the
    value runs trained with before the option existed (``gaussian_loss``
    ``"nll"``, ``recipe`` ``"paper"``, else the field's default); keys this
    version does not know are left out. Returns ``(field, before, now)``.
    """
    known = set(TrainConfig.__dataclass_fields__)
    values = {**_EARLIER_DEFAULTS, **{k: v for k, v in saved.items() if k in known}}
    try:
        before = TrainConfig.from_dict(values, source="the recorded settings").identity()
    except (ConfigError, TypeError):
        return [("config", dict(saved), "(unreadable)")]
    now = config.identity()
    return [(k, before[k], now[k]) for k in IDENTITY_FIELDS if before[k] != now[k]]


def other_settings_error(
    source: object, folder: object, changes: list[tuple[str, Any, Any]]
) -> ConfigError:
    """The one-line refusal of a run folder holding a run of other settings."""
    pairs = ", ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in changes)
    return ConfigError(
        f"{source}: the run in {folder} was started with other settings ({pairs}); "
        "use another --out, --no-resume to start it over, or the same settings"
    )


def reusable(folder: str | os.PathLike[str], config: TrainConfig) -> TrainRecord | None:
    """The record of the run in ``folder`` when it is the same run as ``config``.

    The same run: the same `TrainConfig.identity` (`changed_settings`). Epochs
    and time limits are not part of it (a run can be given more).

    Returns
    -------
    TrainRecord or None
        None when ``folder`` holds no ``run.json``.

    Raises
    ------
    ConfigError
        The run there was started with other settings (named in the message).
    TrainRecordError
        Its ``run.json`` is unreadable.
    """
    record = TrainRecord.read(folder)
    if record is None:
        return None
    changes = changed_settings(record.config, config)
    if changes:
        raise other_settings_error(Path(folder) / RUN_FILE, folder, changes)
    return record


@contextmanager
def locked_run_folder(folder: str | os.PathLike[str]) -> Iterator[None]:
    """Hold an exclusive lock on run folder ``folder`` (made if missing) for the block.

    The lock is ``fcntl.flock`` on ``<folder>/.lock``, which holds the
    holder's pid; the system releases it when the process ends, however it
    ends. A folder this call made and nothing else wrote to is removed
    again afterwards (a run that could not start leaves no folder). Without
    ``fcntl`` (Windows) nothing is locked.

    Raises
    ------
    ConfigError
        Another process holds the lock (its pid named).
    """
    path = Path(folder)
    made = not path.exists()
    path.mkdir(parents=True, exist_ok=True)
    lock = path / LOCK_FILE
    fh = open(lock, "a+")  # held open for the block: closing it releases the lock
    try:
        if sys.platform != "win32":
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                fh.seek(0)
                pid = fh.read().strip() or "unknown"
                raise ConfigError(
                    f"{path}: another training process (pid {pid}) is writing this run folder; "
                    "wait for it to finish or use another --out"
                ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        yield
    finally:
        fh.close()  # releases the lock
        if made and [p.name for p in path.iterdir()] == [LOCK_FILE]:
            lock.unlink(missing_ok=True)
            path.rmdir()
