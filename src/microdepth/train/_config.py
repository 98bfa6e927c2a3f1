"""The settings of a training run: `TrainConfig`, its resume identity, YAML files."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import yaml

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, FieldError
from microdepth.models import FUSIONS, HEADS, resolve_model_name
from microdepth.physics import MEASURES
from microdepth.pretrained import PRETRAINED, pretrained_path
from microdepth.train._losses import GAUSSIAN_LOSSES
from microdepth.train._recipe import RECIPES, Recipe

#: Field metadata marking a `TrainConfig` setting that changes what the epochs compute.
_SAME_RUN = {"same_run": True}

#: The longest time budget accepted, minutes (7 days). The learning-rate schedule is
#: fitted to the whole budget: one far beyond the run's real length keeps the rate in
#: its warm-up to the end.
MAX_TIME_LIMIT_MIN = 7 * 24 * 60.0

#: Long options of ``microdepth train`` whose `TrainConfig` field has another name.
OPTION_FIELDS = {
    "z_step": "z_step_um",
    "time_limit": "time_limit_min",
    "robot": "simulate_robot",
    "n_simulated": "simulate_n",
}
#: Flags that switch a field off: ``no-resume: true`` is ``resume: false``.
NEGATED_OPTIONS = {"no_preprocess": "preprocess", "no_resume": "resume", "no_progress": "progress"}


@dataclass
class TrainConfig:
    """Everything that defines a training run.

    Attributes
    ----------
    out : str
        Run folder (created; an existing run there is resumed when ``resume``).
    data : str or None
        Dataset path for `microdepth.io.read_dataset`; None simulates
        ``simulate_n`` frames of ``simulate_robot`` into ``<out>/simulated``.
    z_step_um : float or None
        z step of a TIFF z-stack whose metadata gives none (`read_dataset`).
    recipe : str
        ``"accurate"`` (the default) or ``"paper"``: the optimisation
        settings (`microdepth.train._recipe.RECIPES`). ``model``,
        ``image_size``, ``epochs``, ``lr`` and ``weight_decay`` left at None
        take the recipe's values (`resolved`); set, they override them.
    model, grid, weights
        `create_model` name; physics grid (``"adaptive"`` or ``"uniform:N"``,
        used by physics models only); ``"none"``, ``"imagenet"`` (local
        torch cache only), ``"pretrained"`` (the shipped simulator-pretrained
        generalist, `microdepth.pretrained`) or a weights file. A start from
        a microdepth checkpoint (``"pretrained"`` or a checkpoint file)
        fine-tunes (`Recipe.finetuned`), and its model and image size are
        the defaults of ``model`` and ``image_size``.
    measures, fusion
        Physics models only: the measure set (``"paper"`` or ``"signed"``,
        `microdepth.physics.MEASURES`); how a fused model joins them to the
        backbone (``"concat"``, the paper's, or ``"mlp"``; fusion models only;
        default the recipe's).
    epochs, time_limit_min
        Budget: a number of epochs, or minutes of wall-clock time for the
        epochs (set-up before the first epoch not counted); with both, the
        learning-rate schedule follows the time and training also stops
        after ``epochs``. Neither on a CPU: the recipe's CPU budget.
    batch_size, lr, weight_decay
        ``batch_size`` is global; learning rate and weight decay of the
        recipe's optimizer.
    image_size, preprocess, roi_size
        Network input side; whether frames go through
        `microdepth.physics.preprocess.preprocess_frame` (ROI crop around the robot).
    split, fractions, fraction, seed
        ``"random"`` or ``"blocked"`` split with train/val/test fractions;
        the share of the training split used (data-size study); one seed for
        split, initialisation and shuffling.
    head, gaussian_loss, ensemble, init_seed
        Output head (``"point"``: MSE; ``"gaussian"``: mean and log-variance);
        the loss of a Gaussian head (`microdepth.train.GAUSSIAN_LOSSES`:
        ``"detached"``, the default, trains the mean by the squared error and
        the variance by the NLL with the mean held fixed; ``"beta-nll"``;
        ``"nll"``, the plain NLL); number of ensemble members (1: a single model);
        seed of initialisation and shuffling when it should differ from
        ``seed`` (ensemble members; the split always follows ``seed``).
    device, amp
        ``"auto"`` (CUDA when available), ``"cpu"`` or ``"cuda"``; mixed
        precision on CUDA.
    threads
        CPU threads of torch and the focus-measure kernel for the run
        (`microdepth._threads.set_threads`); None leaves the process's
        setting as it is (the command line passes its ``--threads`` choice).
    """

    out: str = "runs/train"
    data: str | None = field(default=None, metadata=_SAME_RUN)
    z_step_um: float | None = field(default=None, metadata=_SAME_RUN)
    recipe: str = field(default="accurate", metadata=_SAME_RUN)
    model: str | None = field(default=None, metadata=_SAME_RUN)
    grid: str = field(default="adaptive", metadata=_SAME_RUN)
    measures: str = field(default="paper", metadata=_SAME_RUN)
    fusion: str | None = field(default=None, metadata=_SAME_RUN)
    weights: str = field(default="none", metadata=_SAME_RUN)
    epochs: int | None = None
    time_limit_min: float | None = None
    batch_size: int = field(default=16, metadata=_SAME_RUN)
    lr: float | None = field(default=None, metadata=_SAME_RUN)
    weight_decay: float | None = field(default=None, metadata=_SAME_RUN)
    image_size: int | None = field(default=None, metadata=_SAME_RUN)
    preprocess: bool = field(default=True, metadata=_SAME_RUN)
    roi_size: int = field(default=256, metadata=_SAME_RUN)
    split: str = field(default="random", metadata=_SAME_RUN)
    fractions: tuple[float, float, float] = field(default=(0.9, 0.05, 0.05), metadata=_SAME_RUN)
    fraction: float = field(default=1.0, metadata=_SAME_RUN)
    seed: int = field(default=42, metadata=_SAME_RUN)
    head: str = field(default="point", metadata=_SAME_RUN)
    gaussian_loss: str = field(default=GAUSSIAN_LOSSES[0], metadata=_SAME_RUN)
    ensemble: int = field(default=1, metadata=_SAME_RUN)
    init_seed: int | None = field(default=None, metadata=_SAME_RUN)
    device: str = "auto"
    amp: bool = field(default=False, metadata=_SAME_RUN)
    num_workers: int = 0
    threads: int | None = None
    simulate_robot: str | None = field(default=None, metadata=_SAME_RUN)
    simulate_n: int = field(default=256, metadata=_SAME_RUN)
    resume: bool = True
    progress: bool = True

    def identity(self) -> dict[str, Any]:
        """The settings that change what the epochs compute, JSON-ready.

        A run may be resumed only with the same identity (`IDENTITY_FIELDS`):
        the fields marked ``same_run`` in their metadata, with the recipe's
        values filled in (`resolved`). ``data`` is the absolute path. Fields
        a run can change between epochs (``out``, ``epochs``,
        ``time_limit_min``, ``device``, ``num_workers``, ``threads``, ``resume``,
        ``progress``) are not part of it, nor is ``gaussian_loss`` of a
        point head (None).
        """
        values = self.resolved().to_dict()
        ident = {name: values[name] for name in IDENTITY_FIELDS}
        if self.head != "gaussian":
            ident["gaussian_loss"] = None
        if ident["data"] is not None:
            ident["data"] = os.path.realpath(ident["data"])
        return ident

    def resolved(self, *, cuda: bool | None = None) -> TrainConfig:
        """This config with the recipe's values where a field is None.

        ``cuda`` (default: ``device`` is ``"cuda"``, or ``"auto"`` with CUDA
        available) picks the recipe's CUDA or CPU model and image size. On a
        CPU with neither ``epochs`` nor ``time_limit_min`` the recipe's CPU
        time limit applies (if it has one); otherwise ``epochs`` defaults
        to the recipe's.
        """
        r = self.recipe_settings
        if cuda is None:
            cuda = self.device == "cuda" or (self.device == "auto" and torch.cuda.is_available())
        values: dict[str, Any] = {
            "model": r.model if cuda else r.cpu_model,
            "image_size": r.image_size if cuda else r.cpu_image_size,
            "lr": r.lr,
            "weight_decay": r.weight_decay,
            "fusion": r.fusion,
        }
        start = self.start_checkpoint()
        if start is not None:
            values["model"], values["image_size"] = _start_model(str(start))
        values = {k: v for k, v in values.items() if getattr(self, k) is None}
        if self.epochs is None and self.time_limit_min is None:
            if not cuda and r.cpu_time_limit_min is not None:
                values["time_limit_min"] = r.cpu_time_limit_min
            else:
                values["epochs"] = r.epochs
        return dataclasses.replace(self, **values)

    def start_checkpoint(self) -> Path | None:
        """The microdepth checkpoint the run starts from, or None (a fresh or backbone start).

        ``weights`` ``"pretrained"`` is the shipped generalist
        (`microdepth.pretrained.pretrained_path`, an error when not
        installed); a path is used when it is a microdepth checkpoint.
        """
        if self.weights.lower() == PRETRAINED:
            return pretrained_path()
        return Path(self.weights) if _is_checkpoint(self.weights) else None

    @property
    def recipe_settings(self) -> Recipe:
        """The recipe this run follows: `RECIPES` [``recipe``], fine-tuning when it has a start."""
        if self.recipe not in RECIPES:
            raise ConfigError(f"recipe must be one of {', '.join(RECIPES)}, got {self.recipe!r}")
        r = RECIPES[self.recipe]
        return r.finetuned() if self.start_checkpoint() is not None else r

    @property
    def input_size(self) -> int:
        """The network input side: ``image_size``, or the recipe's (`resolved`)."""
        size = self.resolved().image_size
        assert size is not None
        return size

    @property
    def member_seed(self) -> int:
        """The seed of initialisation and shuffling: ``init_seed``, else ``seed``.

        An ensemble's members get ``init_seed`` ``seed + k``; the split always
        follows ``seed``.
        """
        return self.seed if self.init_seed is None else self.init_seed

    def uses_default_budget(self) -> bool:
        """Whether `resolved` gives this config the recipe's CPU time limit."""
        return (
            self.epochs is None
            and self.time_limit_min is None
            and (self.resolved().time_limit_min is not None)
        )

    def validate(self) -> None:
        """Raise `ConfigError` naming the first option outside its range (of `resolved`)."""
        cfg = self.resolved()
        assert cfg.model is not None and cfg.image_size is not None
        assert cfg.lr is not None and cfg.weight_decay is not None
        resolve_model_name(cfg.model)
        limit = cfg.time_limit_min
        checks = [
            (cfg.epochs is None or cfg.epochs >= 1, "epochs", "at least 1", cfg.epochs),
            (limit is None or 0 < limit <= MAX_TIME_LIMIT_MIN, "time_limit_min",
             f"a positive number of minutes up to {MAX_TIME_LIMIT_MIN:g} (7 days; the "
             "learning-rate schedule is fitted to the whole budget, so a far longer one keeps "
             "the rate in its warm-up)", limit),
            (self.batch_size >= 1, "batch_size", "at least 1", self.batch_size),
            (cfg.lr > 0 and math.isfinite(cfg.lr), "lr", "a positive number", cfg.lr),
            (cfg.weight_decay >= 0, "weight_decay", "0 or more", cfg.weight_decay),
            (cfg.image_size >= 16, "image_size", "at least 16", cfg.image_size),
            (self.roi_size >= 16, "roi_size", "at least 16", self.roi_size),
            (self.split in ("random", "blocked"), "split", "'random' or 'blocked'", self.split),
            (0 < self.fraction <= 1, "fraction", "in (0, 1]", self.fraction),
            (self.device in ("auto", "cpu", "cuda"), "device", "auto, cpu or cuda", self.device),
            (self.simulate_n >= 2, "simulate_n", "at least 2", self.simulate_n),
            (self.num_workers >= 0, "num_workers", "0 or more", self.num_workers),
            (self.threads is None or self.threads >= 1, "threads", "at least 1", self.threads),
            (self.head in HEADS, "head", " or ".join(HEADS), self.head),
            (
                self.gaussian_loss in GAUSSIAN_LOSSES,
                "gaussian_loss",
                " or ".join(GAUSSIAN_LOSSES),
                self.gaussian_loss,
            ),
            (self.ensemble >= 1, "ensemble", "at least 1 member", self.ensemble),
            (self.measures in MEASURES, "measures", " or ".join(MEASURES), self.measures),
            (cfg.fusion in FUSIONS, "fusion", " or ".join(FUSIONS), cfg.fusion),
        ]  # fmt: skip
        for ok, name, expected, got in checks:
            if not ok:
                raise ConfigError(f"{name} must be {expected}, got {got!r}")
        fr = tuple(float(f) for f in self.fractions)
        if len(fr) != 3 or min(fr) < 0 or fr[0] <= 0 or abs(sum(fr) - 1) > 1e-6:
            raise ConfigError(
                f"fractions must be three shares (train, val, test) summing to 1, got {fr}"
            )
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device 'cuda' requested but CUDA is not available here")

    def ignored_options(self) -> list[str]:
        """One line for each option set here that this run's model does not use."""
        name = resolve_model_name(self.resolved().model or "")
        physics, fused = (
            name.startswith("physics"),
            name.startswith("physics-") and (name != "physics-only"),
        )
        lines = []
        if self.measures != "paper" and not physics:
            lines.append(f"--measures {self.measures} is ignored: {name} has no physics branch")
        if self.grid != "adaptive" and not physics:
            lines.append(f"--grid {self.grid} is ignored: {name} has no physics branch")
        if self.fusion is not None and not fused:
            lines.append(
                f"--fusion {self.fusion} is ignored: {name} fuses no physics features with a "
                "backbone"
            )
        if self.head != "gaussian" and self.gaussian_loss != GAUSSIAN_LOSSES[0]:
            lines.append(
                f"--gaussian-loss {self.gaussian_loss} is ignored: it is the loss of "
                "--head gaussian, and this run trains a point head"
            )
        return lines

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["fractions"] = list(self.fractions)
        return d

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, source: object = "config") -> TrainConfig:
        """Build from a mapping (a parsed YAML file, say); unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(values) - names)
        if bad:
            raise ConfigError(f"{source}: unknown option(s) {bad}; valid: {sorted(names)}")
        typed = {}
        for key, value in values.items():
            try:
                typed[key] = _typed(key, value)
            except FieldError as exc:
                raise ConfigError(f"{source}: {exc}") from None
        return cls(**typed)


def _is_checkpoint(weights: str) -> bool:
    """Whether ``weights`` names a microdepth checkpoint file (each version's header read once)."""
    if weights.lower() in ("none", "imagenet"):
        return False
    try:
        stamp = os.stat(weights).st_mtime_ns
    except OSError:
        return False
    return _header_says_checkpoint(weights, stamp)


@functools.lru_cache(maxsize=16)
def _header_says_checkpoint(path: str, stamp: int) -> bool:
    """`microdepth._checkpoint.is_checkpoint` of ``path`` at modification time ``stamp``."""
    return ckpt.is_checkpoint(path)


@functools.lru_cache(maxsize=16)
def _start_model(path: str) -> tuple[str, int]:
    """The model name and image size of the checkpoint at ``path``."""
    meta = ckpt.read_checkpoint(path)[1]
    size = meta.model.kwargs.get("image_size", meta.preprocessing.image_size)
    return meta.model.name, int(size)


#: `TrainConfig` fields that must match for a run to be resumed (see `TrainConfig.identity`).
IDENTITY_FIELDS = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("same_run")
)


