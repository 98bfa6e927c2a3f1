"""Training recipes, the time budget, the physics cache and the target standardisation."""

from __future__ import annotations

import itertools
import math
import shutil
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import threads_for
from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError
from microdepth.augment import (
    AugmentConfig,
    augment_batch,
    correlated_noise,
    dihedral,
    estimate_camera_noise,
)
from microdepth.cli import build_parser
from microdepth.cli._train import config_from_args
from microdepth.data import Preprocessing, frame_dataset
from microdepth.inference import predict_distribution
from microdepth.io import read_dataset
from microdepth.models import create_model
from microdepth.physics import PhysicsBranch, locate_robots
from microdepth.schedule import warmup_cosine
from microdepth.train import TrainConfig, train
from microdepth.train._recipe import RECIPES, fold_standardisation, make_optimizer
from microdepth.train._regime import Regime, physics_cache, standardised_cache


class FakeClock:
    """Seconds that advance by ``tick`` at every reading."""

    def __init__(self, tick: float) -> None:
        self.tick, self.now = tick, 0.0

    def __call__(self) -> float:
        self.now += self.tick
        return self.now


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    # Small networks run fastest on one thread, and a shared machine's cores stay free
    # (MICRODEPTH_TEST_THREADS, where set, instead).
    threads = torch.get_num_threads()
    torch.set_num_threads(threads_for(1))
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def accurate(tiny_config: Callable[..., TrainConfig]) -> Callable[..., TrainConfig]:
    """A tiny config of the accurate recipe: physics-resnet-small at 32 px, no budget set."""

    def make(data: Path, out: Path, **kw: object) -> TrainConfig:
        values: dict[str, object] = {"recipe": "accurate", "model": "physics-resnet-small"}
        return tiny_config(data, out, **{"epochs": None, **values, **kw})

    return make


def test_the_recipe_table() -> None:
    acc, paper = RECIPES["accurate"], RECIPES["paper"]
    assert (acc.optimizer, acc.lr, acc.weight_decay, acc.warmup, acc.ema_decay) == (
        "adamw",
        2e-3,
        0.05,
        0.05,
        0.998,
    )
    assert acc.standardise and acc.warmup_cosine and not acc.decay_norms_and_biases
    assert acc.augment is not None
    aug = acc.augment.config(0.01, 0.5)
    assert (aug.flips, aug.rot90, aug.shift_px, aug.gain, aug.offset, aug.gamma) == (
        True, True, 4, (0.9, 1.1), 0.03, (0.9, 1.1)
    )  # fmt: skip
    assert (acc.cpu_model, acc.cpu_image_size, acc.cpu_time_limit_min) == (
        "resnet-small",
        96,
        10.0,
    )
    assert (paper.optimizer, paper.lr, paper.weight_decay, paper.epochs) == ("adam", 1e-3, 0, 20)
    assert paper.augment is None and paper.ema_decay is None and not paper.standardise
    assert (paper.cpu_model, paper.cpu_image_size) == ("physics-resnet50", 224)
    # the default is accurate; on a CPU a 10 min budget, on CUDA 20 epochs
    cpu = TrainConfig().resolved(cuda=False)
    assert (cpu.recipe, cpu.model, cpu.image_size, cpu.lr, cpu.weight_decay) == (
        "accurate",
        "resnet-small",
        96,
        2e-3,
        0.05,
    )
    assert (cpu.epochs, cpu.time_limit_min) == (None, 10.0)
    gpu = TrainConfig().resolved(cuda=True)
    assert (gpu.model, gpu.image_size, gpu.epochs, gpu.time_limit_min) == (
        "resnet50",
        224,
        20,
        None,
    )
    # explicit settings override the recipe's
    mine = TrainConfig(lr=5e-4, epochs=3, model="cnn").resolved(cuda=False)
    assert (mine.lr, mine.epochs, mine.time_limit_min, mine.model) == (5e-4, 3, None, "cnn")
    assert TrainConfig(recipe="paper").resolved(cuda=False).epochs == 20
    with pytest.raises(ConfigError, match="recipe must be one of"):
        TrainConfig(recipe="fast").validate()


def test_adamw_leaves_norms_and_biases_undecayed() -> None:
    model = create_model("resnet-small", image_size=32)
    opt = make_optimizer(model, RECIPES["accurate"], lr=2e-3, weight_decay=0.05)
    decayed, plain = opt.param_groups
    assert isinstance(opt, torch.optim.AdamW)
    assert decayed["weight_decay"] == 0.05 and plain["weight_decay"] == 0.0
    assert all(p.ndim > 1 for p in decayed["params"]) and all(p.ndim == 1 for p in plain["params"])
    n_bias_norm = sum(1 for name, p in model.named_parameters() if p.ndim == 1)
    assert len(plain["params"]) == n_bias_norm
    assert isinstance(
        make_optimizer(model, RECIPES["paper"], lr=1e-3, weight_decay=0.0), torch.optim.Adam
    )


