"""Tests for microdepth.report: the reproduction report's sections and the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from microdepth.evaluate import BandBound
from microdepth.report import markdown_table, plot_bound_panels, plot_metric_bars
from microdepth.report.records import BoundRow, RobotBound, SeedSummary
from microdepth.report.text import bound_section, settings_section, table1_section
from microdepth.simulate import (
    NUISANCE,
    BoundSettings,
    Camera,
    DepthBound,
    DerivativeSteps,
    Optics,
    Pose,
)
from microdepth.train import TrainConfig


def _cell(robot: str, method: str, mse: tuple[float, float], n: int = 2) -> SeedSummary:
    return SeedSummary(
        robot=robot, split="random", method=method, grid="", fraction=1.0, n_seeds=n,
        seeds=" ".join(map(str, range(n))), mse_mean=mse[0], mse_std=mse[1], r2_mean=0.5,
        r2_std=0.25, n_train=10, n_test=4,
    )  # fmt: skip


def test_markdown_table_writes_floats_with_four_digits() -> None:
    table = markdown_table(["a", "b"], [[1.23456, "x"], [float("nan"), 3]])
    assert table.splitlines() == ["| a | b |", "|---|---|", "| 1.235 | x |", "| nan | 3 |"]


def test_table1_cells_are_mean_and_sd_and_missing_cells_a_dash() -> None:
    table = [_cell("spring", "cnn", (1.0, 0.1)), _cell("cross4", "cnn", (2.5, 0.0), n=1),
             _cell("spring", "resnet18", (0.25, 0.05))]  # fmt: skip
    lines = table1_section(["spring", "cross4"], ["random"], ["cnn", "resnet18"], table)
    text = "\n".join(lines)
    assert "| method | spring MSE | cross4 MSE | spring R^2 | cross4 R^2 |" in text
    assert "| cnn | 1.000 ± 0.100 | 2.500 ± 0.000 | 0.500 ± 0.250 | 0.500 ± 0.250 |" in text
    assert "| resnet18 | 0.250 ± 0.050 | - | 0.500 ± 0.250 | - |" in text
    # the seeds per cell are those of robot 1
    assert "Seeds per cell: cnn n=2, resnet18 n=2." in text


@pytest.mark.parametrize(("weights", "scratch"), [(["none"], True), (["imagenet", "none"], False)])
def test_settings_say_what_the_runs_were_trained_with(weights: list[str], scratch: bool) -> None:
    recipe = TrainConfig(
        recipe="paper", image_size=48, epochs=4, lr=2e-4, batch_size=16, fractions=(0.7, 0.15, 0.15)
    )
    lines = settings_section(
        recipe,
        data="simulated",
        weights=weights,
        splits=("random", "blocked"),
        jobs=2,
        threads=1,
        train_seconds=90.0,
        reduced_rows={"resnet50": ((0,), 1)},
    )
    text = "\n".join(lines)
    assert "48x48 px" in text and "lr 0.0002, batch 16, 4 epochs" in text
    assert "train/val/test 0.7/0.15/0.15" in text
    assert "- Runs: 2 at a time, 1 torch thread(s) each; their training clocks" in text
    assert "add up to 1.5 min." in text
    assert ("trained from scratch" in text) == scratch
    assert "`resnet50`: seeds 0, first 1 robot(s) only." in text


def test_metric_bars_are_drawn_per_series(tmp_path: Path) -> None:
    values = {"MSE": {"random": [(1.0, 0.1), (2.0, 0.2)], "blocked": [(3.0, 0.3), (4.0, 0.4)]}}
    path = plot_metric_bars(["2x2", "adaptive"], values, tmp_path / "bars.png", title="t")
    image = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3).astype(int)
    # matplotlib's first two colours (C0 blue, C1 orange) are both filled in
    for colour in ((31, 119, 180), (255, 127, 14)):
        assert (np.abs(image - colour).sum(axis=1) < 10).sum() > 100, colour


def _bound(depths: np.ndarray, full_um: np.ndarray) -> DepthBound:
    settings = BoundSettings(
        robot="spring", size=64, roi_size=64, image_size=32, photons_per_pixel=790.0,
        nuisance=NUISANCE, illumination="flat", optics=Optics(), camera=Camera(), pose=Pose(),
        steps=DerivativeSteps(),
    )  # fmt: skip
    nan = np.full((depths.size, 5, 5), np.nan)
    return DepthBound(depths, full_um * 0.9, full_um, full_um * 0.95, full_um, nan, nan, settings)


def _band(lo: float, rmse: float, bound: float, n: int = 3) -> BandBound:
    return BandBound(lo, lo + 2.0, n, rmse, bound * 0.95, bound, rmse / bound, bound * 0.9, bound)


def test_bound_section_sets_each_cell_against_its_robots_bound(tmp_path: Path) -> None:
    depths = np.array([-1.5, -0.5, 0.5, 1.5])
    bound = _bound(depths, depths**2 * 1e-3 + 1e-3)
    label = "bound computed for the simulated spring"
    rb = RobotBound("spring", label, bound, np.array([-2.0, 0.0, 2.0]))
    rows = [
        BoundRow("spring", "random", "cnn", 2, _band(-2.0, 1.5, 0.002)),
        BoundRow("spring", "random", "cnn", 2, _band(0.0, float("nan"), 0.002, n=0)),
        BoundRow("spring", "random", "resnet18", 1, _band(-2.0, 0.03, 0.002)),
        BoundRow("spring", "random", "resnet18", 1, _band(0.0, 0.5, 0.002)),
    ]  # fmt: skip
    text = "\n".join(bound_section([rb], rows))
    assert "## Against the physical limit" in text and "32 px input" in text
    assert "bound computed for the simulated spring." in text
    assert "| method | split | -2.0..0.0 um | 0.0..2.0 um |" in text
    assert "| bound (nm) |  | 2 | 2 |" in text
    # RMSE (RMSE / bound, frames); a band without frames is a dash
    assert "| cnn (2 seed(s)) | random | 1.5 (750x, 3) | - |" in text
    assert "| resnet18 (1 seed(s)) | random | 0.03 (15x, 3) | 0.5 (250x, 3) |" in text
    assert "The smallest ratio is 15x (resnet18, random split, spring, -2.0..0.0 um)" in text
    assert bound_section([rb], []) == []
    series = [("cnn", [r.band for r in rows[:2]]), ("resnet18", [r.band for r in rows[2:]])]
    path = plot_bound_panels({"spring": (rb.bound, series)}, tmp_path / "bound.png")
    image = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3).astype(int)
    # the bound in black, the two estimators in matplotlib's first two colours
    for colour in ((0, 0, 0), (31, 119, 180), (255, 127, 14)):
        assert (np.abs(image - colour).sum(axis=1) < 30).sum() > 50, colour
