"""The signed measures: odd in z on simulated scans where the paper's six are even; shapes,
names, pooling and background against independent references; the shipped real frames."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from microdepth._errors import InputError
from microdepth.cli import main
from microdepth.io import read_frame
from microdepth.physics import PhysicsBranch, extract_features, feature_names, locate_robots
from microdepth.physics.focus import METRICS, NUM_METRICS
from microdepth.physics.grids import grid_partition, uniform_cells
from microdepth.physics.preprocess import preprocess_frame, to_uint8
from microdepth.physics.signed import SIGNED_METRICS, background_level, cell_means, signed_maps
from microdepth.samples import real_frame_paths
from microdepth.simulate import Pose, create_robot, render_scan

ROBOTS = ("cross4", "dumbbell", "spring")
POSES = (Pose(), Pose(rotation_deg=80.0, tilt_deg=20.0))
FINE = slice(0, 36)  # the adaptive grid's 6x6 cells on the robot box


def _scan_pair(robot: str, pose: Pose, z: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames at -z and +z (2, 96, 96) in [0, 1], and one box for both: the union of theirs
    (so the cells at -z and +z cover the same pixels)."""
    scan = render_scan(create_robot(robot, scale=0.4), [-z, z], seed=3, size=96, pose=pose)
    x = torch.from_numpy(scan.images).float() / 255.0
    boxes, found = locate_robots(x)
    assert bool(found.all())
    union = torch.cat((boxes[:, :2].min(0).values, boxes[:, 2:].max(0).values))
    return x, union.expand(2, 4).contiguous()


@pytest.mark.parametrize("z", [1.0, 2.0])
@pytest.mark.parametrize("robot", ROBOTS)
def test_signed_measures_change_sign_across_focus_and_the_paper_measures_do_not(
    robot: str, z: float
) -> None:
    for pose in POSES:
        x, boxes = _scan_pair(robot, pose, z)
        feats = extract_features(x, "adaptive", boxes=boxes, measures="signed")  # (2, 52, 8)
        fine = feats[:, FINE]
        # curvature: the robot's cells together, negative before focus, positive after
        curv = fine[:, :, NUM_METRICS + 1].mean(1)
        assert float(curv[0]) < 0.0 < float(curv[1]), (robot, pose, z, curv)
        # contrast: the pattern over the robot's cells flips (I - I0 ~ -z laplacian(phi))
        contrast = fine[:, :, NUM_METRICS].numpy()
        assert np.corrcoef(contrast[0], contrast[1])[0, 1] < -0.3, (robot, pose, z)
        # the paper's six: same sign, and within a factor 4 of each other at -z and +z
        paper = fine[:, :, :NUM_METRICS].mean(1).numpy()
        odd = np.abs(paper[0] - paper[1]) / np.abs(paper[0] + paper[1])
        assert (paper > 0).all() and (odd < 0.6).all(), (
            robot,
            pose,
            z,
            dict(zip(METRICS, odd, strict=True)),
        )
        # a signed measure that flips has |a - b| > |a + b|
        assert abs(float(curv[0] - curv[1])) > abs(float(curv[0] + curv[1]))


def test_shape_names_and_the_paper_part_unchanged() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (3, 64, 64), dtype=np.uint8)
    paper = extract_features(frames, "adaptive")
    signed = extract_features(frames, "adaptive", measures="signed")
    assert paper.shape == (3, 52, 6) and signed.shape == (3, 52, 8)
    torch.testing.assert_close(signed[..., :NUM_METRICS], paper, rtol=0, atol=0)
    names = feature_names("adaptive", "signed")
    assert len(names) == 52 * 8 == PhysicsBranch(measures="signed").num_features
    assert names[:8] == [f"c00_{m}" for m in (*METRICS, *SIGNED_METRICS)]
    assert names[-1] == "c51_curvature" and feature_names("uniform:2") == [
        f"c{c:02d}_{m}" for c in range(4) for m in METRICS
    ]
    assert extract_features(frames, "uniform:2", measures="signed").shape == (3, 4, 8)
    with pytest.raises(InputError, match="measures must be one of paper, signed"):
        extract_features(frames, measures="odd")


