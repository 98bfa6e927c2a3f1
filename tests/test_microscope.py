"""Tests for microdepth.live.microscope and the focus lock, through Micro-Manager's core.

The simulated camera and Z stage run inside a real pymmcore-plus ``UniMMCore``;
the depth model is the session's small trained model (tests/conftest.py).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

pytest.importorskip("pymmcore_plus", reason="needs microdepth[mmcore]")

from microdepth._errors import ConfigError
from microdepth.live import (
    LOCK_COLUMNS,
    CoreZStage,
    FocusLock,
    LiveRow,
    LockRow,
    lock,
    watch,
)
from microdepth.live.microscope import TIME_TAG, Drift, SimulatedMicroscope
from microdepth.live.sources import MMCoreSource
from microdepth.predict import DepthEstimator
from microdepth.simulate import create_robot

if TYPE_CHECKING:  # the type of the `small_model` fixture
    from conftest import SmallModel


def scope_of(model: SmallModel, seed: int, **options: object) -> SimulatedMicroscope:
    robot = create_robot("dumbbell", scale=model.robot_scale)
    return SimulatedMicroscope(robot, rng=np.random.default_rng(seed), size=model.size, **options)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def estimator(small_model: SmallModel) -> DepthEstimator:
    return DepthEstimator.from_checkpoint(small_model.run, device="cpu")


def test_a_stage_driven_z_scan_tracks_the_stage(
    small_model: SmallModel, estimator: DepthEstimator
) -> None:
    scope = scope_of(small_model, 1, robot_z_um=0.0, stage_limits_um=(-20.0, 20.0))
    core = scope.install()
    lo, hi = small_model.depth_range_um
    stage = np.linspace(lo + 0.5, hi - 0.5, 25)
    estimates = []
    for z in stage:
        core.setPosition(float(z))
        core.snapImage()
        image = core.getImage()
        assert image.shape == (small_model.size, small_model.size) and image.dtype == np.uint8
        estimates.append(estimator.predict(image).depth_um)
    depth = np.array([h.depth_um for h in scope.history])
    np.testing.assert_allclose(depth, stage)  # the robot sat still at z = 0
    slope, _ = np.polyfit(stage, estimates, 1)
    assert np.corrcoef(stage, estimates)[0, 1] > 0.98
    assert 0.85 < slope < 1.15, slope


def test_the_stage_refuses_moves_outside_its_limits(small_model: SmallModel) -> None:
    scope = scope_of(small_model, 2, stage_um=1.0, stage_limits_um=(-5.0, 5.0))
    core = scope.install()
    core.setPosition(4.5)
    with pytest.raises(ConfigError, match="outside the stage limits"):
        core.setPosition(5.5)
    assert core.getPosition() == pytest.approx(4.5) == scope.stage_um
    # the lock keeps its commands inside the limits it is given
    stage = CoreZStage(core)
    focus = FocusLock(stage, target_um=0.0, limits_um=(-5.0, 4.8), gain=1.0, max_step_um=10)
    scope.place_robot(z_um=-20.0)  # the target would need the stage at -20 um
    frames = MMCoreSource(core, time_tag=TIME_TAG, max_frames=4)
    actions = []
    for frame in frames:
        *_, command, action = focus.step(frame, 6.0, 0.1, "ok")
        actions.append(action)
        assert math.isnan(command) or -5.0 <= command <= 4.8
    assert "limit" in actions and core.getPosition() == pytest.approx(-5.0)


def test_a_camera_that_stops_ends_the_watch_with_its_rows(
    small_model: SmallModel, estimator: DepthEstimator, tmp_path: Path
) -> None:
    scope = scope_of(small_model, 3, stage_um=4.0, max_frames=7)
    core = scope.install()
    rows: list[LiveRow] = []
    source = MMCoreSource(core, time_tag=TIME_TAG, idle_timeout_s=30.0)
    summary = watch(source, estimator, csv_path=tmp_path / "w.csv", on_row=rows.append)
    assert summary.n_frames == 7 and not summary.interrupted
    assert summary.seconds < 20  # ended when the camera stopped, not by the idle timeout
    assert [r.time_s for r in rows] == pytest.approx(0.05 * np.arange(7))  # the simulated clock
    with open(tmp_path / "w.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 7
    assert not core.isSequenceRunning()


def run_lock(
    model: SmallModel, estimator: DepthEstimator, *, enabled: bool, tmp_path: Path
) -> tuple[SimulatedMicroscope, list[LockRow], Path]:
    target = 4.0
    drift = Drift(z_rate_um_s=1.0, z_walk_um=0.1, xy_walk_um=0.02)
    scope = scope_of(model, 7, stage_um=target, drift=drift, stage_limits_um=(-50.0, 50.0))
    core = scope.install()
    focus = FocusLock(CoreZStage(core), target_um=target, enabled=enabled)
    rows: list[LockRow] = []
    out = tmp_path / f"lock_{enabled}.csv"
    source = MMCoreSource(core, time_tag=TIME_TAG)
    lock(source, estimator, focus, csv_path=out, on_row=rows.append, max_frames=200)
    return scope, rows, out


def test_the_lock_holds_a_drifting_robot(
    small_model: SmallModel, estimator: DepthEstimator, tmp_path: Path
) -> None:
    """1 um/s of drift (and a random walk) for 200 frames at 20 frames/s."""
    errors = {}
    for enabled in (True, False):
        scope, rows, out = run_lock(small_model, estimator, enabled=enabled, tmp_path=tmp_path)
        assert len(rows) == 200
        truth = np.array([h.depth_um for h in scope.history[:200]])
        errors[enabled] = float(np.sqrt(np.mean((truth - 4.0) ** 2)))
        with open(out, newline="") as fh:
            table = list(csv.DictReader(fh))
        assert tuple(table[0]) == LOCK_COLUMNS and len(table) == 200
        # each frame's stage position in the log is the one it was taken at
        logged = [float(r["stage_um"]) for r in table]
        np.testing.assert_allclose(logged, [h.stage_um for h in scope.history[:200]], atol=1e-5)
        if not enabled:
            assert all(r["command_um"] == "" for r in table)
    model = small_model.test_rmse_um
    print(f"lock RMS {errors[True]:.3f} um, off {errors[False]:.3f}, model {model:.3f}")
    assert errors[True] <= 2.0 * small_model.test_rmse_um
    assert errors[True] * 5.0 <= errors[False]


def test_no_stage_move_while_the_robot_is_out_of_view(
    small_model: SmallModel, estimator: DepthEstimator
) -> None:
    scope = scope_of(small_model, 9, stage_um=4.0, stage_limits_um=(-50.0, 50.0))
    core = scope.install()
    focus = FocusLock(CoreZStage(core), target_um=3.0, max_missing=8)
    rows: list[LockRow] = []

    def leave_at_frame_6(row: LockRow) -> None:
        rows.append(row)
        if row.frame == 5:
            scope.place_robot(row_um=12.0)  # 200 px sideways: out of the 96 px frame

    summary = lock(MMCoreSource(core, time_tag=TIME_TAG), estimator, focus,
                   on_row=leave_at_frame_6, max_frames=40)  # fmt: skip
    moved = [r for r in rows if math.isfinite(r.command_um)]
    assert moved and all(r.frame <= 6 for r in moved)  # frame 6 may still show it
    gone = [r for r in rows if not scope.history[r.frame].in_view]
    assert len(gone) >= 8 and all(r.status != "ok" for r in gone)
    assert all(math.isnan(r.command_um) for r in gone)
    assert rows[-1].action == "stop" and "8 frames" in summary.stopped
    assert core.getPosition() == pytest.approx(moved[-1].command_um)


def test_lock_command_on_the_simulated_microscope(
    small_model: SmallModel, run_cli: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "lock.csv"
    argv = ["lock", "--checkpoint", str(small_model.run), "--target", "4", "--frames", "30"]
    argv += ["--size", str(small_model.size), "--robot-scale", str(small_model.robot_scale)]
    argv += ["--csv", str(out), "--device", "cpu", "--quiet", "--stage-limits", "-30", "30"]
    assert run_cli("_lock", argv) == 0  # type: ignore[operator]
    err = capsys.readouterr().err
    assert "watching the simulated microscope" in err and "30 frame(s)" in err
    with open(out, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 30 and sum(r["status"] == "ok" for r in table) >= 27
    stage = np.array([float(r["stage_um"]) for r in table])
    # the robot drifts up at 1 um/s (its depth falls): the lock raises the stage after it
    assert 0.6 < stage[-1] - stage[0] < 2.0
