"""The localisation settings record and the rough look it configures."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from microdepth._errors import ConfigError
from microdepth.physics.grids import localise
from microdepth.physics.preprocess import robot_window
from microdepth.physics.quality import assess_frame
from microdepth.physics.threshold import (
    LOCALISATION,
    LocalisationSettings,
    deviation_threshold,
    working_threshold,
)


def test_record_holds_the_documented_defaults() -> None:
    assert (
        LOCALISATION.blur_sigma,
        LOCALISATION.close_px,
        LOCALISATION.min_area_fraction,
        LOCALISATION.working_size,
    ) == (1.5, 7, 0.002, 128)
    with pytest.raises(AttributeError):
        LOCALISATION.close_px = 9  # type: ignore[misc]


@pytest.mark.parametrize(
    "func",
    [localise, assess_frame, robot_window, working_threshold, deviation_threshold],
)
def test_every_user_takes_its_defaults_from_the_record(func: object) -> None:
    params = inspect.signature(func).parameters  # type: ignore[arg-type]
    names = ("blur_sigma", "close_px", "min_area_fraction", "working_size")
    shared = [n for n in names if n in params]
    assert shared
    for name in shared:
        assert params[name].default == getattr(LOCALISATION, name), name


@pytest.mark.parametrize(
    ("shape", "factor", "closing", "blur"),
    [
        ((100, 90), 1, 7, 1.5),  # 100 / 128 rounds to 1: nothing scaled
        ((256, 256), 2, 5, 0.75),  # 7 / 2 = 3.5 rounds (to even) to 4, made odd: 5
        ((488, 678), 5, 1, 0.3),  # 678 / 128 = 5.3; 7 / 5 = 1.4 -> 1
        ((512, 300), 4, 3, 0.375),  # 7 / 4 = 1.75 -> 2, made odd: 3
    ],
)
def test_scaling_to_the_working_size(
    shape: tuple[int, int], factor: int, closing: int, blur: float
) -> None:
    f = LOCALISATION.factor(shape)
    assert f == factor
    assert LOCALISATION.closing_at(f) == closing
    assert LOCALISATION.blur_at(f) == blur


@pytest.mark.parametrize(
    ("field", "value"),
    [("blur_sigma", 0.0), ("close_px", -1), ("min_area_fraction", 1.0), ("working_size", 0)],
)
def test_bad_settings_are_named(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=field):
        LocalisationSettings(**{field: value})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=field):
        localise(np.full((64, 64), 0.5, np.float32), **{field: value})  # type: ignore[arg-type]


def two_discs(gap: int) -> np.ndarray:
    """(128, 128) float32: two dark discs of radius 10 px, ``gap`` px apart, in faint noise."""
    rng = np.random.default_rng(0)
    frame = 0.5 + 0.004 * rng.standard_normal((128, 128))
    rr, cc = np.mgrid[:128, :128]
    for centre in (64 - gap / 2 - 10, 64 + gap / 2 + 10):
        frame[(rr - 64) ** 2 + (cc - centre) ** 2 <= 100] = 0.3
    return frame.astype(np.float32)


@pytest.mark.parametrize(("close_px", "regions"), [(5, 2), (9, 1)])
def test_the_same_scene_at_twice_the_size_is_seen_the_same(close_px: int, regions: int) -> None:
    # At 256 px the look works at half size, with the blur and the closing
    # halved: twice the settings on twice the frame give the boxes of the
    # 128 px frame, doubled. A closing of 5 px leaves the discs' 6 px gap
    # open, one of 9 px closes it.
    small = two_discs(6)
    big = np.kron(small, np.ones((2, 2), np.float32))
    a = localise(small, close_px=close_px, blur_sigma=0.75)
    b = localise(big, close_px=2 * close_px, blur_sigma=1.5)
    assert a.found and b.found and a.contour_box is not None
    assert b.contour_box == tuple(2 * v for v in a.contour_box)
    width = a.contour_box[3] - a.contour_box[1]
    assert (width > 40) == (regions == 1)  # one disc is 21 px wide, both 48
    qa = assess_frame(small, close_px=close_px, blur_sigma=0.75)
    qb = assess_frame(big, close_px=2 * close_px)
    assert len(qa.regions) == len(qb.regions) == regions
    assert [r.box for r in qb.regions] == [tuple(2 * v for v in r.box) for r in qa.regions]