def test_cell_means_match_numpy_slices() -> None:
    rng = np.random.default_rng(1)
    maps = rng.normal(size=(2, 3, 40, 52)).astype(np.float32)
    part = grid_partition("uniform:3", (40, 52), batch=2)
    got = cell_means(torch.from_numpy(maps), part).numpy()  # (2, 9, 3)
    cells = uniform_cells((40, 52), 3)
    want = np.stack(
        [[maps[b, :, r0:r1, c0:c1].mean((1, 2)) for r0, c0, r1, c1 in cells] for b in range(2)]
    )
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_background_is_the_median_outside_the_box() -> None:
    frames = torch.full((2, 20, 30), 0.4)
    frames[:, 5:15, 10:20] = 0.9  # the robot, inside its box
    frames[0, 0, :3] = 1.0  # a few bright outliers outside do not move the median
    boxes = torch.tensor([[5, 10, 15, 20], [0, 0, 20, 30]])
    bg = background_level(frames, boxes)
    assert float(bg[0]) == pytest.approx(0.4)
    # a box over the whole frame: the whole frame's median (the robot is 100 of 600 pixels)
    assert float(bg[1]) == pytest.approx(0.4)
    maps = signed_maps(frames, boxes)
    assert float(maps[0, 0, 10, 15]) == pytest.approx(0.9 / 0.4 - 1.0)
    assert float(maps[0, 0, 19, 0]) == pytest.approx(0.0, abs=1e-6)


def test_signed_measures_are_scale_free() -> None:
    """Dimensionless: a brighter lamp (all intensities times a factor) changes nothing."""
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.uniform(0.2, 0.5, (2, 48, 48))).float()
    boxes = torch.tensor([[10, 12, 36, 40], [8, 8, 40, 40]])
    part = grid_partition("adaptive", (48, 48), boxes)
    a = cell_means(signed_maps(x, boxes), part)
    b = cell_means(signed_maps(1.8 * x, boxes), part)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_real_frames_give_finite_signed_features() -> None:
    frames = np.stack([to_uint8(preprocess_frame(read_frame(p)).image) for p in real_frame_paths()])
    feats = extract_features(frames, "adaptive", measures="signed")
    assert feats.shape == (6, 52, 8)
    assert bool(torch.isfinite(feats).all())
    # the robot is seen: its contrast is not zero everywhere
    assert float(feats[:, FINE, NUM_METRICS].abs().mean()) > 1e-3


def test_branch_normalises_signed_columns_without_log() -> None:
    branch = PhysicsBranch("uniform:1", measures="signed")
    raw = torch.tensor([[[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -0.5, 0.25]]]).repeat(4, 1, 1)
    raw[:, 0, 6] = torch.tensor([-0.5, -0.1, 0.1, 0.5])
    branch.fit_normalisation(raw)
    out = branch.normalise(raw)
    assert out.shape == (4, 8)
    # the paper's six: log1p; the signed two: as they are (negative values kept)
    torch.testing.assert_close(branch.feature_mean[:6], torch.log1p(raw[0, 0, :6]))
    assert float(branch.feature_mean[6]) == pytest.approx(0.0, abs=1e-7)
    np.testing.assert_allclose(out[:, 6].numpy(), raw[:, 0, 6].numpy() / 0.360555, rtol=1e-4)
    with pytest.raises(InputError, match=r"expected \(N, 1, 8\)"):
        branch.fit_normalisation(raw[..., :6])


def test_features_command_writes_the_signed_columns(tmp_path: Path) -> None:
    out = tmp_path / "signed.csv"
    folder = str(real_frame_paths()[0].parent)
    argv = ["features", folder, "--measures", "signed", "--image-size", "112", "--out", str(out)]
    assert main(argv) == 0
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["file", *feature_names("adaptive", "signed")] and len(rows) == 7
    values = np.array([[float(v) for v in r[1:]] for r in rows[1:]]).reshape(6, 52, 8)
    assert np.isfinite(values).all() and np.abs(values[:, FINE, NUM_METRICS]).mean() > 1e-3
