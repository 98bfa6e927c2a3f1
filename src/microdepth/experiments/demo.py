"""`run_demo`: the main job on the built-in data, then a small reproduction."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

from microdepth.experiments.config import ReproduceConfig
from microdepth.experiments.reproduce import reproduce
from microdepth.io import write_csv
from microdepth.physics import feature_names, features_for_files
from microdepth.report import grid_overlay_for_file
from microdepth.samples import real_frame_paths

__all__ = ["DemoResult", "run_demo"]


@dataclass
class DemoResult:
    """What `run_demo` wrote: name -> path, and notes worth printing."""

    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def run_demo(
    out_dir: str | os.PathLike[str],
    *,
    progress: bool = True,
    experiment: ReproduceConfig | None = None,
) -> DemoResult:
    """The main job on the built-in data.

    Physics branch on the six shipped real frames: preprocessing, adaptive
    grid, 52 x 6 features to ``features.csv`` and one grid overlay per frame
    under ``overlays/``. Then a small version of the paper's experiment
    (`reproduce` with the ``demo`` preset: one simulated robot, ResNet-18
    with and without the physics branch and the physics branch alone, both
    splits, a few minutes on two CPU cores) under ``reproduce/``, with its
    ``report.md``.

    Parameters
    ----------
    out_dir : path
    progress : bool
    experiment : ReproduceConfig, optional
        Replaces the demo preset (its ``out`` is set to ``<out_dir>/reproduce``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out)
    frames = real_frame_paths()
    table = features_for_files(frames, "adaptive", progress=progress)
    rows = (
        [p.name, *(float(v) for v in f.ravel())]
        for p, f in zip(table.files, table.features, strict=True)
    )
    result.files["features"] = write_csv(
        out / "features.csv", ["file", *feature_names("adaptive")], rows
    )
    for p in frames:
        path, found = grid_overlay_for_file(p, out / "overlays" / f"{p.stem}_grid.png")
        result.files[f"overlay:{p.stem}"] = path
        if not found:
            result.notes.append(f"{p.name}: no robot found")
    cfg = experiment or ReproduceConfig.preset_config("demo")
    cfg = dataclasses.replace(cfg, out=str(out / "reproduce"), progress=progress)
    rep = reproduce(cfg, command=f"microdepth demo --out {out}")
    result.files["report"] = rep.report
    result.files["table1"] = rep.files["table1"]
    for key in ("pred_vs_true_random", "pred_vs_true_blocked"):
        if key in rep.files:
            result.files[key] = rep.files[key]
    for c in rep.claims:
        result.notes.append(f"{c.claim} ({c.split}): {c.observed}")
    for r in rep.table:
        result.notes.append(
            f"{r.robot} {r.split:>7} {r.method:>18}: MSE {r.mse_mean:.3f} um^2, R^2 {r.r2_mean:.3f}"
        )
    return result
