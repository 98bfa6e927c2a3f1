"""The focus lock against a known noise model, for loop delays of 0..3 frames.

The simulated microscope is read on demand (`SimulatedMicroscope.source`), so
each frame's loop delay is exactly what ``camera_delay_frames`` says, and the
depths come from `TrueDepthEstimator`: the true depth plus Gaussian noise of
``SIGMA`` um. The RMS depth error the lock reaches is then a property of the
controller, compared with the RMSE of its measurements (``SIGMA``).
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from microdepth._errors import ConfigError
from microdepth._predictions import REFERENCE_COLUMNS
from microdepth.live import LOCK_COLUMNS, FocusLock, LockRow, lock
from microdepth.live.microscope import Drift, SimulatedMicroscope
from microdepth.live.truth import TrueDepthEstimator
from microdepth.simulate import create_robot

#: Noise of the stand-in estimates, um (their RMSE).
SIGMA = 0.1
TARGET = 2.0
#: Frames left out of the RMS at the start: the filter's and the loop's settling.
SETTLE = 20
N_FRAMES = 120
DELAYS = (0, 1, 2, 3, "random")


def scope_with(delay: int | str, seed: int, **options: object) -> SimulatedMicroscope:
    """The held-out case: 0.5 um/s of drift (and a small walk) at 10 frames/s."""
    options = {"drift": Drift(0.5, 0.05), "stage_um": TARGET} | options
    return SimulatedMicroscope(
        create_robot("dumbbell", scale=0.4), rng=np.random.default_rng(seed), size=32,
        interval_s=0.1, camera_delay_frames=delay, **options,  # type: ignore[arg-type]
    )  # fmt: skip


def run_lock(
    scope: SimulatedMicroscope, focus: FocusLock, *, stage: bool = True, **options: object
) -> tuple[list[LockRow], object]:
    rows: list[LockRow] = []
    est = TrueDepthEstimator(scope, SIGMA, np.random.default_rng(99), **options)  # type: ignore[arg-type]
    summary = lock(scope.source(stage=stage), est, focus, on_row=rows.append, max_frames=N_FRAMES)
    return rows, summary


def rms_error(scope: SimulatedMicroscope) -> float:
    depth = np.array([shot.depth_um for shot in scope.history[SETTLE:N_FRAMES]])
    return float(np.sqrt(np.mean((depth - TARGET) ** 2)))


def test_the_simulated_camera_lags_the_commands_by_its_delay() -> None:
    for delay in (0, 2):
        scope = scope_with(delay, 0, drift=Drift())
        for k, (_, shot) in enumerate(scope.frames(6)):
            assert shot.delay_frames == min(delay, k)  # none before the first frame
            scope.stage_um = 10.0 + k  # a move sent after frame k ...
        shown = [shot.stage_um for shot in scope.history]
        # ... first shows in frame k + delay + 1
        assert shown == [TARGET] * (delay + 1) + [10.0 + k for k in range(5 - delay)]
    lags = [shot.delay_frames for _, shot in scope_with("random", 1).frames(60)]
    assert set(lags) == {0, 1, 2, 3} and all(b <= a + 1 for a, b in itertools.pairwise(lags))
    with pytest.raises(ConfigError, match="camera_delay_frames"):
        scope_with(-1, 0)


@pytest.mark.parametrize("stage", (True, False), ids=("stage recorded", "no stage"))
@pytest.mark.parametrize("delay", DELAYS)
def test_the_lock_holds_within_twice_the_measurement_error_for_any_delay(
    delay: int | str, stage: bool
) -> None:
    """With the defaults, for a delay of 0..3 frames or one that changes per frame.

    With recorded stage positions a move is in flight until a frame shows it,
    and the delay is inferred (the default guess, 2, is wrong for 0, 1 and 3).
    """
    scope = scope_with(delay, 5)
    focus = FocusLock(scope, target_um=TARGET)
    rows, summary = run_lock(scope, focus, stage=stage)
    assert len(rows) == N_FRAMES and not summary.failure  # type: ignore[attr-defined]
    if stage and delay != "random":
        assert focus.delay_inferred and focus.delay_frames == delay
        assert summary.delay_frames == delay  # type: ignore[attr-defined]
    error = rms_error(scope)
    print(f"delay {delay}, stage {stage}: RMS {error:.3f} um")
    assert error <= 2.0 * SIGMA


def test_the_lock_off_leaves_the_robot_to_drift() -> None:
    """The reference the RMS above is small against: 0.5 um/s for 12 s."""
    scope = scope_with(0, 5)
    rows, _ = run_lock(scope, FocusLock(scope, target_um=TARGET, enabled=False))
    assert all(r.action == "off" for r in rows[1:]) and scope.stage_um == TARGET
    assert rms_error(scope) > 20 * SIGMA


def test_a_target_outside_the_trained_depths_is_refused() -> None:
    scope = scope_with(0, 0)
    with pytest.raises(ConfigError, match=r"target 10 um .* \(1 \.\. 5\.8 um\)"):
        run_lock(scope, FocusLock(scope, target_um=10.0), depth_range_um=(1.0, 5.8))
    assert scope.history == [] and scope.stage_um == TARGET  # not a frame read, no move
    inside = FocusLock(scope, target_um=5.8)
    run_lock(scope, inside, depth_range_um=(1.0, 5.8))  # the range's edge is inside it


def test_a_stage_pinned_at_a_limit_is_logged_and_fails_the_lock() -> None:
    """The robot drifts 2 um/s; the lock's stage range ends 1 um above the start."""
    scope = scope_with(0, 2, drift=Drift(2.0))
    focus = FocusLock(scope, target_um=TARGET, limits_um=(-10.0, TARGET + 1.0), max_missing=10)
    rows, summary = run_lock(scope, focus)
    at_limit = [r for r in rows if r.stage_um == pytest.approx(TARGET + 1.0)]
    assert len(at_limit) >= 9
    # every frame taken with the stage at the limit says so (none is a "hold"), and
    # so does the one that sent it there (its command clipped)
    assert all(r.action == "limit" for r in at_limit)
    assert [r.action for r in rows].count("limit") == summary.n_limit == 10  # type: ignore[attr-defined]
    assert "pinned at a limit for 10 frames" in summary.failure  # type: ignore[attr-defined]
    assert rows[-1].action == "limit" and len(rows) < N_FRAMES  # it stopped