def _typed(name: str, value: Any) -> Any:
    """``value`` as `TrainConfig` field ``name`` holds it; `FieldError` for a wrong type.

    Integers stay integers (``epochs: 1.7`` is refused, not rounded), a
    number may be an integer where a float is wanted, and ``fractions`` is
    three numbers. Ranges are `TrainConfig.validate`'s.
    """
    kind = str(TrainConfig.__dataclass_fields__[name].type)
    optional = kind.endswith("| None")
    base = kind.removesuffix(" | None")
    if value is None and optional:
        return None
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if base == "int" and not (number and isinstance(value, int)):
        raise FieldError(name, "an integer" + " or null" * optional, value)
    if base == "float":
        if not (number and math.isfinite(value)):
            raise FieldError(name, "a number" + " or null" * optional, value)
        return float(value)
    if base == "bool" and not isinstance(value, bool):
        raise FieldError(name, "true or false", value)
    if base == "str" and not isinstance(value, str):
        raise FieldError(name, "a string" + " or null" * optional, value)
    if name == "fractions":
        if not (isinstance(value, list | tuple) and len(value) == 3) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise FieldError(name, "three numbers (train, val, test)", value)
        return tuple(float(v) for v in value)
    return value


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML config file into a dict of `TrainConfig` fields.

    Keys are the long options of ``microdepth train`` (``time-limit``,
    ``n-simulated``, ``no-resume: true``...) or the field names
    (``time_limit_min``), with ``-`` or ``_``.

    Raises
    ------
    ConfigError
        An unreadable file, not a mapping, an unknown key or a value of the
        wrong type, naming the file and the key as written.
    """
    p = Path(path)
    try:
        values = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"{p}: expected a mapping of option: value, got {type(values).__name__}")
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    out: dict[str, Any] = {}
    for key, value in values.items():
        option = str(key).replace("-", "_")
        name = NEGATED_OPTIONS.get(option, OPTION_FIELDS.get(option, option))
        if name not in names:
            known = sorted({*names, *OPTION_FIELDS, *NEGATED_OPTIONS} - set(OPTION_FIELDS.values()))
            raise ConfigError(f"{p}: unknown option {key!r}; valid: {', '.join(known)}")
        try:
            typed = _typed(name, value)
        except FieldError as exc:
            raise ConfigError(f"{p}: {key}: must be {exc.expected}, got {exc.got!r}") from None
        if option in NEGATED_OPTIONS:
            if not isinstance(typed, bool):
                raise ConfigError(f"{p}: {key}: must be true or false, got {value!r}")
            typed = not typed
        out[name] = typed
    return out
