"""Tests for microdepth.physics.quality and the status of predictions, on simulated frames.

Each refusal case is built with the simulator: an empty field of view, two
robots side by side, a robot cut by the frame edge, a depth outside the
trained range; and frames that must pass (one whole robot at any depth in
range, the real OTMR frames) are checked not to be refused.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats

from microdepth._errors import ConfigError, FrameError
from microdepth.physics.quality import (
    RANGE_TAIL,
    assess_frame,
    out_of_range_status,
    range_tail_probability,
)
from microdepth.simulate import Camera, Microscope, Optics, Pose, Sample, create_robot, render_scan

DEPTHS = (-6.0, -3.0, 0.0, 3.0, 6.0)


def expose(intensity: np.ndarray, seed: int) -> np.ndarray:
    """A camera frame (default camera: shading, dust, noise) of a noise-free intensity."""
    camera = Camera()
    rng = np.random.default_rng(seed)
    field = camera.illumination(intensity.shape, rng)
    return camera.expose(intensity, field, rng)


@pytest.fixture(scope="module")
def singles() -> dict[str, np.ndarray]:
    """One whole robot per frame, 256x256, at each of `DEPTHS`."""
    out = {}
    for k, robot in enumerate(("spring", "dumbbell", "cross4")):
        pose = Pose(rotation_deg=35.0 * k, tilt_deg=3.0, offset_um=(0.4, -0.3))
        out[robot] = render_scan(robot, DEPTHS, seed=k, size=256, pose=pose).images
    return out


@pytest.fixture(scope="module")
def pairs() -> np.ndarray:
    """Two springs (0.7 scale, span 5.8 um) 14 um apart in a 512x512 frame, at `DEPTHS`."""
    scope = Microscope(Optics.preset("fast"), size=512)
    robot = create_robot("spring", scale=0.7)
    left = scope.intensity(Sample(robot, Pose(offset_um=(0.0, -7.0))), DEPTHS)
    right = scope.intensity(Sample(robot, Pose(rotation_deg=30.0, offset_um=(0.0, 7.0))), DEPTHS)
    # Thin, weak objects far apart: the transmitted intensities multiply.
    return np.stack(
        [expose(a * b, seed=k) for k, (a, b) in enumerate(zip(left, right, strict=True))]
    )


def test_one_whole_robot_is_ok(singles: dict[str, np.ndarray]) -> None:
    for robot, frames in singles.items():
        verdicts = [assess_frame(f) for f in frames]
        assert [q.status for q in verdicts] == ["ok"] * len(DEPTHS), robot
        for q in verdicts:
            r0, c0, r1, c1 = q.robots[0].core_box
            assert r0 < 128 < r1 and c0 < 128 < c1  # round the frame centre
            assert len(q.robots) == 1


def test_real_otmr_frames_are_ok() -> None:
    from importlib.resources import files

    from microdepth.io import read_frame

    paths = sorted(p for p in files("microdepth.samples").iterdir() if p.name.endswith(".jpg"))
    assert len(paths) == 6
    assert [assess_frame(read_frame(Path(str(p)))).status for p in paths] == ["ok"] * 6


def test_no_robot() -> None:
    empty = expose(np.ones((256, 256), np.float32), seed=3)  # shading, dust, noise only
    q = assess_frame(empty)
    assert q.status == "no_robot" and q.robots == () and q.box is None and not q.ok
    assert assess_frame(np.full((64, 64), 0.3, np.float32)).status == "no_robot"
    # dust on the optics is no robot, however much of it
    dusty = Camera(n_dust=40)
    rng = np.random.default_rng(4)
    field = dusty.illumination((256, 256), rng)
    q = assess_frame(dusty.expose(np.ones((256, 256), np.float32), field, rng))
    assert q.status == "no_robot", q.message


def test_two_robots_side_by_side(pairs: np.ndarray) -> None:
    verdicts = [assess_frame(f) for f in pairs]
    assert [q.status for q in verdicts] == ["multiple"] * len(DEPTHS)
    for q in verdicts:
        assert len(q.robots) == 2
        centres = sorted((r.box[1] + r.box[3]) / 2 for r in q.robots)
        # 7 um = 127 px either side of the frame centre (0.055 um pixels)
        assert centres[0] < 200 < 312 < centres[1]
    # one of the pair alone, same frame size: ok
    scope = Microscope(Optics.preset("fast"), size=512)
    robot = create_robot("spring", scale=0.7)
    alone = scope.intensity(Sample(robot, Pose(offset_um=(0.0, -7.0))), DEPTHS)
    assert [assess_frame(expose(a, seed=9)).status for a in alone] == ["ok"] * len(DEPTHS)


def test_robot_cut_by_the_edge() -> None:
    scan = render_scan("spring", DEPTHS, seed=5, size=256, pose=Pose(offset_um=(0.0, 6.0)))
    verdicts = [assess_frame(f) for f in scan.images]
    assert [q.status for q in verdicts] == ["cut_by_edge"] * len(DEPTHS)
    assert all(q.robots[0].core_box[3] == 256 for q in verdicts)  # the right border
    # the same robot moved back inside
    inside = render_scan("spring", DEPTHS, seed=5, size=256, pose=Pose(offset_um=(0.0, 1.0)))
    assert [assess_frame(f).status for f in inside.images] == ["ok"] * len(DEPTHS)


def test_robot_cut_by_the_edge_of_a_camera_frame() -> None:
    # 488 x 678 is shrunk by 5, which leaves out the last 3 rows and columns:
    # a robot cut by the right border still reaches it.
    cut = render_scan("spring", DEPTHS, seed=5, size=256, pose=Pose(offset_um=(0.0, 6.0)))
    for k, roi in enumerate(cut.images):
        frame = expose(np.ones((488, 678), np.float32), seed=20 + k)
        frame[116:372, -256:] = roi
        q = assess_frame(frame)
        assert q.status == "cut_by_edge" and q.margin_px == 0, q.message
        assert q.robots[0].box[3] == 678
        frame = expose(np.ones((488, 678), np.float32), seed=20 + k)
        frame[116:372, -340:-84] = roi  # the same robot, 84 px in from the border
        assert assess_frame(frame).status == "ok"


def test_two_robots_one_of_them_cut_is_multiple(pairs: np.ndarray) -> None:
    crop = pairs[2][:, 40:-60]  # the right robot's outer ring leaves the frame
    assert assess_frame(crop).status == "multiple"


def test_robot_seen_as_spots_is_one_robot_with_its_training_span() -> None:
    # A small dumbbell beyond focus: each ball focuses light into its own spot
    # and the rod between them vanishes in this camera's noise.
    robot = create_robot("dumbbell", scale=0.4)
    camera = Camera(gain_e_per_dn=0.5)
    train = render_scan(robot, np.linspace(0.5, 8.0, 16), seed=1, size=64, camera=camera)
    spans = [assess_frame(f).span_px for f in train.images]
    span = 1.1 * max(s for s in spans if s is not None)
    test = render_scan(robot, [2.5, 3.0, 3.5], seed=2, size=64, camera=camera).images
    assert [assess_frame(f).status for f in test] == ["multiple"] * 3
    merged = [assess_frame(f, robot_span_px=span) for f in test]
    assert [q.status for q in merged] == ["ok"] * 3
    assert all(len(q.robots) == 1 for q in merged)
    # two robots stay two: the pair is far wider than one robot ever was
    pair = np.concatenate([test[0], test[1]], axis=1)
    assert assess_frame(pair, robot_span_px=span).status == "multiple"


def test_out_of_range_status() -> None:
    rng = (-8.0, 8.0)
    k = float(stats.norm.isf(RANGE_TAIL))  # 2.33 sigmas beyond an end at the default 1 %
    assert out_of_range_status(7.8, 0.5, rng) == "ok"  # inside: never refused
    assert out_of_range_status(8.0 + 0.99 * k * 0.5, 0.5, rng) == "ok"
    assert out_of_range_status(8.0 + 1.01 * k * 0.5, 0.5, rng) == "out_of_range"
    assert out_of_range_status(-8.0 - 1.01 * k * 0.5, 0.5, rng) == "out_of_range"
    assert out_of_range_status(-8.1, 0.5, rng, tail=0.5) == "out_of_range"  # 0.5: any depth past
    assert out_of_range_status(9.0, float("nan"), rng) == "out_of_range"
    assert out_of_range_status(7.9, float("nan"), rng) == "ok"
    got = out_of_range_status(
        np.array([0.0, 8.8, -9.0, np.nan]), np.array([1.0, 0.3, 0.1, 0.1]), rng
    )
    assert list(got) == ["ok", "out_of_range", "out_of_range", "out_of_range"]
    p = range_tail_probability(np.array([8.0, 9.0, 0.0]), np.array([0.5, 1.0, 1.0]), rng)
    np.testing.assert_allclose(p, [0.5, stats.norm.cdf(-1.0), stats.norm.cdf(8.0)])
    with pytest.raises(ConfigError, match="trained_range"):
        out_of_range_status(0.0, 1.0, (1.0, 1.0))
    with pytest.raises(ConfigError, match="tail:"):
        out_of_range_status(0.0, 1.0, rng, tail=0.7)


@pytest.mark.parametrize("tail", [0.5, 0.1, RANGE_TAIL])
def test_calibrated_in_range_frames_are_refused_as_often_as_derived(tail: float) -> None:
    """True depth uniform over a range of length L, estimate z + sigma N(0, 1): a frame is
    refused when the estimate lies more than k = Phi^-1(1 - tail) sigmas past an end, so
    at each end with probability (sigma / L) [G(k) - G(k + L / sigma)], where
    G(a) = int_a^inf Q(t) dt = phi(a) - a Q(a) and Q the normal tail."""
    lo, hi, sigma = -10.0, 10.0, 1.0
    gen = np.random.default_rng(7)
    n = 2_000_000
    z = gen.uniform(lo, hi, n)
    est = z + sigma * gen.standard_normal(n)
    refused = np.mean(out_of_range_status(est, sigma, (lo, hi), tail=tail) == "out_of_range")

    def g(a: float) -> float:
        return float(stats.norm.pdf(a) - a * stats.norm.sf(a))

    k, span = float(stats.norm.isf(tail)), (hi - lo) / sigma
    expected = 2.0 / span * (g(k) - g(k + span))
    assert refused == pytest.approx(expected, abs=5.0 * np.sqrt(expected / n))
    # the former rule (refuse when depth -+ sigma leaves the range) refused 10.8 %
    former = np.mean((est - sigma < lo) | (est + sigma > hi))
    assert former == pytest.approx(2.0 / span * g(-1.0), rel=0.02)
    assert refused < 0.4 * former


def test_bad_input() -> None:
    with pytest.raises(FrameError, match=r"\(H, W\) gray frame"):
        assess_frame(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ConfigError, match="robot_fraction"):
        assess_frame(np.zeros((8, 8)), robot_fraction=0.0)
    with pytest.raises(ConfigError, match="edge_margin_px"):
        assess_frame(np.zeros((8, 8)), edge_margin_px=-1)


# ---------------------------------------------------------------------------
# status of predictions
# ---------------------------------------------------------------------------
def test_checkpoint_records_the_trained_range_and_robot_span(sim_run: Path, sim_robot: Any) -> None:
    from microdepth import _checkpoint as ckpt
    from microdepth.io import read_dataset

    _, meta = ckpt.read_checkpoint(sim_run)
    index = read_dataset(meta.data)
    train_depths = index.depth_um[meta.split.train]
    assert meta.depth_range_um == (float(train_depths.min()), float(train_depths.max()))
    lo, hi = sim_robot.trained_range
    assert lo <= meta.depth_range_um[0] < lo + 0.3 and hi - 0.3 < meta.depth_range_um[1] <= hi
    # the 3.5 um dumbbell is 64 px across; its two balls' spots fit in that
    assert 50 < meta.robot_span_px < 1.1 * 96


def test_prediction_status_of_each_case(sim_run: Path, sim_robot: Any) -> None:
    from microdepth import DepthEstimator

    est = DepthEstimator.from_checkpoint(sim_run, device="cpu")
    # the training frames' pose, other camera patterns and noise
    good = list(sim_robot.frames([1.5, 3.0, 4.0], seed=7))
    cut = sim_robot.frames([3.0], seed=9, pose=Pose(offset_um=(0.0, 2.2)))[0]
    cases = [*good, sim_robot.empty(seed=8), sim_robot.pair(2.0, seed=3), cut]
    result = est.predict_batch(cases)
    assert result.status == ["ok", "ok", "ok", "no_robot", "multiple", "cut_by_edge"]
    assert np.isfinite(result.sigma_um).all() and (result.sigma_um > 0).all()
    np.testing.assert_allclose(result.depth_um[:3], [1.5, 3.0, 4.0], atol=0.6)
    assert "robot-sized regions" in result[4].detail and "right border" in result[5].detail
    # deeper than any training frame: the estimate stays near the range's end,
    # but its interval reaches past it
    assert est.depth_range_um is not None
    hi = est.depth_range_um[1]
    beyond = list(sim_robot.frames([5.5, 6.5], seed=10))
    far = est.predict_batch(beyond)
    assert np.all(far.depth_um > hi), far.depth_um
    # refused when more than Phi^-1(1 - tail) sigmas past the end; at tail 0.5 whenever past it
    k = stats.norm.isf(est.range_tail)
    refused = [
        "out_of_range" if d - hi > k * s else "ok"
        for d, s in zip(far.depth_um, far.sigma_um, strict=True)
    ]
    assert far.status == refused, (far.depth_um, far.sigma_um)
    strict = DepthEstimator.from_checkpoint(sim_run, device="cpu", range_tail=0.5)
    assert strict.predict_batch(beyond).status == ["out_of_range"] * 2
    # the frame checks can be switched off; the range check stays, and so does
    # the robot's localisation on the network image (the empty field has none)
    loose = DepthEstimator.from_checkpoint(sim_run, device="cpu", check_frames=False)
    unchecked = loose.predict_batch(cases)
    assert set(unchecked.status) <= {"ok", "out_of_range", "no_robot"}
    assert [p.status == "no_robot" for p in unchecked] == [not p.found for p in unchecked]
    np.testing.assert_allclose(unchecked.depth_um, result.depth_um)


def test_predict_cli_writes_sigma_and_status(
    sim_run: Path, tmp_path: Path, run_cli: Callable[[str, list[str]], int], sim_robot: Any
) -> None:
    import cv2

    names = []
    cases = [*sim_robot.frames([2.0, 4.0], seed=11), sim_robot.empty(seed=12)]
    for k, frame in enumerate(cases):
        names.append(tmp_path / f"f{k}.png")
        cv2.imwrite(str(names[-1]), frame)
    out = tmp_path / "preds.csv"
    argv = ["predict", "--checkpoint", str(sim_run), "--out", str(out), "--no-progress"]
    assert run_cli("_predict", [*argv, *map(str, names)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [r["status"] for r in rows] == ["ok", "ok", "no_robot"]
    assert all(float(r["sigma_um"]) > 0 for r in rows)
    assert (
        abs(float(rows[0]["depth_um"]) - 2.0) < 0.6 and abs(float(rows[1]["depth_um"]) - 4.0) < 0.6
    )