def test_a_lock_that_never_saw_the_robot_fails() -> None:
    scope = scope_with(0, 4)
    scope.place_robot(row_um=100.0)  # out of view from the first frame
    focus = FocusLock(scope, target_um=TARGET, max_missing=200)
    rows, summary = run_lock(scope, focus)
    assert len(rows) == N_FRAMES and all(math.isnan(r.command_um) for r in rows)
    assert summary.stopped == "" and "no frame of 120 gave an ok depth" in summary.failure  # type: ignore[attr-defined]


@dataclass(frozen=True)
class _Refined:
    """A prediction with the reference fields of `microdepth.predict.FramePrediction`."""

    depth_um: float
    sigma_um: float
    status: str
    found: bool
    detail: str
    refined_depth_um: float
    refined_sigma_um: float
    match_chi2: float
    match_r2: float
    refined: bool


class BiasedRefinedTruth(TrueDepthEstimator):
    """A network ``BIAS`` um off the true depth + noise, and a refined depth of the true
    depth + noise, flagged refined when ``refines`` (a poor match otherwise)."""

    BIAS = 1.0

    def __init__(self, scope: SimulatedMicroscope, refines: bool) -> None:
        super().__init__(scope, SIGMA, np.random.default_rng(99))
        self.refines = refines
        self.reference = object()  # stands for a z-stack reference: adds the CSV columns

    def predict(self, image: np.ndarray) -> _Refined:  # type: ignore[override]
        p = super().predict(image)
        net = p.depth_um + self.BIAS
        # the refined depth is the right one either way: only the flag says to use it
        return _Refined(net, SIGMA, p.status, p.found, p.detail, p.depth_um, SIGMA, 1.0, 0.99,
                        self.refines)  # fmt: skip


@pytest.mark.parametrize("refines", (True, False), ids=("refined", "not refined"))
def test_the_lock_acts_on_the_refined_depth_when_there_is_one(
    refines: bool, tmp_path: Path
) -> None:
    """The network is 1 um off: the lock holds the target only when it is fed the refined
    depth, and is held 1 um off it on the network's depth when the match is poor."""
    scope = scope_with(0, 5)
    focus = FocusLock(scope, target_um=TARGET)
    rows: list[LockRow] = []
    est = BiasedRefinedTruth(scope, refines)
    out = tmp_path / "lock.csv"
    lock(scope.source(), est, focus, on_row=rows.append, max_frames=N_FRAMES, csv_path=out)
    depth = np.array([shot.depth_um for shot in scope.history[SETTLE:N_FRAMES]])
    if refines:
        assert rms_error(scope) <= 2.0 * SIGMA
    else:  # the network reads BIAS too deep, so the lock holds the robot BIAS too shallow
        assert abs(float(np.mean(depth)) - (TARGET - est.BIAS)) < 2.0 * SIGMA
    ok = [r for r in rows if r.status == "ok"]
    assert all(r.refined is refines for r in ok)
    assert [r.refined_depth_um for r in ok] == pytest.approx(
        [r.depth_um - est.BIAS for r in ok], abs=1e-9
    )
    with open(out, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == LOCK_COLUMNS + REFERENCE_COLUMNS
    assert {r["refined"] for r in table} == {str(int(refines))}
    assert float(table[-1]["refined_depth_um"]) == pytest.approx(
        rows[-1].refined_depth_um, abs=1e-6
    )


def test_the_lock_csv_is_unchanged_without_a_reference(tmp_path: Path) -> None:
    scope = scope_with(0, 5)
    est = TrueDepthEstimator(scope, SIGMA, np.random.default_rng(99))
    out = tmp_path / "lock.csv"
    lock(scope.source(), est, FocusLock(scope, target_um=TARGET), max_frames=3, csv_path=out)
    with open(out, newline="") as fh:
        assert tuple(next(csv.reader(fh))) == LOCK_COLUMNS
