"""The public names the README and docs show, imported the way they show them."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

import microdepth
from microdepth.samples import real_frame_paths

# (module, name) pairs spelled as in README.md and docs/*.md.
DOCUMENTED = [
    ("microdepth", "DepthEstimator"),
    ("microdepth", "extract_features"),
    ("microdepth", "adaptive_grid"),
    ("microdepth", "create_model"),
    ("microdepth", "list_models"),
    ("microdepth.io", "read_frame"),
    ("microdepth.io", "read_dataset"),
    ("microdepth.physics", "PhysicsBranch"),
    ("microdepth.physics.preprocess", "preprocess_frame"),
    ("microdepth.physics.focus", "focus_features"),
    ("microdepth.physics.grids", "adaptive_grid"),
    ("microdepth.live", "watch"),
    ("microdepth.live", "lock"),
    ("microdepth.live", "FocusLock"),
    ("microdepth.live.sources", "MMCoreSource"),
    ("microdepth.simulate", "render_scan"),
    ("microdepth.simulate", "depth_crlb"),
    ("microdepth.evaluate", "against_bound"),
    ("microdepth.finetune", "calibrate"),
    ("microdepth.finetune", "read_stacks"),
    ("microdepth.pretrained", "pretrained_path"),
    ("microdepth.train", "pretrain"),
    ("microdepth.train", "publish"),
    ("microdepth.predict", "DepthEstimator"),
    ("microdepth.report", "evaluation_figures"),
]


@pytest.mark.parametrize(("module", "name"), DOCUMENTED)
def test_documented_name_imports(module: str, name: str) -> None:
    assert callable(getattr(importlib.import_module(module), name))


@pytest.mark.parametrize("package", ["microdepth", "microdepth.physics", "microdepth.live"])
def test_every_exported_name_resolves(package: str) -> None:
    mod = importlib.import_module(package)
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert missing == []


def test_top_level_names_are_the_packages_own() -> None:
    from microdepth.physics import extract_features
    from microdepth.physics.grids import adaptive_grid
    from microdepth.predict import DepthEstimator

    assert microdepth.extract_features is extract_features
    assert microdepth.adaptive_grid is adaptive_grid
    assert microdepth.DepthEstimator is DepthEstimator


def test_features_of_a_shipped_frame_through_the_documented_import() -> None:
    from microdepth.io import read_frame
    from microdepth.physics.preprocess import to_uint8

    frame = to_uint8(read_frame(real_frame_paths()[0]))
    features = microdepth.extract_features(frame[None]).numpy()
    assert features.shape == (1, 52, 6)
    # The robot's fine cells carry texture; a measure of zero everywhere would mean no robot.
    assert np.isfinite(features).all() and (features[0, :36, 2] > 0).all()
