"""Experiments: the main demo job, and (later) the paper's table, ablation and data-size study."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from microdepth.io import write_csv
from microdepth.physics import feature_names, features_for_files
from microdepth.report import grid_overlay_for_file
from microdepth.samples import real_frame_paths

__all__ = ["DemoResult", "run_demo"]


@dataclass
class DemoResult:
    """What `run_demo` wrote."""

    out_dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def run_demo(out_dir: str | os.PathLike[str], *, progress: bool = True) -> DemoResult:
    """The main job on the built-in data.

    Physics branch on the six shipped real frames: preprocessing, adaptive
    grid, 52 x 6 features to ``features.csv``, and one grid overlay per frame
    under ``overlays/``.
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
    return result
