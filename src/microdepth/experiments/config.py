"""What a reproduction runs: `ReproduceConfig`, its study settings and the presets.

The training recipe every run shares is a `microdepth.train.TrainConfig`
(``ReproduceConfig.recipe``): input side, optimiser, epochs, split shares,
device. The plan (`microdepth.experiments.plan`) fills in what differs from
run to run (`RUN_FIELDS`: method, grid, split, data fraction, seed, data,
folder). The rest of `ReproduceConfig` says which runs the studies need.

A preset (`PRESETS`) builds a whole config; `ReproduceConfig.preset_config`
applies overrides to it, which is how the command line and a saved
``config.json`` (`ReproduceConfig.from_dict`) reach the config: a recipe
setting (``epochs=2``, ``lr=1e-2``) goes into the recipe, a mapping given
for a study's settings (``ablation={"grids": ()}``) replaces only the
settings it names.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from microdepth._errors import ConfigError
from microdepth.evaluate import BOUND_DEPTHS
from microdepth.models import resolve_model_name
from microdepth.physics.grids import parse_grid
from microdepth.train import TrainConfig

__all__ = [
    "ABLATION_GRIDS",
    "DATASIZE_FRACTIONS",
    "PAPER_SIZE",
    "PRESETS",
    "RUN_FIELDS",
    "SIM_ROBOTS",
    "SPLITS",
    "TABLE_METHODS",
    "AblationSettings",
    "CostSettings",
    "DataSizeSettings",
    "ReproduceConfig",
    "SimulationSettings",
]

#: Robots simulated when no ``data`` is given; the first is "robot 1".
SIM_ROBOTS = ("spring", "cross4", "dumbbell")
#: The methods of Table I, then the extra rows.
TABLE_METHODS = (
    "cnn",
    "resnet18",
    "resnet50",
    "physics-resnet50",
    "physics-only",
    "physics-resnet18",
)
ABLATION_GRIDS = ("uniform:2", "uniform:4", "uniform:6", "uniform:8", "adaptive")
DATASIZE_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.2)
SPLITS = ("random", "blocked")
#: The paper's input side, at which the cost and the physics probe are also given.
PAPER_SIZE = 224
#: `TrainConfig` fields the plan sets for each run; a recipe does not set them.
RUN_FIELDS = ("out", "data", "model", "grid", "split", "fraction", "seed", "resume", "progress")


@dataclass(frozen=True)
class SimulationSettings:
    """The simulated datasets (`microdepth.simulate.simulate_dataset`), one per robot.

    ``frames_per_robot`` frames of ``size`` px, ``frames_per_scan`` per pose
    (a scan), depths uniform in ``z_range`` (um); robot k uses ``seed + k``.
    """

    frames_per_robot: int = 300
    frames_per_scan: int = 10
    size: int = 256
    z_range: tuple[float, float] = (-8.0, 8.0)
    seed: int = 0


@dataclass(frozen=True)
class AblationSettings:
    """Grid ablation (Fig. 5) on robot 1: ``model`` with each of ``grids``; none: skipped."""

    model: str = "physics-resnet50"
    grids: tuple[str, ...] = ABLATION_GRIDS
    seeds: tuple[int, ...] = (0, 1, 2)
    splits: tuple[str, ...] = ("random",)


@dataclass(frozen=True)
class DataSizeSettings:
    """Data-size study (Fig. 6) on robot 1: ``methods`` on nested training ``fractions``."""

    methods: tuple[str, ...] = ("physics-resnet50", "resnet50")
    fractions: tuple[float, ...] = DATASIZE_FRACTIONS
    seeds: tuple[int, ...] = (0, 1, 2)
    splits: tuple[str, ...] = ("random",)


@dataclass(frozen=True)
class CostSettings:
    """Throughput measurement: ``batch_size`` frames per timed batch, ``repeats`` batches."""

    batch_size: int = 128
    repeats: int = 5


def default_recipe() -> TrainConfig:
    """The recipe a `ReproduceConfig` starts from: the paper's training (``recipe="paper"``,
    so Table I reproductions train as the paper did), 64 px, 6 epochs, 70/15/15 splits."""
    return TrainConfig(recipe="paper", image_size=64, epochs=6, fractions=(0.7, 0.15, 0.15))


@dataclass
class ReproduceConfig:
    """Everything that defines a reproduction of the paper's experiments.

    Attributes
    ----------
    recipe : TrainConfig
        Training recipe of every run (``image_size``, ``epochs``,
        ``batch_size``, ``lr``, ``weights``, ``fractions``, ``device``, ...);
        the `RUN_FIELDS` are set per run. ``weights`` may also be
        ``"imagenet-if-available"``: ImageNet weights where the local torch
        cache has them, else none.
    preset : str
        Name of the preset the config was built from (recorded in the report).
    out : str
        Output folder.
    data : tuple of str
        Dataset paths (`microdepth.io.read_dataset`), one per robot, in table
        order; empty: simulate ``robots``.
    robots : tuple of str
        Simulated robots (`microdepth.simulate.list_robots`) when ``data`` is empty.
    simulation : SimulationSettings
    splits : tuple of str
        Table I splits: ``"random"`` and/or ``"blocked"``.
    methods : tuple of str
        Table I rows (`microdepth.models.create_model` names); empty: no Table I.
    seeds : tuple of int
        Seeds of every Table I cell (split, initialisation, shuffling).
    method_seeds : dict
        Per-method override of ``seeds`` (fewer for expensive rows).
    method_robots : dict
        Per-method number of robots it runs on (the first N); default all.
    ablation : AblationSettings
    datasize : DataSizeSettings
    cost : CostSettings
    probe_sizes : tuple of int
        Input sides at which the physics-feature probe runs; empty: the
        recipe's side and the paper's 224 px.
    bound_depths : int
        About how many depths each robot's Cramer-Rao bound is computed at
        (`microdepth.experiments.bound`); 0: no comparison with the bound.
    jobs : int
        Training runs in parallel, each in its own process (CPU): on a
        machine with few cores, several one-thread runs keep the cores busier
        than one run whose small convolutions are split over all of them.
    threads : int
        Torch threads per training run; 0: all cores divided by ``jobs``
        (the torch default when ``jobs`` is 1).
    keep_checkpoints : bool
        Keep each run's ``last.safetensors`` (resume state with the optimizer)
        after it finished; the best model (``model.safetensors``) is always kept.
    progress : bool
        Progress bars.
    """

    recipe: TrainConfig = field(default_factory=default_recipe)
    preset: str = "quick"
    out: str = "runs/reproduce"
    data: tuple[str, ...] = ()
    robots: tuple[str, ...] = SIM_ROBOTS
    simulation: SimulationSettings = SimulationSettings()
    splits: tuple[str, ...] = SPLITS
    methods: tuple[str, ...] = TABLE_METHODS
    seeds: tuple[int, ...] = (0, 1, 2)
    method_seeds: dict[str, tuple[int, ...]] = field(default_factory=dict)
    method_robots: dict[str, int] = field(default_factory=dict)
    ablation: AblationSettings = AblationSettings()
    datasize: DataSizeSettings = DataSizeSettings()
    cost: CostSettings = CostSettings()
    probe_sizes: tuple[int, ...] = ()
    bound_depths: int = BOUND_DEPTHS
    jobs: int = 1
    threads: int = 0
    keep_checkpoints: bool = True
    progress: bool = True

    @classmethod
    def preset_config(cls, name: str, **overrides: Any) -> ReproduceConfig:
        """The config of a named preset (`PRESETS`) with ``overrides`` applied, validated.

        An override names a `ReproduceConfig` field (a mapping given for the
        recipe or a study's settings replaces only the settings it names) or
        a recipe setting (`TrainConfig` field other than the `RUN_FIELDS`).
        Lists become tuples, so a parsed JSON or YAML file can be passed.

        Raises
        ------
        ConfigError
            Unknown preset or option, a per-run setting, or options out of range.
        """
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        cfg = _apply(PRESETS[name](), _tuples(overrides))
        cfg.validate()
        return cfg

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ReproduceConfig:
        """Rebuild a config from `to_dict` (``config.json``): its preset with its values."""
        rest = {k: v for k, v in values.items() if k != "preset"}
        return cls.preset_config(str(values.get("preset", "quick")), **rest)

    def validate(self) -> None:
        """Raise `ConfigError` naming the first option out of range."""
        self.recipe.validate()
        for m in (*self.methods, *self.datasize.methods, self.ablation.model):
            resolve_model_name(m)
        for g in self.ablation.grids:
            parse_grid(g)
        for s in (*self.splits, *self.ablation.splits, *self.datasize.splits):
            if s not in SPLITS:
                raise ConfigError(f"split must be 'random' or 'blocked', got {s!r}")
        for f in self.datasize.fractions:
            if not 0 < f <= 1:
                raise ConfigError(f"datasize fractions must lie in (0, 1], got {f!r}")
        sim, z_range = self.simulation, self.simulation.z_range
        checks = [
            (len(self.splits) >= 1, "splits", "at least one split", self.splits),
            (len(self.seeds) >= 1, "seeds", "at least one seed", self.seeds),
            (sim.frames_per_robot >= 8, "frames_per_robot", "at least 8", sim.frames_per_robot),
            (sim.frames_per_scan >= 1, "frames_per_scan", "at least 1", sim.frames_per_scan),
            (z_range[0] < z_range[1], "z_range", "LO < HI", z_range),
            (self.cost.batch_size >= 1, "cost batch_size", "at least 1", self.cost.batch_size),
            (self.cost.repeats >= 1, "cost repeats", "at least 1", self.cost.repeats),
            (self.jobs >= 1, "jobs", "at least 1", self.jobs),
            (self.bound_depths >= 0, "bound_depths", "0 (no bound) or more", self.bound_depths),
            (self.threads >= 0, "threads", "0 (automatic) or more", self.threads),
        ]
        for ok, name, expected, got in checks:
            if not ok:
                raise ConfigError(f"{name} must be {expected}, got {got!r}")
        if not self.data and not self.robots:
            raise ConfigError("give data folders or robots to simulate")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; the recipe without its per-run fields (`RUN_FIELDS`)."""
        d = json.loads(json.dumps(dataclasses.asdict(self)))
        d["recipe"] = {k: v for k, v in d["recipe"].items() if k not in RUN_FIELDS}
        return d


# ----------------------------------------------------------------------------
# overrides
# ----------------------------------------------------------------------------
_TOP = {f.name for f in dataclasses.fields(ReproduceConfig)}
_RECIPE = {f.name for f in dataclasses.fields(TrainConfig)} - set(RUN_FIELDS)


def _tuples(value: Any) -> Any:
    """Lists (from JSON or YAML) as tuples, inside mappings too."""
    if isinstance(value, list | tuple):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, Mapping):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def _merge(settings: Any, values: Any, what: str) -> Any:
    """``settings`` (a dataclass) with the fields a mapping ``values`` names replaced."""
    if not isinstance(values, Mapping):
        return values
    names = {f.name for f in dataclasses.fields(settings)}
    allowed = names - set(RUN_FIELDS) if isinstance(settings, TrainConfig) else names
    bad = sorted(set(values) - allowed)
    if bad:
        per_run = sorted(set(bad) & set(RUN_FIELDS) & names)
        if per_run:
            raise ConfigError(f"{what}: {per_run} are set for each run, not in the recipe")
        raise ConfigError(f"unknown {what} option(s) {bad}; valid: {sorted(allowed)}")
    return dataclasses.replace(settings, **values)


