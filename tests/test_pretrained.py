"""The pretrained start: domain randomisation, fine-tuning, the shipped generalist, calibrate."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import tifffile
import torch
from safetensors import safe_open

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth.calibration import unfitted_uncertainty
from microdepth.data import Preprocessing
from microdepth.finetune import (
    MIN_STACK_FRAMES,
    Stack,
    StackRefused,
    check_stack,
    held_out_split,
    read_stacks,
)
from microdepth.io import read_dataset
from microdepth.models import create_model
from microdepth.pretrained import pretrained_path
from microdepth.simulate import RANGES, Microscope, Optics, Robot, Sample, Sphere, simulate_dataset
from microdepth.simulate._dataset import draw_scan
from microdepth.simulate._random import MAX_SPAN_UM, random_robot
from microdepth.simulate._sample import occupancy_slices
from microdepth.train import TrainConfig
from microdepth.train._recipe import RECIPES, fold_standardisation, unfold_standardisation
from microdepth.train._regime import make_regime


# --------------------------------------------------------------------------- simulator
def test_procedural_robots_are_new_shapes_that_fit_a_frame():
    spans, counts = [], set()
    for seed in range(40):
        robot = random_robot(np.random.default_rng(seed), scale=1.15)
        again = random_robot(np.random.default_rng(seed), scale=1.15)
        assert robot == again  # the same draw, the same robot
        spans.append(robot.span_um())
        counts.add(len(robot.primitives))
    assert max(spans) <= MAX_SPAN_UM + 1e-9
    assert len(counts) >= 4  # trees of two to six nodes, with and without balls
    occ = occupancy_slices(robot, draw_scan(np.random.default_rng(0), "spring", "fast").sample.pose,
                           grid=384, pixel_um=0.048)  # fmt: skip
    assert occ.occupancy.max() > 0.99  # solid resist inside


def test_lab_ranges_draw_what_they_always_drew():
    # the lab ranges draw scale first, then the resist index: the old order, no JPEG
    spec = draw_scan(np.random.default_rng(5), "spring", "fast")
    rng = np.random.default_rng(5)
    assert spec.scale == rng.uniform(*RANGES["scale"])
    assert spec.sample.robot.n_particle == rng.uniform(*RANGES["n_particle"])
    assert spec.jpeg_quality is None and spec.optics.astig_waves == 0.0


def test_wide_ranges_give_jpeg_astigmatism_and_procedural_robots(tmp_path):
    simulate_dataset(tmp_path, robot="random", ranges="wide", n=24, frames_per_scan=2,
                     size=96, progress=False, seed=3)  # fmt: skip
    meta = json.loads((tmp_path / "simulation.json").read_text())
    scans = meta["scans"]
    jpeg = [s["jpeg_quality"] for s in scans]
    assert 0 < sum(q is not None for q in jpeg) < len(scans)
    assert all(70 <= q <= 98 for q in jpeg if q is not None)
    assert all(0.0 <= s["optics"]["astig_waves"] <= 0.1 for s in scans)
    assert {s["robot"]["name"] for s in scans} & {"random"}
    assert meta["range_set"] == "wide"
    assert len(read_dataset(tmp_path)) == 24


def _elongation(intensity: np.ndarray) -> float:
    """Second moment of |I - 1| along the rows over that along the columns."""
    w = np.abs(intensity - 1.0)
    r = np.arange(w.shape[0]) - w.shape[0] // 2
    return float((w.sum(1) * r**2).sum() / (w.sum(0) * r**2).sum())


def test_astigmatism_stretches_the_blur_along_axes_that_swap_across_focus():
    ball = Robot("ball", (Sphere((0.0, 0.0, 0.0), 1.0),), n_particle=1.333 * 1.14)

    def ratios(**aberration: float) -> np.ndarray:
        scope = Microscope(Optics(pixel_um=0.1, condenser_na=0.15, **aberration), size=64)
        return np.array([_elongation(i) for i in scope.intensity(Sample(ball), [-2.0, 2.0])])

    plain = ratios()
    rows = ratios(astig_waves=0.3) / plain
    cols = ratios(astig_waves=0.3, astig_angle_deg=90.0) / plain
    assert rows[0] > 1.05 and rows[1] < 0.95  # stretched one way before focus, the other after
    assert cols[0] < 0.95 and cols[1] > 1.05  # turned by 90 degrees: the axes swap


# --------------------------------------------------------------------------- fine-tuning
def test_unfold_undoes_fold():
    torch.manual_seed(0)
    model = create_model("resnet-small", image_size=32, head="gaussian").eval()
    x = torch.rand(3, 1, 32, 32)
    with torch.no_grad():
        before = model(x, return_log_var=True)
        fold_standardisation(model, 1.5, 2.5)
        unfold_standardisation(model, 1.5, 2.5)
        after = model(x, return_log_var=True)
    for a, b in zip(before, after, strict=True):
        assert torch.allclose(a, b, atol=1e-5)


def test_finetune_freezes_the_backbone_for_its_share_of_the_budget():
    recipe = RECIPES["accurate"].finetuned()
    assert recipe.lr == pytest.approx(0.25 * RECIPES["accurate"].lr) and recipe.frozen == 0.1
    model = create_model("resnet-small", image_size=32)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    regime = make_regime(recipe, model, opt, np.array([-1.0, 1.0]), epochs=10,
                         time_limit_min=None, steps_per_epoch=10, augment=None)  # fmt: skip
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == {"head.weight", "head.bias"}
    conv = next(p for n, p in model.named_parameters() if not n.startswith("head."))
    start = conv.detach().clone()
    for step in range(12):
        regime.before_step()
        opt.zero_grad()
        model(torch.rand(2, 1, 32, 32)).pow(2).mean().backward()
        opt.step()
        if step == 9:  # 10 % of 100 steps: still frozen
            assert torch.equal(conv.detach(), start)
    assert all(p.requires_grad for p in model.parameters())
    assert not torch.equal(conv.detach(), start)


def test_a_checkpoint_start_fine_tunes_with_its_own_model(tmp_path):
    model = create_model("resnet-small", image_size=48)
    meta = ckpt.CheckpointMeta(
        model=ckpt.ModelSpec.of(model),
        preprocessing=Preprocessing(image_size=48),
        uncertainty=unfitted_uncertainty(own_sigma=False, best_val_mse=None),
    )
    path = ckpt.write_checkpoint(tmp_path / "start.safetensors", ckpt.model_tensors(model), meta)
    cfg = TrainConfig(weights=str(path), device="cpu").resolved()
    assert (cfg.model, cfg.image_size) == ("resnet-small", 48)
    assert cfg.lr == pytest.approx(RECIPES["accurate"].lr * 0.25)
    assert TrainConfig(device="cpu").resolved().lr == RECIPES["accurate"].lr


# --------------------------------------------------------------------------- the shipped start
def test_the_shipped_generalist_loads_and_names_no_machine_path():
    path = pretrained_path()
    assert path.stat().st_size < 8 * 2**20
    with safe_open(str(path), framework="pt") as fh:
        assert not any(k.startswith("optimizer.") for k in fh.keys())
    meta = ckpt.read_checkpoint(path)[1]
    texts = [meta.data or "", *(str(v) for v in (meta.config or {}).values())]
    assert not [t for t in texts if os.sep in t]
    assert TrainConfig(weights="pretrained", device="cpu").resolved().model == meta.model.name


def test_the_generalist_reads_depth_on_a_simulated_robot_with_no_fine_tuning(tmp_path):
    from microdepth.predict import DepthEstimator

    simulate_dataset(tmp_path, robot="cross4", n=24, z_range=(-4.0, 4.0), seed=11, progress=False)
    index = read_dataset(tmp_path)
    est = DepthEstimator.from_checkpoint(pretrained_path(), device="cpu")
    pred = np.array([est.predict(index.load(i)).depth_um for i in range(len(index))])
    true = np.asarray(index.depth_um)
    ok = np.isfinite(pred)
    assert ok.sum() >= 20
    r2 = 1.0 - np.sum((pred - true)[ok] ** 2) / np.sum((true[ok] - true[ok].mean()) ** 2)
    assert r2 > 0.8


# --------------------------------------------------------------------------- calibrate
def _stack(tmp_path, depths, *, name="stack.tif", blank=False) -> str:
    """A TIFF z-stack of the spring at ``depths`` (um), or of empty background."""
    frames = []
    for k, z in enumerate(depths):
        if blank:
            frames.append(np.full((128, 128), 80, np.uint8))
        else:
            from microdepth.simulate import render

            frames.append(render("spring", float(z), seed=k, size=128))
    path = tmp_path / name
    tifffile.imwrite(path, np.stack(frames), photometric="minisblack")
    return str(path)


def test_held_out_split():
    assert held_out_split(1) == ("random", (0.8, 0.0, 0.2))
    assert held_out_split(4) == ("blocked", (0.75, 0.0, 0.25))
    assert held_out_split(3, 2) == ("blocked", pytest.approx((1 / 3, 0.0, 2 / 3)))
    with pytest.raises(ConfigError, match="--held-out"):
        held_out_split(3, 3)


@pytest.mark.parametrize(
    ("depths", "blank", "message"),
    [
        (np.linspace(-3, 3, MIN_STACK_FRAMES - 1), False, "too few frames"),
        (np.r_[np.linspace(-3, 0, 8), np.linspace(-0.5, 2, 6)], False, "not monotonic"),
        (np.zeros(MIN_STACK_FRAMES), False, "one depth only"),
        (np.linspace(-3, 3, MIN_STACK_FRAMES), True, "no robot in view"),
    ],
)
def test_a_stack_calibration_cannot_use_is_refused_with_the_reason(
    tmp_path, depths, blank, message
):
    path = _stack(tmp_path, [3.0] * len(depths), blank=blank)
    index = dataclasses.replace(  # the depths a stage could report
        read_dataset(path, z_step_um=0.25), depth_um=np.asarray(depths, np.float64)
    )
    with pytest.raises(StackRefused, match=message) as exc:
        check_stack(Stack(path, index, np.arange(len(index))))
    assert str(exc.value).startswith(path) and "\n" not in str(exc.value)


def test_a_tiff_stack_with_a_step_reads_as_one_stack(tmp_path):
    path = _stack(tmp_path, np.linspace(-3, 3, MIN_STACK_FRAMES))
    (stack,) = read_stacks([path], z_step_um=0.6)
    assert np.allclose(stack.depth_um, 0.6 * np.arange(MIN_STACK_FRAMES))


def test_calibrate_command_holds_out_whole_stacks_and_writes_a_usable_run(tmp_path, capsys):
    from microdepth.cli import main
    from microdepth.predict import DepthEstimator

    stacks = tmp_path / "stacks"
    simulate_dataset(stacks, robot="spring", n=36, z_range=(-3.0, 2.5), z_step=0.5,
                     frames_per_scan=12, size=96, progress=False, seed=2)  # fmt: skip
    out = tmp_path / "run"
    args = ["calibrate", str(stacks), "--start", "none", "--epochs", "1", "--no-bound",
            "--no-progress", "--out", str(out), "--threads", "1"]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "3 stack(s); held out: " in printed and "(scan " in printed
    assert "held-out MSE" in printed and "checkpoint: " in printed
    assert (out / "eval" / "pred_vs_true.png").is_file() and "plot: " in printed
    record = json.loads((out / "run.json").read_text())
    assert record["config"]["split"] == "blocked"
    est = DepthEstimator.from_checkpoint(out, device="cpu")
    assert np.isfinite(est.predict(read_dataset(stacks).load(0)).depth_um)


def test_calibrate_refuses_a_bad_stack_in_one_line(tmp_path, capsys):
    from microdepth.cli import main

    path = _stack(tmp_path, [3.0] * 4)
    assert main(["calibrate", path, "--z-step", "0.25", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("microdepth calibrate: error: ") and "too few frames: 4" in err[-1]
    assert not (tmp_path / "r" / "run.json").exists()


def test_pretrain_renders_trains_and_publishes_a_start_without_machine_paths(tmp_path):
    from microdepth.train import PretrainSettings, pretrain

    settings = PretrainSettings(n=40, minutes=0.05)
    path = pretrain(tmp_path / "data", tmp_path / "run", tmp_path / "out", settings=settings,
                    threads=1, progress=False)  # fmt: skip
    assert path == tmp_path / "out" / "generalist.safetensors"
    meta = json.loads((tmp_path / "data" / "simulation.json").read_text())
    assert (meta["robot"], meta["range_set"], meta["n"]) == ("random", "wide", 40)
    tensors, published = ckpt.read_checkpoint(path)
    assert published.data == "data" and published.resume is None
    assert all(k.startswith("model.") for k in tensors)
    assert TrainConfig(weights=str(path), device="cpu").resolved().model == "resnet-small"
