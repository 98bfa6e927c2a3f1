"""`reproduce`: plan, train, score, and write every study's tables, figures and the report."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.datasets import robot_datasets
from microdepth.experiments.plan import run_dir
from microdepth.experiments.runner import (
    RunRecord,
    pending_runs,
    run_record,
    threads_per_run,
    train_all,
    write_predictions,
    write_runs,
)
from microdepth.experiments.studies import STUDIES, plan_runs
from microdepth.experiments.study import StudyContext
from microdepth.io import atomic_write_text
from microdepth.report import text as md
from microdepth.report.records import BoundRow, Claim, Invocation, SeedSummary

try:  # not on Windows
    import resource
except ImportError:  # pragma: no cover
    resource = None  # type: ignore[assignment]

__all__ = ["ReproduceResult", "reproduce"]


@dataclass
class ReproduceResult:
    """What `reproduce` produced.

    ``runs``: every planned run; ``rows``: study name -> its rows
    (`microdepth.experiments.studies.STUDIES`; `table`, `ablation`,
    `datasize` and `bound` read the paper's studies from it); ``claims``: the
    paper's claims checked; ``files``: name -> path of every file written;
    ``trained`` and ``skipped``: runs trained by this call and found done;
    ``invocations``: this call and the earlier ones on the same output folder.
    """

    out_dir: Path
    report: Path
    files: dict[str, Path] = field(default_factory=dict)
    runs: list[RunRecord] = field(default_factory=list)
    rows: dict[str, Any] = field(default_factory=dict)
    claims: list[Claim] = field(default_factory=list)
    seconds: float = 0.0
    trained: int = 0
    skipped: int = 0
    invocations: list[Invocation] = field(default_factory=list)

    @property
    def table(self) -> list[SeedSummary]:
        """Table I: one summary over the seeds per (robot, split, method)."""
        found = self.rows.get("table")
        return [] if found is None else list(found.summaries)

    @property
    def ablation(self) -> list[SeedSummary]:
        """The grid ablation: one summary per (robot, split, grid)."""
        return list(self.rows.get("ablation") or [])

    @property
    def datasize(self) -> list[SeedSummary]:
        """The data-size study: one summary per (robot, split, method, fraction)."""
        return list(self.rows.get("datasize") or [])

    @property
    def bound(self) -> list[BoundRow]:
        """Each Table I cell's test RMSE per depth band beside its robot's bound."""
        found = self.rows.get("bound")
        return [] if found is None else list(found.rows)


def reproduce(config: ReproduceConfig, *, command: str | None = None) -> ReproduceResult:
    """Run the paper's experiments as ``config`` says and write the report.

    Every training run is one `microdepth.train.train` call with its own
    folder under ``<out>/runs``; a finished run made with the same settings
    is reused (`microdepth.experiments.plan.run_state`) and an interrupted
    one resumes, so running the same command again continues where it stopped.
    Then each study of `microdepth.experiments.studies.STUDIES` computes its
    rows, writes its tables and figures, checks its claims and writes its
    section of ``report.md``.

    Parameters
    ----------
    config : ReproduceConfig
        Usually `ReproduceConfig.preset_config` of ``"quick"`` or ``"paper"``.
    command : str, optional
        The command line that made the run, quoted in the report.

    Returns
    -------
    ReproduceResult
        Tables, per-run records, the claims checked and the files written.

    Raises
    ------
    ConfigError
        Options out of range.
    InputError
        A dataset that cannot be read or is too small for the split.
    """
    cfg = config
    cfg.validate()
    t0 = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
    datasets = robot_datasets(cfg, out)
    plan = plan_runs(cfg, list(datasets))
    result = ReproduceResult(out_dir=out, report=out / "report.md")
    todo = pending_runs(cfg, list(plan), datasets, out)
    result.skipped = len(plan) - len(todo)
    train_all(cfg, todo, datasets, out)
    result.trained = len(todo)
    result.runs = [run_record(s, run_dir(out, s), studies) for s, studies in plan.items()]
    result.files["runs"] = write_runs(out / "runs.csv", result.runs)
    result.files["predictions"] = write_predictions(out / "predictions.csv", result.runs)

    ctx = StudyContext(cfg, out, datasets, result.runs)
    result.rows = {s.name: s.rows(ctx) for s in STUDIES}
    for study in STUDIES:
        result.files.update(study.table(ctx, result.rows[study.name]))
    for study in STUDIES:
        result.files.update(study.figure(ctx, result.rows[study.name]))
    result.claims = [
        claim
        for split in cfg.splits
        for study in STUDIES
        if (claim := study.claim(ctx, result.rows[study.name], split)) is not None
    ]
    result.seconds = time.perf_counter() - t0
    result.invocations = _log_invocation(out, result, command)
    ctx = dataclasses.replace(ctx, claims=tuple(result.claims))
    result.report = _write_report(ctx, result, command)
    result.files["report"] = result.report
    return result


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished worker processes."""
    if resource is None:
        return float("nan")
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        use = resource.getrusage(who)
        total += use.ru_utime + use.ru_stime
    return total


def _read_invocations(path: Path) -> list[Invocation]:
    """The invocations logged so far (lines that cannot be read are left out)."""
    past: list[Invocation] = []
    if not path.is_file():
        return past
    for line in path.read_text().splitlines():
        try:
            d = json.loads(line)
            past.append(
                Invocation(
                    finished=str(d["finished"]),
                    seconds=float(d["seconds"]),
                    cpu_seconds=float(d.get("cpu_seconds", float("nan"))),
                    trained=int(d["trained"]),
                    skipped=int(d["skipped"]),
                    load_average_15min=float(d["load_average_15min"]),
                    command=str(d.get("command", "")),
                )
            )
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue
    return past


def _log_invocation(out: Path, result: ReproduceResult, command: str | None) -> list[Invocation]:
    """Append this invocation to ``invocations.jsonl``; return every invocation so far.

    A reproduction that was interrupted and run again is the sum of its
    invocations; the report states them all.
    """
    path = out / "invocations.jsonl"
    past = _read_invocations(path)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    past.append(
        Invocation(
            finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            seconds=round(result.seconds, 1),
            cpu_seconds=round(_cpu_seconds(), 1),
            trained=result.trained,
            skipped=result.skipped,
            load_average_15min=round(load[2], 2),
            command=command or "",
        )
    )
    atomic_write_text(path, "".join(json.dumps(dataclasses.asdict(p)) + "\n" for p in past))
    return past


def _write_report(ctx: StudyContext, result: ReproduceResult, command: str | None) -> Path:
    """``report.md``: the header and settings, each study's section in order, the files."""
    cfg, robots, sim = ctx.cfg, ctx.robots, ctx.cfg.simulation
    data = (
        md.recorded_data(list(ctx.datasets.values()))
        if cfg.data
        else md.simulated_data(
            robots,
            frames_per_robot=sim.frames_per_robot,
            frames_per_scan=sim.frames_per_scan,
            z_range=sim.z_range,
            size=sim.size,
        )
    )
    reduced = {
        m: (cfg.method_seeds.get(m) or cfg.seeds, cfg.method_robots.get(m))
        for m in cfg.methods
        if m in cfg.method_seeds or m in cfg.method_robots
    }
    sections = [
        md.header_section(
            cfg.preset,
            command,
            n_runs=len(result.runs),
            trained=result.trained,
            skipped=result.skipped,
            seconds=result.seconds,
            invocations=result.invocations,
        ),
        md.settings_section(
            cfg.recipe,
            data=data,
            weights=sorted({r.weights for r in result.runs}),
            splits=cfg.splits,
            jobs=cfg.jobs,
            threads=threads_per_run(cfg),
            train_seconds=sum(r.train_seconds for r in result.runs),
            reduced_rows=reduced,
        ),
        *(study.section(ctx, result.rows[study.name]) for study in STUDIES),
        md.files_section(),
    ]
    return md.write_markdown(result.out_dir / "report.md", sections)
