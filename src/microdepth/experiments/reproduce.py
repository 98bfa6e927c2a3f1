"""`reproduce`: plan, train, score, and write every study's tables, figures and the report."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microdepth.experiments import ablation, bound, datasize, diagnostics, table1
from microdepth.experiments.config import ABLATION_GRIDS, ReproduceConfig
from microdepth.experiments.cost_table import model_costs, write_costs
from microdepth.experiments.datasets import robot_datasets
from microdepth.experiments.plan import plan_runs, run_dir
from microdepth.experiments.runner import (
    RunRecord,
    pending_runs,
    run_record,
    threads_per_run,
    train_all,
    write_predictions,
    write_runs,
)
from microdepth.io import atomic_write_text, read_dataset, read_frame
from microdepth.physics.preprocess import preprocess_frame
from microdepth.report import plot_grid_comparison
from microdepth.report import text as md
from microdepth.report.records import (
    BoundRow,
    Claim,
    Invocation,
    KnockoutSummary,
    ModelCost,
    ProbeScore,
    RobotBound,
    SeedSummary,
)
from microdepth.samples import real_frame_paths

try:  # not on Windows
    import resource
except ImportError:  # pragma: no cover
    resource = None  # type: ignore[assignment]

__all__ = ["ReproduceResult", "reproduce"]


@dataclass
class ReproduceResult:
    """What `reproduce` produced.

    ``runs``: every planned run; ``table``, ``ablation``, ``datasize``: the
    studies' summaries over seeds; ``bound``: the Table I cells' test RMSE per
    depth band beside each robot's bound; ``claims``: the paper's claims checked;
    ``files``: name -> path of every file written; ``trained`` and
    ``skipped``: runs trained by this call and found done; ``invocations``:
    this call and the earlier ones on the same output folder.
    """

    out_dir: Path
    report: Path
    files: dict[str, Path] = field(default_factory=dict)
    runs: list[RunRecord] = field(default_factory=list)
    table: list[SeedSummary] = field(default_factory=list)
    ablation: list[SeedSummary] = field(default_factory=list)
    datasize: list[SeedSummary] = field(default_factory=list)
    bound: list[BoundRow] = field(default_factory=list)
    claims: list[Claim] = field(default_factory=list)
    seconds: float = 0.0
    trained: int = 0
    skipped: int = 0
    invocations: list[Invocation] = field(default_factory=list)


@dataclass(frozen=True)
class _Diagnostics:
    focus: diagnostics.FocusStudy
    probe: list[ProbeScore]
    knockout: list[KnockoutSummary]
    bounds: dict[str, RobotBound]


def reproduce(config: ReproduceConfig, *, command: str | None = None) -> ReproduceResult:
    """Run the paper's experiments as ``config`` says and write the report.

    Every training run is one `microdepth.train.train` call with its own
    folder under ``<out>/runs``; a finished run made with the same settings
    is reused (`microdepth.experiments.plan.run_state`) and an interrupted
    one resumes, so running the same command again continues where it stopped.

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
    robots = list(datasets)
    plan = plan_runs(cfg, robots)
    result = ReproduceResult(out_dir=out, report=out / "report.md")
    todo = pending_runs(cfg, list(plan), datasets, out)
    result.skipped = len(plan) - len(todo)
    train_all(cfg, todo, datasets, out)
    result.trained = len(todo)
    result.runs = [run_record(s, run_dir(out, s), studies) for s, studies in plan.items()]

    methods = list(dict.fromkeys(cfg.methods))
    costs = model_costs(cfg, methods, out, datasets[robots[0]]) if methods else {}
    diag = _Diagnostics(
        focus=diagnostics.focus_study(cfg.recipe.input_size, datasets),
        probe=diagnostics.physics_probe(cfg, datasets),
        knockout=diagnostics.fusion_knockout(result.runs, out, datasets),
        bounds=bound.robot_bounds(cfg, datasets),
    )
    result.table = table1.table_rows(result.runs)
    result.bound = bound.bound_rows(result.runs, diag.bounds)
    result.ablation = ablation.ablation_rows(cfg.ablation, result.runs)
    result.datasize = datasize.datasize_rows(cfg.datasize, result.runs)
    result.files.update(_write_tables(out, result, costs, diag))
    result.files.update(_figures(cfg, out, result, datasets))
    bound_png = bound.bound_figure(result.bound, diag.bounds, out / "figures" / "bound.png")
    if bound_png is not None:
        result.files["bound_figure"] = bound_png
    result.claims = _claims(cfg, robots[0], result)
    result.seconds = time.perf_counter() - t0
    result.invocations = _log_invocation(out, result, command)
    result.report = _write_report(cfg, result, datasets, list(costs.values()), diag, command)
    result.files["report"] = result.report
    return result