def test_resnet_small_is_one_basic_block_per_stage() -> None:
    model = create_model("resnet-small", image_size=96)
    widths = (32, 64, 128, 256)
    expected = 3 * 32 * 49 + 2 * 32  # stem convolution and its norm
    cin = 32
    for w in widths:
        expected += 9 * cin * w + 9 * w * w + 4 * w  # two 3x3 convolutions and two norms
        if w != cin:
            expected += cin * w + 2 * w  # the 1x1 projection and its norm
        cin = w
    expected += 256 + 1  # the head
    assert sum(p.numel() for p in model.parameters()) == expected
    assert 1.1e6 < expected < 1.3e6
    fused = create_model("physics-resnet-small", image_size=96)
    assert fused.num_features == 256 + 312
    assert fused(torch.rand(2, 1, 96, 96)).shape == (2,)


#: The history of the run of `test_paper_recipe_repeats_the_earlier_training` as the
#: trainer wrote it before recipes existed (one thread, a Xeon): (train, val) MSE per
#: epoch, and the test MSE.
EARLIER_HISTORY = ((20.55706418355306, 24.117721685019387), (19.160692935519748, 22.97644923295903))
EARLIER_TEST_MSE = 23.071690026663745


@pytest.mark.numerics
def test_paper_recipe_repeats_the_earlier_training(tmp_path: Path) -> None:
    """The paper recipe trains as the trainer did before recipes existed.

    Another CPU or thread count sums in another order, and the data are simulated
    through FFTs whose rounding can move a pixel by one gray level; those float32
    differences grow with every step. Measured against the stored Xeon history, an AMD
    EPYC (1 and 2 threads) differs by 1.2e-6 in the first epoch's training MSE, 5e-5
    in its validation MSE and 1e-3 after the second epoch; a learning rate 10 % off
    moves them by 6e-4, 4e-3 and 5e-3 to 9e-3. The tolerances below are those
    differences times about 10 (first epoch: 80 and 20); in one process the same run
    is repeated bit for bit.
    """
    cfg = TrainConfig(
        out=str(tmp_path / "run"), recipe="paper", model="physics-cnn", image_size=48,
        epochs=2, batch_size=16, simulate_n=64, fractions=(0.7, 0.15, 0.15),
        device="cpu", progress=False,
    )  # fmt: skip
    result = train(cfg)
    got = [(h["train_mse"], h["val_mse"]) for h in result.history]
    (train1, val1), (train2, val2) = EARLIER_HISTORY
    assert got[0][0] == pytest.approx(train1, rel=1e-4)
    assert got[0][1] == pytest.approx(val1, rel=1e-3)
    assert got[1] == pytest.approx((train2, val2), rel=1e-2)
    assert result.test_metrics["mse"] == pytest.approx(EARLIER_TEST_MSE, rel=1e-2)
    # the same run on the same frames in this process: the same numbers, to the bit
    shutil.copytree(tmp_path / "run" / "simulated", tmp_path / "again" / "simulated")
    again = train(replace(cfg, out=str(tmp_path / "again")))
    assert [(h["train_mse"], h["val_mse"]) for h in again.history] == got
    assert again.test_metrics["mse"] == result.test_metrics["mse"]
    wa, _ = ckpt.read_checkpoint(result.checkpoint)
    wb, _ = ckpt.read_checkpoint(again.checkpoint)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_time_budget_ends_the_schedule_at_zero_and_keeps_the_best(
    blur_data: Path, tmp_path: Path, accurate: Callable[..., TrainConfig]
) -> None:
    clock = FakeClock(0.01)
    cfg = accurate(blur_data, tmp_path / "run", time_limit_min=0.01)  # 0.6 s of the fake clock
    result = train(cfg, clock=clock)
    hist = result.history
    # two clock readings per step (the schedule's and the budget's), one per epoch: about
    # 28 steps, 6 per epoch of 43 training frames
    assert 4 <= len(hist) <= 6
    factors = [h["lr_factor"] for h in hist]
    # the last step ran within 4 % of the budget's end (or past it, at 0)
    assert 0 <= factors[-1] <= warmup_cosine(1 - 0.04) < 5e-3
    assert all(a >= b for a, b in itertools.pairwise(factors[1:]))
    # the saved model is the best epoch's: its validation MSE, measured anew, is the best one
    vals = [h["val_mse"] for h in hist]
    assert result.best_epoch == int(np.argmin(vals)) + 1
    model, meta = ckpt.load_model(result.checkpoint)
    assert meta.epoch == result.best_epoch
    index = read_dataset(blur_data)
    assert meta.split is not None
    val = frame_dataset(index, [int(i) for i in meta.split.val], meta)
    pred, _, true = predict_distribution(model, val, batch_size=8, device=torch.device("cpu"))
    assert float(np.mean((pred - true) ** 2)) == pytest.approx(min(vals), rel=1e-5)
    # run again, a finished time-limited run has no time left: nothing more is trained
    again = train(cfg, clock=FakeClock(0.01))
    assert len(again.history) == len(hist) and again.resumed_from_epoch == len(hist)


