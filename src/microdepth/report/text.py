"""The reproduction report's text, one function per section.

Each section function returns the section's markdown lines (ending with a
blank line); `write_markdown` joins sections into ``report.md``. The
sections read the records of `microdepth.report.records` and plain settings,
so the report says only what was computed and saved. The sections on the
physics (the bound, focus measures, probe, knockout) are
`microdepth.report.physics_text`'s, re-exported here.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Mapping, Sequence

import torch

from microdepth.cost import versions
from microdepth.report._markdown import Lines, markdown_table, write_markdown
from microdepth.report.physics_text import (
    bound_section,
    focus_section,
    knockout_section,
    probe_section,
)
from microdepth.report.records import Claim, Invocation, ModelCost, SeedSummary
from microdepth.train import TrainConfig

__all__ = [
    "Lines",
    "ablation_section",
    "bound_section",
    "claims_section",
    "cost_section",
    "datasize_section",
    "files_section",
    "focus_section",
    "grids_section",
    "header_section",
    "knockout_section",
    "markdown_table",
    "prediction_figures_section",
    "probe_section",
    "recorded_data",
    "settings_section",
    "simulated_data",
    "table1_section",
    "write_markdown",
]


def _pm(mean: float, sd: float, digits: int = 3) -> str:
    """``mean ± sd``, or ``-`` for a cell without runs."""
    if not math.isfinite(mean):
        return "-"
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


# ----------------------------------------------------------------------------
# header and settings
# ----------------------------------------------------------------------------
def header_section(
    preset: str,
    command: str | None,
    *,
    n_runs: int,
    trained: int,
    skipped: int,
    seconds: float,
    invocations: Sequence[Invocation],
) -> Lines:
    """Title, the command, the runs done now and before, and the software and machine."""
    lines = [f"# Reproduction of the paper's experiments ({preset} preset)", ""]
    if command:
        lines += ["Made by:", "", "```bash", command, "```", ""]
    v = versions()
    machine = (
        f"microdepth {v['microdepth']}, torch {v['torch']}, {platform.machine()} "
        f"{platform.system()}, {torch.get_num_threads()} threads"
        + (f", {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", CPU only")
    )
    lines += [
        f"{n_runs} training runs ({trained} trained now, {skipped} found done); "
        f"wall time of this invocation {seconds / 60:.1f} min"
        + _invocations_note(invocations)
        + f"; {machine}.",
        "",
    ]
    return lines


def _invocations_note(invocations: Sequence[Invocation]) -> str:
    """This invocation's CPU time and load; earlier invocations that trained runs."""
    if not invocations:
        return ""
    now = invocations[-1]
    text = (
        f" (CPU time {now.cpu_seconds / 60:.1f} min; 15-min load "
        f"average {now.load_average_15min:.1f} on {os.cpu_count()} cores at the end)"
    )
    earlier = [p for p in invocations[:-1] if p.trained]
    if earlier:
        text += "; earlier invocations that trained runs: " + ", ".join(
            f"{p.finished}: {p.trained} run(s) in {p.seconds / 60:.1f} min "
            f"(CPU {p.cpu_seconds / 60:.0f} min, load {p.load_average_15min:.1f})"
            for p in earlier
        )
    return text


def recorded_data(paths: Sequence[str | os.PathLike[str]]) -> str:
    """The Settings section's description of the user's recordings."""
    return "the user's recordings: " + ", ".join(f"`{p}`" for p in paths)


def simulated_data(
    robots: Sequence[str],
    *,
    frames_per_robot: int,
    frames_per_scan: int,
    z_range: tuple[float, float],
    size: int,
) -> str:
    """The Settings section's description of the simulated robots (robot 1 first)."""
    return (
        f"simulated (`microdepth.simulate.simulate_dataset`): robots "
        f"{', '.join(robots)} ({robots[0]} is robot 1), {frames_per_robot} frames each, "
        f"{frames_per_scan} frames per scan (one random pose per scan, depths uniform in "
        f"{z_range[0]:g}..{z_range[1]:g} um), {size} px frames"
    )