def _apply(cfg: ReproduceConfig, overrides: Mapping[str, Any]) -> ReproduceConfig:
    """``cfg`` with the overrides of `ReproduceConfig.preset_config` applied."""
    recipe = {k: v for k, v in overrides.items() if k in _RECIPE and k not in _TOP}
    top = {k: v for k, v in overrides.items() if k in _TOP}
    bad = sorted(set(overrides) - set(recipe) - set(top))
    if set(bad) & set(RUN_FIELDS):
        raise ConfigError(f"{sorted(set(bad) & set(RUN_FIELDS))} are set for each run by the plan")
    if bad:
        valid = sorted(_TOP | _RECIPE)
        raise ConfigError(f"unknown reproduce option(s) {bad}; valid: {valid}")
    for name in ("recipe", "simulation", "ablation", "datasize", "cost"):
        if name in top:
            top[name] = _merge(getattr(cfg, name), top[name], name)
    cfg = dataclasses.replace(cfg, **top)
    if recipe:
        cfg = dataclasses.replace(cfg, recipe=_merge(cfg.recipe, recipe, "recipe"))
    return cfg


# ----------------------------------------------------------------------------
# presets
# ----------------------------------------------------------------------------
def _recipe(**values: Any) -> TrainConfig:
    return dataclasses.replace(default_recipe(), **values)


