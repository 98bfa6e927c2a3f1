"""The grid figure (the paper's Fig. 4): uniform and adaptive grids on real and simulated frames.

`overlay_frames` picks the frames: two shipped real ones, then each robot
near focus (robot 1 also defocused), preprocessed as the model sees them.
`STUDY` draws them with each grid of the ablation (``figures/grids.png``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from microdepth.experiments.config import ABLATION_GRIDS
from microdepth.experiments.study import Study, StudyContext
from microdepth.io import read_dataset, read_frame
from microdepth.physics.preprocess import preprocess_frame
from microdepth.report import plot_grid_comparison
from microdepth.report import text as md
from microdepth.samples import real_frame_paths

__all__ = ["STUDY", "overlay_frames"]


def overlay_frames(datasets: Mapping[str, Path]) -> list[tuple[str, np.ndarray]]:
    """Frames for the grid figure, preprocessed: two real ones, then each robot near focus.

    Robot 1 also defocused (at 0.6 of its largest depth); the other robots
    near focus only, which keeps the figure small. Returns (label, (H, W)
    float image) pairs.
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


def _figure(ctx: StudyContext, rows: None) -> dict[str, Path]:
    path = ctx.fig_dir / "grids.png"
    return {"grids": plot_grid_comparison(overlay_frames(ctx.datasets), ABLATION_GRIDS, path)}


#: The grid figure (no runs, no rows).
STUDY: Study[None] = Study("grids", figure=_figure, section=lambda ctx, _: md.grids_section())