def settings_section(
    recipe: TrainConfig,
    *,
    data: str,
    weights: Sequence[str],
    splits: Sequence[str],
    jobs: int,
    threads: int,
    train_seconds: float,
    reduced_rows: Mapping[str, tuple[tuple[int, ...], int | None]],
) -> Lines:
    """Data, input, training recipe, splits, metrics and how the runs were spread.

    Parameters
    ----------
    recipe : TrainConfig
        The recipe of every run (input side, optimiser, epochs, split shares).
    data : str
        `recorded_data` or `simulated_data`.
    weights : the initial weights the runs used (``"none"``: from scratch)
    threads : torch threads per run (0: torch's default)
    train_seconds : the runs' training clocks (epochs only) added up
    reduced_rows : method -> (its seeds, the number of robots it runs on or None)
        Table I rows run with fewer seeds or robots than the others.
    """
    scratch = list(weights) == ["none"]
    recipe = recipe.resolved()
    optimiser = "Adam" if recipe.recipe == "paper" else f"the {recipe.recipe} recipe (AdamW)"
    lines = [
        "## Settings",
        "",
        f"- Data: {data}.",
        f"- Input: preprocessing chain (ROI around the robot) then {recipe.image_size}x"
        f"{recipe.image_size} px (paper: 224x224).",
        f"- Training: {optimiser}, lr {recipe.lr:g}, batch {recipe.batch_size}, "
        f"{recipe.epochs} epochs (paper: 20), model of the epoch with the lowest validation MSE "
        "kept; initial weights: "
        f"{', '.join(weights)}"
        + (
            " (everything trained from scratch: ImageNet weights are not used)." if scratch else "."
        ),
        f"- Splits: {', '.join(splits)}, train/val/test "
        f"{'/'.join(f'{f:g}' for f in recipe.fractions)}. "
        "`random` is the OTMR protocol (frames shuffled), so neighbouring frames of a scan "
        "fall on both sides; `blocked` keeps whole scans (or runs of consecutive frames) on "
        "one side. A seed sets the split, the initialisation and the shuffling, so the spread "
        "over seeds includes the choice of test frames.",
        "- MSE in um^2 and R^2 on the test split; mean ± sample standard deviation over the "
        "seeds listed.",
        f"- Runs: {jobs} at a time"
        + (f", {threads} torch thread(s) each" if threads else "")
        + f"; their training clocks (epochs only) add up to {train_seconds / 60:.1f} min.",
    ]
    reduced = [
        f"`{m}`: seeds {', '.join(map(str, seeds))}"
        + (f", first {n_robots} robot(s) only" if n_robots is not None else "")
        for m, (seeds, n_robots) in reduced_rows.items()
    ]
    if reduced:
        lines.append("- Fewer runs for the expensive rows: " + "; ".join(reduced) + ".")
    lines.append("")
    return lines


# ----------------------------------------------------------------------------
# Table I
# ----------------------------------------------------------------------------
def table1_section(
    robots: Sequence[str],
    splits: Sequence[str],
    methods: Sequence[str],
    table: Sequence[SeedSummary],
) -> Lines:
    """Table I: test MSE and R^2 (mean ± sd over seeds) of every method on every robot."""
    lines = ["## Table I: depth regression", ""]
    cells = {(r.robot, r.split, r.method): r for r in table}
    for split in splits:
        header = ["method", *(f"{rb} MSE" for rb in robots), *(f"{rb} R^2" for rb in robots)]
        rows = []
        for m in methods:
            found = [cells.get((rb, split, m)) for rb in robots]
            rows.append(
                [
                    m,
                    *(_pm(c.mse_mean, c.mse_std) if c else "-" for c in found),
                    *(_pm(c.r2_mean, c.r2_std) if c else "-" for c in found),
                ]
            )
        seeds_note = ", ".join(
            f"{m} n={cells[(robots[0], split, m)].n_seeds}"
            for m in methods
            if (robots[0], split, m) in cells
        )
        lines += [f"### {split} split", "", markdown_table(header, rows), ""]
        lines += [f"Seeds per cell: {seeds_note}.", ""]
    return lines


def cost_section(
    costs: Sequence[ModelCost], *, image_size: int, batch_size: int, robot: str
) -> Lines:
    """Model size and speed of the Table I methods (timed on ``batch_size`` frames of ``robot``)."""
    lines = [
        f"Model size and speed ({image_size} px input; throughput on batches of "
        f"{batch_size} frames of {robot}, FP32, {_cost_device(costs)}, physics "
        "branch (robot localisation included) counted; GFLOPs are thop multiply-accumulates, "
        "the paper's convention; the paper's throughput is on an A100 at batch 128):",
        "",
    ]
    header = [
        "method",
        "params (M)",
        "GFLOPs",
        "params at 224 (M)",
        "GFLOPs at 224",
        "throughput (frames/s)",
    ]
    rows = [
        [
            c.method,
            f"{c.params / 1e6:.2f}",
            f"{c.gflops:.3f}",
            f"{c.params_224 / 1e6:.2f}",
            f"{c.gflops_224:.2f}",
            f"{c.throughput_fps:.0f}",
        ]
        for c in costs
    ]
    return [*lines, markdown_table(header, rows), ""]


