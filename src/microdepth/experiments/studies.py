"""The studies of a reproduction, in the order of the report's sections, and their runs.

`STUDIES` lists every `microdepth.experiments.study.Study` once; a new study
is one module and one line here. `plan_runs` collects the runs the studies
ask for, each once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from microdepth.experiments import ablation, bound, datasize, diagnostics, grids, table1
from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.plan import RunSpec
from microdepth.experiments.study import CLAIMS, Study

__all__ = ["STUDIES", "plan_runs"]

#: Every study, in the order of the report's sections (and of training, for the runs).
STUDIES: tuple[Study[Any], ...] = (
    table1.STUDY,
    ablation.STUDY,
    datasize.STUDY,
    CLAIMS,
    bound.STUDY,
    diagnostics.FOCUS,
    diagnostics.PROBE,
    diagnostics.KNOCKOUT,
    grids.STUDY,
)


def plan_runs(
    cfg: ReproduceConfig, robots: Sequence[str], studies: Sequence[Study[Any]] = STUDIES
) -> dict[RunSpec, frozenset[str]]:
    """Every run the studies ask for, each once, with the names of the studies that use it.

    Parameters
    ----------
    cfg : ReproduceConfig
    robots : robot labels in table order; the first is robot 1
    studies : default `STUDIES`

    Returns
    -------
    dict
        `RunSpec` -> the names of the studies that use it (``"table"``,
        ``"ablation"``, ``"datasize"``), in the order the runs are trained
        (the studies' order: Table I first, its methods in their order).
    """
    plan: dict[RunSpec, set[str]] = {}
    for study in studies:
        for spec in study.runs(cfg, robots):
            plan.setdefault(spec, set()).add(study.name)
    return {spec: frozenset(names) for spec, names in plan.items()}