def _paper() -> ReproduceConfig:
    """The paper's settings, meant for a GPU.

    224 px, 20 epochs, OTMR 90/5/5 splits, about 5000 frames per robot,
    ImageNet weights when they are in the local torch cache, three seeds
    everywhere, both splits in every study.
    """
    return ReproduceConfig(
        recipe=_recipe(
            image_size=224, epochs=20, weights="imagenet-if-available", fractions=(0.9, 0.05, 0.05)
        ),
        preset="paper",
        out="runs/reproduce-paper",
        simulation=SimulationSettings(frames_per_robot=5600, frames_per_scan=40),
        ablation=AblationSettings(seeds=(0, 1, 2), splits=SPLITS),
        datasize=DataSizeSettings(seeds=(0, 1, 2), splits=SPLITS),
        keep_checkpoints=True,
    )


def _quick() -> ReproduceConfig:
    """For a 2-core CPU.

    48 px, 200 frames per robot, 4 epochs, from scratch, two one-thread runs
    at a time; every study with three seeds.
    """
    return ReproduceConfig(
        recipe=_recipe(image_size=48, epochs=4),
        preset="quick",
        out="runs/reproduce-quick",
        simulation=SimulationSettings(frames_per_robot=200, frames_per_scan=10),
        cost=CostSettings(batch_size=32, repeats=7),
        jobs=2,
        keep_checkpoints=False,
    )