def _cost_device(costs: Sequence[ModelCost]) -> str:
    if not costs:
        return "-"
    c = costs[0]
    text = f"on {c.device_name}, {c.threads} torch thread(s)"
    if c.device == "cpu" and math.isfinite(c.load_average):
        text += f", 1-min load average {c.load_average:.1f} while timing"
    return text


def prediction_figures_section(splits: Sequence[str]) -> Lines:
    """Links to the predicted-vs-true and residual figures of the ``splits`` that have them."""
    lines: Lines = []
    for split in splits:
        lines += [
            f"![predicted vs true, {split} split](figures/pred_vs_true_{split}.png)",
            "",
            f"![residual vs depth, {split} split](figures/residual_vs_depth_{split}.png)",
            "",
        ]
    return lines


# ----------------------------------------------------------------------------
# grid ablation, data size, claims
# ----------------------------------------------------------------------------
def ablation_section(model: str, robot: str, rows: Sequence[SeedSummary]) -> Lines:
    """The grid ablation (Fig. 5): ``model`` on ``robot`` with each grid; empty without rows."""
    if not rows:
        return []
    cells = [
        [r.split, r.grid, r.n_seeds, _pm(r.mse_mean, r.mse_std), _pm(r.r2_mean, r.r2_std, 4)]
        for r in rows
    ]
    return [
        f"## Grid ablation ({model}, {robot})",
        "",
        markdown_table(["split", "grid", "seeds", "MSE", "R^2"], cells),
        "",
        "![grid ablation](figures/ablation_grids.png)",
        "",
    ]


def datasize_section(robot: str, rows: Sequence[SeedSummary]) -> Lines:
    """The training-data-size study (Fig. 6) on ``robot``; empty without rows."""
    if not rows:
        return []
    cells = [
        [r.split, r.method, f"{100 * r.fraction:.0f} %", r.n_train, r.n_seeds,
         _pm(r.mse_mean, r.mse_std), _pm(r.r2_mean, r.r2_std, 4)]
        for r in rows
    ]  # fmt: skip
    header = ["split", "method", "data", "train frames", "seeds", "MSE", "R^2"]
    return [
        f"## Training-data size ({robot})",
        "",
        markdown_table(header, cells),
        "",
        "![data size](figures/datasize.png)",
        "",
    ]


def claims_section(claims: Sequence[Claim]) -> Lines:
    """The paper's claims with what was observed here; empty without claims."""
    if not claims:
        return []
    rows = [
        [
            c.claim,
            c.split,
            c.paper,
            c.observed,
            "yes" if c.holds else "no",
            c.seeds + (f" ({c.seeds_lower} lower)" if c.seeds_lower != c.seeds else ""),
        ]
        for c in claims
    ]
    return [
        "## The paper's claims, checked",
        "",
        "`holds` compares the means over the seeds; `seeds` counts the seeds for which it "
        "holds run against run (the same seed gives both runs the same test frames); for "
        "the first claim the count of seeds where the fused model is lower at all is in "
        "brackets.",
        "",
        markdown_table(["claim", "split", "paper", "here", "holds", "seeds"], rows),
        "",
    ]


# ----------------------------------------------------------------------------
# grids and files
# ----------------------------------------------------------------------------
def grids_section() -> Lines:
    """The grid figure (Fig. 4) on real and simulated frames."""
    return [
        "## Grids (Fig. 4)",
        "",
        "Uniform and adaptive grids on two shipped real frames (OTMR robot 16) and on simulated "
        "frames, preprocessed as the model sees them (fine cells cyan, coarse cells amber, robot "
        "box red).",
        "",
        "![grids](figures/grids.png)",
        "",
    ]


def files_section() -> Lines:
    """What the output folder holds."""
    return [
        "## Files",
        "",
        "`table1.csv`, `ablation.csv`, `datasize.csv` (aggregates), `runs.csv` (one row per "
        "run), `predictions.csv` (every test prediction), `cost.csv`, `focus_correlation.csv`, "
        "`physics_probe.csv`, `fusion_knockout.csv`, `bound.csv` (test RMSE per depth band "
        "beside the bound), `config.json`, `invocations.jsonl`; every "
        "run's folder (config, split, history, checkpoint) under `runs/`.",
        "",
    ]