def test_an_interrupted_timed_run_resumes_with_the_time_left(
    blur_data: Path,
    tmp_path: Path,
    accurate: Callable[..., TrainConfig],
    interrupt_at_step: Callable[..., AbstractContextManager[None]],
    capsys: pytest.CaptureFixture[str],
) -> None:
    cfg = accurate(blur_data, tmp_path / "run", time_limit_min=0.01)  # 0.6 s of the fake clock
    # step 15 is in epoch 3 (6 steps per epoch): epochs 1 and 2 are kept
    with interrupt_at_step(torch.optim.AdamW, 15), pytest.raises(KeyboardInterrupt):
        train(cfg, clock=FakeClock(0.01))
    assert "Run the same command again to resume with the" in capsys.readouterr().err
    _, meta = ckpt.read_checkpoint(tmp_path / "run" / "last.safetensors")
    assert meta.epoch == 2 and meta.resume is not None
    used = meta.resume.elapsed_s
    assert 0 < used < 0.6
    factor_before = meta.resume.history[-1]["lr_factor"]
    result = train(cfg, clock=FakeClock(0.01))
    assert result.resumed_from_epoch == 2
    assert "resuming" in capsys.readouterr().err
    factors = [h["lr_factor"] for h in result.history]
    # the schedule goes on where it was (down from the kept epochs' rate, not a new
    # warm-up) and ends at the budget's end, as an uninterrupted run's does
    assert factors[:2] == [h["lr_factor"] for h in meta.resume.history]
    assert all(a >= b for a, b in itertools.pairwise(factors[1:]))
    assert factors[2] < factor_before
    assert 0 <= factors[-1] <= warmup_cosine(1 - 0.04) < 5e-3
    # the resumed part ran on the time that was left: the epochs of the whole run fit
    # the same budget as an uninterrupted run's (4 to 6 of them)
    assert 4 <= len(result.history) <= 6


def test_cpu_default_budget_is_said(
    blur_data: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    accurate: Callable[..., TrainConfig],
) -> None:
    cfg = accurate(blur_data, tmp_path / "run")
    assert cfg.epochs is None and cfg.time_limit_min is None
    result = train(cfg, clock=FakeClock(100.0))  # 600 s spent after three steps
    err = capsys.readouterr().err
    assert "training for at most 10 min (CPU default; --epochs or --time-limit to change)" in err
    assert len(result.history) == 1


def _cached_physics(
    data: Path,
) -> tuple[torch.Tensor, PhysicsBranch, torch.Tensor, torch.Tensor]:
    """12 frames of ``data`` at 32 px, a branch, and their cached raw features and boxes."""
    ds = frame_dataset(read_dataset(data), list(range(12)), Preprocessing(False, 256, 32))
    images = torch.stack([ds[k][0] for k in range(len(ds))])
    branch = PhysicsBranch("adaptive")
    raw, boxes = physics_cache(branch, ds, variants=8, batch_size=5, device=torch.device("cpu"),
                               progress=False)  # fmt: skip
    return images, branch, raw, boxes


def test_cached_physics_features_follow_the_flips_and_turns(blur_data: Path) -> None:
    images, branch, raw, boxes = _cached_physics(blur_data)
    assert boxes.shape == (12, 8, 4)
    branch.fit_normalisation(raw[:, 0])
    cache = standardised_cache(branch, raw)
    assert cache.shape == (12, 8, 312)
    only_geometry = AugmentConfig(shift_px=0, gain=(1, 1), offset=0, gamma=(1, 1), noise_p=0)
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        out, variant = augment_batch(images, g, only_geometry, return_variant=True)
        assert len(set(variant.tolist())) > 2
        for k in range(len(images)):
            assert torch.equal(out[k], dihedral(images[k : k + 1], int(variant[k]))[0])
        assert torch.allclose(cache[torch.arange(12), variant], branch(out), atol=1e-5)
    # the fusion model fed the cached features computes what it computes on its own
    model = create_model("physics-resnet-small", image_size=32).eval()
    model.physics.fit_normalisation(raw[:, 0])
    with torch.no_grad():
        assert torch.allclose(model(images, physics=cache[:, 0]), model(images), atol=1e-5)