def _demo() -> ReproduceConfig:
    """The README's demo: one robot, three methods, a few minutes on 2 cores."""
    return ReproduceConfig(
        recipe=_recipe(image_size=48, epochs=4),
        preset="demo",
        out="runs/demo/reproduce",
        robots=("spring",),
        simulation=SimulationSettings(frames_per_robot=160, frames_per_scan=10),
        methods=("resnet18", "physics-resnet18", "physics-only"),
        seeds=(0,),
        ablation=AblationSettings(grids=()),
        datasize=DataSizeSettings(methods=()),
        cost=CostSettings(batch_size=16, repeats=2),
        jobs=2,
        keep_checkpoints=False,
    )


def _smoke() -> ReproduceConfig:
    """For tests: the smallest run that exercises every study."""
    return ReproduceConfig(
        recipe=_recipe(image_size=32, epochs=1, batch_size=8, fractions=(0.5, 0.25, 0.25)),
        preset="smoke",
        out="runs/reproduce-smoke",
        robots=("spring",),
        simulation=SimulationSettings(frames_per_robot=48, frames_per_scan=12, size=192),
        methods=("physics-only", "physics-cnn"),
        seeds=(0,),
        ablation=AblationSettings(
            model="physics-only", grids=("uniform:2", "adaptive"), seeds=(0,)
        ),
        datasize=DataSizeSettings(methods=("physics-only",), fractions=(1.0, 0.5), seeds=(0,)),
        cost=CostSettings(batch_size=4, repeats=1),
        probe_sizes=(32,),
        bound_depths=5,
        keep_checkpoints=False,
    )


#: Preset name -> a function building its config (a fresh one each call).
PRESETS: dict[str, Callable[[], ReproduceConfig]] = {
    "paper": _paper,
    "quick": _quick,
    "demo": _demo,
    "smoke": _smoke,
}
