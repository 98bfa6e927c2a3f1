"""What a study is: one record of its runs, rows, table, figure, claim and report section.

A `Study` names the functions a reproduction calls for it, in this order:

1. ``runs(cfg, robots)``: the `RunSpec` of every training run it needs
   (`microdepth.experiments.studies.plan_runs` trains each run once, however
   many studies share it);
2. ``rows(ctx)``: its results, computed from the finished runs
   (``ctx.runs``) and the datasets;
3. ``table(ctx, rows)`` and ``figure(ctx, rows)``: the CSV files and PNG
   figures it writes, name -> path;
4. ``claim(ctx, rows, split)``: the paper's claim it checks on one split
   (None when it checks none there);
5. ``section(ctx, rows)``: its markdown lines in ``report.md``
   (`microdepth.report.text`); ``ctx.claims`` then holds every study's claims.

Each field has a default that does nothing, so a study gives only what it
has. A new study is one module that defines a `Study` and one line in
`microdepth.experiments.studies.STUDIES`, whose order is the order of the
report's sections.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.plan import RunSpec
from microdepth.experiments.runner import RunRecord
from microdepth.report.records import Claim
from microdepth.report.text import Lines, claims_section

__all__ = ["CLAIMS", "Study", "StudyContext"]

R = TypeVar("R")


@dataclass(frozen=True)
class StudyContext:
    """What every study of one reproduction sees.

    ``datasets``: robot -> dataset path, robot 1 first; ``runs``: every
    planned run, finished; ``claims``: every study's claims (empty until the
    report's sections are written).
    """

    cfg: ReproduceConfig
    out: Path
    datasets: dict[str, Path]
    runs: list[RunRecord]
    claims: tuple[Claim, ...] = ()

    @property
    def robots(self) -> list[str]:
        """The robots in table order; the first is robot 1."""
        return list(self.datasets)

    @property
    def fig_dir(self) -> Path:
        """Where the figures go: ``<out>/figures``."""
        return self.out / "figures"


def _no_runs(cfg: ReproduceConfig, robots: Sequence[str]) -> Iterable[RunSpec]:
    return ()


def _no_rows(ctx: StudyContext) -> Any:
    return None


def _no_files(ctx: StudyContext, rows: Any) -> dict[str, Path]:
    return {}


def _no_claim(ctx: StudyContext, rows: Any, split: str) -> Claim | None:
    return None


def _no_section(ctx: StudyContext, rows: Any) -> Lines:
    return []


@dataclass(frozen=True)
class Study(Generic[R]):
    """One study of a reproduction (see the module's docstring for the order of the calls).

    ``name`` tags its runs (`RunRecord.studies`) and keys its rows
    (`microdepth.experiments.ReproduceResult.rows`).
    """

    name: str
    runs: Callable[[ReproduceConfig, Sequence[str]], Iterable[RunSpec]] = field(default=_no_runs)
    rows: Callable[[StudyContext], R] = field(default=_no_rows)
    table: Callable[[StudyContext, R], dict[str, Path]] = field(default=_no_files)
    figure: Callable[[StudyContext, R], dict[str, Path]] = field(default=_no_files)
    claim: Callable[[StudyContext, R, str], Claim | None] = field(default=_no_claim)
    section: Callable[[StudyContext, R], Lines] = field(default=_no_section)


#: The report's section of the paper's claims that the studies checked.
CLAIMS: Study[None] = Study("claims", section=lambda ctx, _: claims_section(ctx.claims))
