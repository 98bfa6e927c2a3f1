"""The physics branch: the public interface, normalisation, and the file batch job."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import microdepth
from microdepth._errors import InputError
from microdepth.io import read_frame
from microdepth.physics import PhysicsBranch, extract_features, feature_names, features_for_files
from microdepth.physics.focus import METRICS
from microdepth.physics.preprocess import preprocess_frame, to_uint8
from microdepth.samples import real_frame_paths


@pytest.fixture(scope="module")
def real_224() -> np.ndarray:
    return np.stack([to_uint8(preprocess_frame(read_frame(p)).image) for p in real_frame_paths()])


def test_top_level_interface(real_224: np.ndarray) -> None:
    feats = microdepth.extract_features(real_224, grid="adaptive")
    assert feats.shape == (6, 52, 6) and feats.dtype == torch.float32
    whole = microdepth.extract_features(real_224, grid="uniform:1")
    assert whole.shape == (6, 1, 6)
    g = microdepth.adaptive_grid(real_224[0])
    assert g.cells.shape == (52, 4) and len(g.box) == 4 and g.found


@pytest.mark.numerics
def test_given_boxes_skip_localisation_and_agree(real_224: np.ndarray) -> None:
    boxes = np.array([microdepth.adaptive_grid(f).box for f in real_224])
    torch.testing.assert_close(extract_features(real_224, boxes=boxes), extract_features(real_224))


@pytest.mark.numerics
def test_robot_cells_carry_more_focus_signal_than_background(real_224: np.ndarray) -> None:
    # The point of the adaptive grid: its fine cells sit on the robot.
    feats = extract_features(real_224).numpy()
    ten = METRICS.index("tenengrad")
    assert (feats[:, :36, ten].mean(1) > 5 * feats[:, 36:, ten].mean(1)).all()


def test_feature_names_order() -> None:
    names = feature_names("uniform:2")
    assert names[:7] == [f"c00_{m}" for m in METRICS] + ["c01_entropy"]
    assert len(feature_names()) == 312


class TestBranch:
    def test_normalisation_fitted_on_training_features(self, real_224: np.ndarray) -> None:
        branch = PhysicsBranch("adaptive")
        x = torch.from_numpy(real_224).float()[:, None] / 255
        raw = branch.raw_features(x)
        branch.fit_normalisation(raw)
        z = branch(x)
        assert z.shape == (6, 312)
        informative = branch.feature_std != 1.0
        torch.testing.assert_close(
            z[:, informative].mean(0), torch.zeros(int(informative.sum())), atol=1e-4, rtol=0
        )
        torch.testing.assert_close(
            z[:, informative].std(0, unbiased=False),
            torch.ones(int(informative.sum())),
            atol=1e-3,
            rtol=0,
        )

    def test_buffers_travel_in_the_state_dict(self) -> None:
        a = PhysicsBranch("uniform:2")
        a.fit_normalisation(torch.rand(10, 4, 6) * 100)
        b = PhysicsBranch("uniform:2")
        b.load_state_dict(a.state_dict())
        torch.testing.assert_close(b.feature_mean, a.feature_mean)
        assert set(a.state_dict()) == {"feature_mean", "feature_std"}

    def test_no_gradient_flows_into_features(self) -> None:
        x = torch.rand(2, 1, 32, 32, requires_grad=True)
        out = PhysicsBranch("uniform:2")(x)
        assert not out.requires_grad

    def test_wrong_statistics_shape(self) -> None:
        with pytest.raises(InputError, match=r"expected \(N, 52, 6\)"):
            PhysicsBranch().fit_normalisation(torch.zeros(3, 4, 6))


class TestFiles:
    def test_batch_with_bad_files_keeps_good_rows_in_order(self, tmp_path: Path) -> None:
        good = real_frame_paths()
        (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
        cv2.imwrite(str(tmp_path / "flat.png"), np.full((64, 64), 90, np.uint8))
        paths = [
            good[0],
            tmp_path / "broken.png",
            good[1],
            tmp_path / "flat.png",
            tmp_path / "gone.png",
            good[2],
        ]
        table = features_for_files(paths, batch_size=2)
        assert table.files == [good[0], good[1], good[2]]
        assert [p.name for p, _ in table.failures] == ["broken.png", "flat.png", "gone.png"]
        problems = dict((p.name, why) for p, why in table.failures)
        assert "constant" in problems["flat.png"] and "no such file" in problems["gone.png"]
        frames = np.stack([preprocess_frame(read_frame(p)).image for p in good[:3]])
        expected = extract_features(torch.from_numpy(frames)).numpy()
        np.testing.assert_allclose(np.stack(table.features), expected, rtol=1e-5, atol=1e-5)

    def test_mixed_sizes_without_preprocessing(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(0)
        for name, shape in (("a.png", (40, 50)), ("b.png", (64, 64)), ("c.png", (40, 50))):
            cv2.imwrite(str(tmp_path / name), rng.integers(0, 255, shape, dtype=np.uint8))
        table = features_for_files(sorted(tmp_path.iterdir()), "uniform:2", preprocess=False)
        assert [p.name for p in table.files] == ["a.png", "b.png", "c.png"] and not table.failures