def test_physics_features_are_measured_on_the_augmented_batch(blur_data: Path) -> None:
    # With physics_augmented the batch's features are those the branch measures on the
    # image the CNN sees (gain, gamma, shift, noise and all), pooled on the cached box of
    # the frame's symmetry moved by its shift; the recorded frame's cache is not used.
    images, branch, raw, boxes = _cached_physics(blur_data)
    branch.fit_normalisation(raw[:, 0])
    aug = AugmentConfig(shift_px=3, gain=(0.8, 1.2), offset=0.05, noise_std=(0.02, 0.02),
                        noise_p=1.0)  # fmt: skip
    regime = Regime(RECIPES["accurate"], augment=aug, cache=standardised_cache(branch, raw))
    regime.physics, regime.boxes = branch, boxes
    index_t = torch.arange(12)
    regime.start_epoch(0, 7)
    out, feats = regime.batch(images, index_t)
    assert feats is not None
    g = torch.Generator().manual_seed(7 * 100_003)
    again, variant, shifts = augment_batch(images, g, aug, return_geometry=True)
    assert torch.equal(out, again) and int(shifts.abs().max()) > 0
    moved = (boxes[index_t, variant] + shifts.repeat(1, 2)).clamp(0, 32)
    assert torch.allclose(feats, branch(out, moved), atol=1e-5)
    # the gain and noise reach the features: they are not the recorded frame's
    recorded = regime.cache[index_t, variant]  # type: ignore[index]
    assert float((feats - recorded).abs().mean()) > 0.05
    # a shift moves a box found on the frame with the frame: the box found on the shifted
    # frame of a geometry-only draw is the cached one moved (the background is flat)
    geometry = AugmentConfig(shift_px=2, gain=(1, 1), offset=0, gamma=(1, 1), noise_p=0)
    g = torch.Generator().manual_seed(1)
    shifted, variant, shifts = augment_batch(images, g, geometry, return_geometry=True)
    found, _ = locate_robots(shifted[:, 0])
    expected = (boxes[index_t, variant] + shifts.repeat(1, 2)).clamp(0, 32)
    assert int((found - expected).abs().max()) <= 2


def test_standardised_head_folds_back_to_micrometres() -> None:
    torch.manual_seed(0)
    model = create_model("resnet-small", image_size=32, head="gaussian").eval()
    x = torch.rand(4, 1, 32, 32)
    with torch.no_grad():
        mean_s, log_var_s = model(x, return_log_var=True)
        fold_standardisation(model, mean=5.0, std=2.5)
        mean_um, log_var_um = model(x, return_log_var=True)
    assert torch.allclose(mean_um, 2.5 * mean_s + 5.0, atol=1e-5)
    assert torch.allclose(log_var_um, log_var_s + 2 * math.log(2.5), atol=1e-5)


def test_camera_noise_estimate_recovers_a_known_noise() -> None:
    g = torch.Generator().manual_seed(1)
    for corr in (0.0, 0.5, 0.8):
        noise = 0.5 + 0.01 * correlated_noise((4, 1, 96, 96), corr, g)[:, 0].numpy()
        std, est = estimate_camera_noise(list(noise))
        assert std == pytest.approx(0.01, rel=0.05)
        assert est == pytest.approx(corr, abs=0.03)


def test_recipe_and_time_limit_on_the_command_line() -> None:
    args = build_parser().parse_args(["train", "--recipe", "paper", "--time-limit", "2.5"])
    cfg = config_from_args(args)
    assert (cfg.recipe, cfg.time_limit_min, cfg.lr) == ("paper", 2.5, None)
    assert config_from_args(build_parser().parse_args(["train"])).recipe == "accurate"


def test_an_interrupted_accurate_run_resumes_to_the_same_weights(
    blur_data: Path,
    tmp_path: Path,
    interrupt_at_step: Callable[..., AbstractContextManager[None]],
    accurate: Callable[..., TrainConfig],
) -> None:
    # schedule position, EMA weights and augmentation draws are restored after epoch 1
    straight = train(accurate(blur_data, tmp_path / "a", epochs=3))
    # step 9 is in epoch 2 (6 steps per epoch)
    with interrupt_at_step(torch.optim.AdamW, 9), pytest.raises(KeyboardInterrupt):
        train(accurate(blur_data, tmp_path / "b", epochs=3))
    resumed = train(accurate(blur_data, tmp_path / "b", epochs=3))
    assert resumed.resumed_from_epoch == 1
    wa, _ = ckpt.read_checkpoint(tmp_path / "a" / "last.safetensors")
    wb, _ = ckpt.read_checkpoint(tmp_path / "b" / "last.safetensors")
    ema = sorted(k for k in wa if k.startswith("ema."))
    assert ema and ema == sorted(k for k in wb if k.startswith("ema."))
    for key in ema + [k for k in wa if k.startswith("model.")]:
        torch.testing.assert_close(wa[key], wb[key], rtol=1e-5, atol=1e-6)
    assert resumed.best_val_mse == pytest.approx(straight.best_val_mse, rel=1e-4)