def _write_tables(
    out: Path, result: ReproduceResult, costs: dict[str, ModelCost], diag: _Diagnostics
) -> dict[str, Path]:
    """Every CSV file (and the focus figure, drawn from the same study); name -> path."""
    return {
        "runs": write_runs(out / "runs.csv", result.runs),
        "predictions": write_predictions(out / "predictions.csv", result.runs),
        "table1": table1.write_table1(out / "table1.csv", result.table, costs),
        "ablation": ablation.write_ablation(out / "ablation.csv", result.ablation),
        "datasize": datasize.write_datasize(out / "datasize.csv", result.datasize),
        "cost": write_costs(out / "cost.csv", list(costs.values())),
        "bound": bound.write_bound_table(out / "bound.csv", result.bound),
        **diagnostics.write_diagnostics(out, diag.focus, diag.probe, diag.knockout),
    }


def _figures(
    cfg: ReproduceConfig, out: Path, result: ReproduceResult, datasets: dict[str, Path]
) -> dict[str, Path]:
    """The figures of Table I, the ablation, the data-size study and the grids."""
    fig_dir = out / "figures"
    robots = list(datasets)
    files = table1.prediction_figures(result.runs, robots, cfg.methods, cfg.splits, fig_dir)
    if result.ablation:
        files["ablation"] = ablation.ablation_figure(
            result.ablation, cfg.ablation.model, robots[0], fig_dir / "ablation_grids.png"
        )
    if result.datasize:
        files["datasize"] = datasize.datasize_figure(
            result.datasize, robots[0], fig_dir / "datasize.png"
        )
    files["grids"] = plot_grid_comparison(
        _overlay_frames(datasets), ABLATION_GRIDS, fig_dir / "grids.png"
    )
    return files


def _overlay_frames(datasets: dict[str, Path]) -> list[tuple[str, np.ndarray]]:
    """Frames for the grid figure, preprocessed: two real ones, then each robot near focus.

    Robot 1 also defocused (at 0.6 of its largest depth); the other robots
    near focus only, which keeps the figure small.
    """
    frames: list[tuple[str, np.ndarray]] = []
    real = real_frame_paths()
    for p in (real[0], real[-1]):
        frames.append((f"real {p.stem}", preprocess_frame(read_frame(p), source=p).image))
    for k, (robot, path) in enumerate(datasets.items()):
        index = read_dataset(path)
        z = index.depth_um
        for target in (0.0, float(z.max()) * 0.6) if k == 0 else (0.0,):
            i = int(np.argmin(np.abs(z - target)))
            img = preprocess_frame(index.load(i), source=index.frame_name(i)).image
            frames.append((f"{robot} z={z[i]:.1f} um", img))
    return frames


def _claims(cfg: ReproduceConfig, robot: str, result: ReproduceResult) -> list[Claim]:
    """The paper's three headline claims on robot 1, for each split (where their runs exist)."""
    claims = []
    for split in cfg.splits:
        found = (
            table1.fusion_claim(robot, split, result.table, result.runs),
            ablation.grid_claim(robot, split, cfg.ablation.model, result.ablation, result.runs),
            datasize.datasize_claim(robot, split, result.datasize, result.runs),
        )
        claims += [c for c in found if c is not None]
    return claims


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


def _write_report(
    cfg: ReproduceConfig,
    result: ReproduceResult,
    datasets: dict[str, Path],
    costs: list[ModelCost],
    diag: _Diagnostics,
    command: str | None,
) -> Path:
    """``report.md``: the sections of `microdepth.report.text`, in order."""
    robots, sim = list(datasets), cfg.simulation
    data = (
        md.recorded_data(list(datasets.values()))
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
        md.table1_section(robots, cfg.splits, cfg.methods, result.table),
        md.cost_section(
            costs, image_size=cfg.recipe.input_size, batch_size=cfg.cost.batch_size, robot=robots[0]
        ),
        md.prediction_figures_section(
            [s for s in cfg.splits if f"pred_vs_true_{s}" in result.files]
        ),
        md.ablation_section(cfg.ablation.model, robots[0], result.ablation),
        md.datasize_section(robots[0], result.datasize),
        md.claims_section(result.claims),
        md.bound_section(list(diag.bounds.values()), result.bound),
        md.focus_section(diag.focus.correlations),
        md.probe_section(diag.probe),
        md.knockout_section(diag.knockout),
        md.grids_section(),
        md.files_section(),
    ]
    return md.write_markdown(result.out_dir / "report.md", sections)
