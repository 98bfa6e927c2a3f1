"""Tests for microdepth.report: the reproduction report's sections and the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from microdepth.report import markdown_table, plot_metric_bars
from microdepth.report.records import SeedSummary
from microdepth.report.text import settings_section, table1_section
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
        image_size=48, epochs=4, lr=2e-4, batch_size=16, fractions=(0.7, 0.15, 0.15)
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
