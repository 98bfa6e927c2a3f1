"""The z-stack reference: known answers on simulated stacks, refusals, fallback, the file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tifffile
from scipy.signal import savgol_filter

from microdepth._errors import FieldError, MicrodepthError
from microdepth.reference import ReferenceError, ReferenceMeta, StackError, ZStackReference
from microdepth.simulate import Pose, create_robot, render_scan

STEP = 0.2
Z = np.round(np.arange(-3.0, 3.0 + 1e-9, STEP), 6)


@pytest.fixture(scope="module")
def stack(sim_robot: Any) -> np.ndarray:
    """(31, 96, 96) uint8: the small dumbbell from -3 to 3 um in 0.2 um steps, one pose."""
    return sim_robot.frames(Z, seed=1)


@pytest.fixture(scope="module")
def ref(stack: np.ndarray) -> ZStackReference:
    return ZStackReference.from_arrays(stack, Z)


def test_frame_between_entries_comes_back_within_a_fraction_of_the_step(
    ref: ZStackReference, sim_robot: Any
) -> None:
    truth = np.array([-2.1, -0.5, 0.9, 2.3])  # each halfway between two entries
    frames = sim_robot.frames(truth, seed=7)
    got = [ref.refine(f, z + 0.4) for f, z in zip(frames, truth, strict=True)]
    assert all(r.refined for r in got), [r.detail for r in got]
    err = np.array([r.depth_um for r in got]) - truth
    assert np.max(np.abs(err)) < 0.15 * STEP, err


def test_no_start_searches_the_whole_stack(ref: ZStackReference, sim_robot: Any) -> None:
    frame = sim_robot.frames([1.7], seed=8)[0]
    r = ref.refine(frame)
    assert r.refined and abs(r.depth_um - 1.7) < 0.15 * STEP


@pytest.mark.parametrize(("angle", "offset"), [(37.0, (0.4, -0.3)), (200.0, (-0.5, 0.3))])
def test_turned_and_shifted_frames_register(
    ref: ZStackReference, sim_robot: Any, angle: float, offset: tuple[float, float]
) -> None:
    truth = np.array([-1.1, 0.3, 1.7])
    frames = sim_robot.frames(truth, seed=9, pose=Pose(rotation_deg=angle, offset_um=offset))
    got = [ref.refine(f, z - 0.5) for f, z in zip(frames, truth, strict=True)]
    assert all(r.refined for r in got), [r.detail for r in got]
    assert np.max(np.abs([r.depth_um for r in got] - truth)) < 0.2 * STEP
    for r in got:  # the dumbbell looks the same turned by half a turn
        assert abs(np.remainder(r.pose.angle_deg - angle + 90.0, 180.0) - 90.0) < 1.0


def test_gain_and_offset_do_not_move_the_depth(ref: ZStackReference, sim_robot: Any) -> None:
    frame = sim_robot.frames([0.5], seed=10)[0].astype(np.float32) / 255.0
    a = ref.refine(frame, 0.4)
    b = ref.refine(0.7 * frame + 0.1, 0.4)
    assert a.refined and b.refined
    assert abs(a.depth_um - b.depth_um) < 0.01 * STEP


def test_sigma_matches_the_spread_over_noise_draws(ref: ZStackReference, sim_robot: Any) -> None:
    frames = sim_robot.frames([-1.3] * 24, seed=12)
    got = [ref.refine(f, -1.3) for f in frames]
    depth = np.array([r.depth_um for r in got])
    sigma = float(np.median([r.sigma_noise_um for r in got]))
    ratio = sigma / float(np.std(depth, ddof=1))
    assert 0.5 < ratio < 2.0, ratio
    # the reported sigma holds the noise's part and never less
    assert all(r.sigma_um >= r.sigma_noise_um for r in got)


def test_another_robot_keeps_the_start(ref: ZStackReference) -> None:
    frame = render_scan(create_robot("cross4", scale=0.4), [0.5], seed=3, size=96).images[0]
    r = ref.refine(frame, 0.5, 0.3)
    assert not r.refined
    assert (r.depth_um, r.sigma_um) == (0.5, 0.3)
    assert r.chi2 > ref.max_chi2 and "poor match" in r.detail


def test_start_outside_the_stack_keeps_it(ref: ZStackReference, stack: np.ndarray) -> None:
    r = ref.refine(stack[10], 9.0, 0.2)
    assert not r.refined and r.depth_um == 9.0


def _refused(frames: np.ndarray, z: np.ndarray, match: str) -> None:
    with pytest.raises(StackError, match=match) as info:
        ZStackReference.from_arrays(frames, z, source="s.tif")
    text = str(info.value)
    assert text.startswith("s.tif: ") and "\n" not in text


def test_bad_depths_are_refused(stack: np.ndarray) -> None:
    _refused(np.delete(stack, 12, axis=0), np.delete(Z, 12), "missing depth")
    z = Z.copy()
    z[5] = z[4]
    _refused(stack, z, "repeat the depth")
    z = Z.copy()
    z[5], z[6] = z[6], z[5]
    _refused(stack, z, "not monotonic")
    _refused(stack[:5], Z[:5], "at least 7")
    z = Z.copy()
    z[3] = np.nan
    _refused(stack, z, "missing")


def test_a_stack_on_one_side_of_focus_is_refused(stack: np.ndarray) -> None:
    _refused(stack[18:], Z[18:], "does not pass through focus")


def test_a_drifting_robot_is_refused(sim_robot: Any) -> None:
    moving = render_scan(sim_robot.robot, Z, seed=1, size=96, drift_um_per_frame=(0.0, 0.02)).images
    _refused(moving, Z, "moves within the stack")


def test_a_decreasing_stack_gives_the_same_reference(stack: np.ndarray) -> None:
    up = ZStackReference.from_arrays(stack, Z)
    down = ZStackReference.from_arrays(stack[::-1], Z[::-1])
    np.testing.assert_array_equal(up.model.entries, down.model.entries)
    assert up.z_range_um == pytest.approx(down.z_range_um)
    assert up.z_range_um == pytest.approx((-3.0, 3.0))


def test_file_round_trip(ref: ZStackReference, sim_robot: Any, tmp_path: Path) -> None:
    path = ref.save(tmp_path / "ref.safetensors")
    back = ZStackReference.load(path)
    assert back.meta == ref.meta
    np.testing.assert_array_equal(back.model.entries, ref.model.entries)
    np.testing.assert_array_equal(back.model.slopes, ref.model.slopes)
    frame = sim_robot.frames([0.7], seed=13)[0]
    assert back.refine(frame, 0.5) == ref.refine(frame, 0.5)


def test_bad_files_name_the_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a file")
    with pytest.raises(ReferenceError, match=r"junk\.safetensors: not a reference file"):
        ZStackReference.load(junk)
    with pytest.raises(ReferenceError, match="no such reference file"):
        ZStackReference.load(tmp_path / "none.safetensors")


def test_metadata_is_validated(ref: ZStackReference) -> None:
    record = ref.meta.to_json()
    assert ReferenceMeta.from_json(json.loads(json.dumps(record))) == ref.meta
    with pytest.raises(FieldError, match="z_step_um"):
        ReferenceMeta.from_json({**record, "z_step_um": -0.1})
    with pytest.raises(FieldError, match="format"):
        ReferenceMeta.from_json({**record, "format": "other"})
    with pytest.raises(FieldError, match="noise_acf"):
        ReferenceMeta.from_json({**record, "noise_acf": [1.0]})


def test_tiff_stack_and_cli(stack: np.ndarray, tmp_path: Path, run_cli: Any) -> None:
    tif = tmp_path / "stack.tif"
    tifffile.imwrite(tif, stack)
    out = tmp_path / "ref.safetensors"
    argv = ["reference", str(tif), "--z-step", "0.2", "--z0", "-3", "--out", str(out)]
    code = run_cli("_reference", argv)
    assert code == 0
    from_file = ZStackReference.load(out)
    direct = ZStackReference.from_arrays(stack, Z).model.entries
    np.testing.assert_allclose(from_file.model.entries, direct, atol=1e-6)
    assert from_file.z_range_um == pytest.approx((-3.0, 3.0))
    # a stack whose z cannot be read is one line, no traceback
    assert run_cli("_reference", ["reference", str(tif), "--out", str(out)]) == 2


def test_estimator_adds_refined_columns(ref: ZStackReference, sim_robot: Any) -> None:
    import torch

    from microdepth.models import create_model
    from microdepth.predict import DepthEstimator

    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=64)
    meta = {"preprocess": {"enabled": False, "image_size": 64}}
    plain = DepthEstimator(model, meta, device="cpu")
    wide = ZStackReference(ref.model, search_um=20.0)
    with_ref = DepthEstimator(model, meta, device="cpu", reference=wide)
    frames = list(sim_robot.frames([-1.5, 0.9], seed=14))
    a, b = plain.predict_batch(frames), with_ref.predict_batch(frames)
    np.testing.assert_array_equal(a.depth_um, b.depth_um)
    assert a.status == b.status
    assert all(p.refined is None for p in a)
    for p, z in zip(b, (-1.5, 0.9), strict=True):
        assert p.refined and abs(p.refined_depth_um - z) < 0.2 * STEP
        assert p.refined_sigma_um > 0 and p.match_chi2 > 0


def test_errors_are_microdepth_errors() -> None:
    assert issubclass(StackError, MicrodepthError) and issubclass(ReferenceError, MicrodepthError)


def test_predict_files_writes_the_refined_columns(
    ref: ZStackReference, sim_robot: Any, tmp_path: Path
) -> None:
    import cv2
    import torch

    from microdepth.models import create_model
    from microdepth.predict import CSV_COLUMNS, DepthEstimator, predict_files

    torch.manual_seed(0)
    model = create_model("physics-cnn", image_size=64)
    meta = {"preprocess": {"enabled": False, "image_size": 64}}
    est = DepthEstimator(
        model, meta, device="cpu", reference=ZStackReference(ref.model, search_um=20.0)
    )
    for k, frame in enumerate(sim_robot.frames([-0.7, 1.3], seed=15)):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), frame)
    table = predict_files(est, [tmp_path])
    assert table.columns[: len(CSV_COLUMNS)] == CSV_COLUMNS
    assert table.columns[len(CSV_COLUMNS) :] == (
        "refined_depth_um", "refined_sigma_um", "match_chi2", "match_r2", "refined"
    )  # fmt: skip
    assert [r["refined"] for r in table.rows] == [1, 1]
    got = [float(r["refined_depth_um"]) for r in table.rows]
    np.testing.assert_allclose(got, [-0.7, 1.3], atol=0.2 * STEP)


def test_the_model_on_the_mask_is_the_hermite_image_and_its_gradients(
    ref: ZStackReference,
) -> None:
    """The precomputed rows give, between two entries, the cubic Hermite image of the entries
    and slopes and its pixel gradients, as computed on the whole image (float32 rounding)."""
    s, m = ref._sampler, ref.meta
    u, k = 0.37, 12
    z = m.z0_um + (k + u) * m.z_step_um
    h = m.z_step_um
    e, d = ref.model.entries.astype(np.float64), ref.model.slopes.astype(np.float64)
    image = (2 * u**3 - 3 * u**2 + 1) * e[k] + (3 * u**2 - 2 * u**3) * e[k + 1]
    image += (u**3 - 2 * u**2 + u) * h * d[k] + (u**3 - u**2) * h * d[k + 1]
    value, _ = s.at(z)
    scale = float(np.abs(image).max())
    np.testing.assert_allclose(value, image[s.mask], atol=1e-5 * scale)
    np.testing.assert_allclose(s.at(m.z0_um + k * h)[0], e[k][s.mask], atol=1e-5 * scale)
    gy, gx = np.gradient(image)
    cols = s.columns(z, 2.0)
    np.testing.assert_allclose(cols[:, 2], 2.0 * gy[s.mask], atol=1e-5 * scale)
    np.testing.assert_allclose(cols[:, 3], 2.0 * gx[s.mask], atol=1e-5 * scale)


def test_a_coarse_stack_keeps_its_entries_unsmoothed(sim_robot: Any) -> None:
    """At 0.3 um steps the shortest cubic window would span 1.2 um for a 0.5 um span: the
    entries stay as recorded, and frames near focus still come back within 0.2 step."""
    z = np.round(np.arange(-3.0, 3.0 + 1e-9, 0.3), 6)
    stack = sim_robot.frames(z, seed=1)
    coarse = ZStackReference.from_arrays(stack, z)
    smoothed = ZStackReference.from_arrays(stack, z, smooth_um=0.9)  # asks for window 5
    assert (coarse.meta.smoothing_order, coarse.meta.smoothed_gain) == (4, 1.0)
    assert smoothed.meta.smoothing_order == 3
    # the same patches, once as recorded and once through the cubic window of 5
    cubic = savgol_filter(coarse.model.entries.astype(np.float64), 5, 3, axis=0, mode="interp")
    np.testing.assert_allclose(smoothed.model.entries, cubic, atol=1e-5)
    assert np.abs(coarse.model.entries - smoothed.model.entries).max() > 1e-3
    truth = np.array([0.15, 0.45, 0.75])
    frames = sim_robot.frames(truth, seed=7)
    got = [coarse.refine(f, t + 0.3) for f, t in zip(frames, truth, strict=True)]
    assert all(r.refined for r in got), [r.detail for r in got]
    assert np.max(np.abs([r.depth_um for r in got] - truth)) < 0.2 * 0.3


def test_evaluate_reports_the_refined_rmse_beside_the_network(
    ref: ZStackReference, sim_robot: Any, tmp_path: Path, run_cli: Any
) -> None:
    """`evaluate --reference`: the refined depths' RMSE per band beside the network's."""
    import cv2
    import torch

    from microdepth import _checkpoint as ckpt
    from microdepth.calibration import Uncertainty
    from microdepth.data import Preprocessing
    from microdepth.evaluate import evaluate
    from microdepth.models import create_model

    torch.manual_seed(0)
    model = create_model("cnn", image_size=64)  # untrained: its depths are far off
    meta = ckpt.CheckpointMeta(
        model=ckpt.ModelSpec.of(model),
        preprocessing=Preprocessing(enabled=False, image_size=64),
        uncertainty=Uncertainty("residual", 1.0, 0.8, 12, "val"),
    )
    checkpoint = ckpt.write_checkpoint(tmp_path / "m.safetensors", ckpt.model_tensors(model), meta)
    depths = [-2.55, -1.7, -0.93, -0.31, 0.45, 1.12, 1.88, 2.63]
    rows = ["path,depth_um"]
    for k, (frame, z) in enumerate(zip(sim_robot.frames(depths, seed=21), depths, strict=True)):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), frame)
        rows.append(f"f{k}.png,{z}")
    manifest = tmp_path / "frames.csv"
    manifest.write_text("\n".join(rows) + "\n")
    wide = ZStackReference(ref.model, search_um=20.0)  # search the whole stack
    res = evaluate(checkpoint, manifest, bound=False, reference=wide,
                   out_dir=tmp_path / "eval", n_bands=4)  # fmt: skip
    r = res.refined
    assert r is not None and r.refined.all()
    np.testing.assert_allclose(r.depth_um, depths, atol=0.2 * STEP)
    assert r.metrics["rmse"] < 0.1 * res.metrics["rmse"]
    assert [b["n"] for b in r.bands] == [b["n"] for b in res.bands] == [2, 2, 2, 2]
    record = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    assert record["refined"]["n_refined"] == 8
    wide.save(tmp_path / "ref.safetensors")
    argv = ["evaluate", "--checkpoint", str(checkpoint), "--data", str(manifest), "--no-bound",
            "--no-plots", "--out", str(tmp_path / "eval2"), "--reference",
            str(tmp_path / "ref.safetensors")]  # fmt: skip
    assert run_cli("_evaluate", argv) == 0
    assert json.loads((tmp_path / "eval2" / "evaluation.json").read_text())["refined"] is not None
