"""Tests for microdepth.train: learning, checkpoints, resume, DDP, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.data import Preprocessing
from microdepth.evaluate import evaluate
from microdepth.models import create_model
from microdepth.train import TrainConfig, load_config, train


def _weights(path: Path) -> dict[str, torch.Tensor]:
    tensors, _ = ckpt.read_checkpoint(path)
    return {k: v for k, v in tensors.items() if k.startswith("model.")}


def test_physics_resnet18_beats_the_mean(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    cfg = tiny_config(blur_data, tmp_path / "run", model="physics-resnet18", image_size=48)
    cfg.epochs = 6
    cfg.batch_size = 16
    torch.set_num_threads(2)
    result = train(cfg)
    test = result.test_metrics
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    true = np.asarray(
        [float(ln.split()[2]) for ln in (blur_data / "labels.txt").read_text().splitlines()]
    )
    test_idx = np.asarray(run["split"]["test"])
    train_idx = np.asarray(run["split"]["train"])
    mean_mse = float(np.mean((true[test_idx] - true[train_idx].mean()) ** 2))
    assert test["n"] == len(test_idx) > 10
    assert test["mse"] < 0.2 * mean_mse, (test, mean_mse)
    assert test["r2"] > 0.8
    # The physics statistics come from the training split and travel with the model.
    model, meta = ckpt.load_model(result.checkpoint)
    assert meta.preprocessing == Preprocessing(enabled=False, roi_size=256, image_size=48)
    assert meta.model == ckpt.ModelSpec("physics-resnet18", {"image_size": 48, "grid": "adaptive"})
    assert float(model.physics.feature_std.min()) > 0
    assert float(model.physics.feature_mean.abs().sum()) > 0
    assert run["finished"] and run["config"]["model"] == "physics-resnet18"
    assert {"torch", "torchvision", "microdepth"} <= set(run["versions"])


@pytest.mark.numerics
def test_resume_equals_an_uninterrupted_run(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    straight = train(tiny_config(blur_data, tmp_path / "a", epochs=3))
    train(tiny_config(blur_data, tmp_path / "b", epochs=2))
    resumed = train(tiny_config(blur_data, tmp_path / "b", epochs=3))
    assert resumed.resumed_from_epoch == 2
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    wa, wb = (
        _weights(tmp_path / "a" / "last.safetensors"),
        _weights(tmp_path / "b" / "last.safetensors"),
    )
    assert wa.keys() == wb.keys()
    for key in wa:
        torch.testing.assert_close(wa[key], wb[key], rtol=1e-5, atol=1e-6)
    assert resumed.best_val_mse == pytest.approx(straight.best_val_mse, rel=1e-4)


def test_interrupted_run_keeps_finished_epochs(
    blur_data: Path,
    tmp_path: Path,
    interrupt_at_step: Callable[..., AbstractContextManager[None]],
    tiny_config: Callable[..., TrainConfig],
) -> None:
    # step 9 is in epoch 2 (6 steps per epoch)
    with interrupt_at_step(torch.optim.Adam, 9), pytest.raises(KeyboardInterrupt):
        train(tiny_config(blur_data, tmp_path / "run", epochs=3))
    _, meta = ckpt.read_checkpoint(tmp_path / "run" / "last.safetensors")
    assert meta.epoch == 1 and meta.resume is not None
    assert not list((tmp_path / "run").glob(".*tmp"))
    result = train(tiny_config(blur_data, tmp_path / "run", epochs=3))
    assert result.resumed_from_epoch == 1 and len(result.history) == 3


def test_resume_with_other_settings_is_refused(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    train(tiny_config(blur_data, tmp_path / "run", epochs=1))
    with pytest.raises(ConfigError, match=r"other settings.*image_size"):
        train(tiny_config(blur_data, tmp_path / "run", epochs=2, image_size=64))


def test_fewer_frames_than_one_batch(
    tmp_path: Path,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> None:
    make_blur_dataset(tmp_path / "data", n=10, size=32)
    with pytest.raises(InputError, match="fewer than one batch of 8"):
        train(tiny_config(tmp_path / "data", tmp_path / "run"))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"epochs": 0}, "epochs"),
        ({"lr": -1.0}, "lr"),
        ({"model": "resnet51"}, "unknown model"),
        ({"fractions": (0.5, 0.2, 0.2)}, "fractions"),
        ({"split": "time"}, "split"),
    ],
)
def test_bad_config(
    tmp_path: Path, change: dict[str, object], match: str, tiny_config: Callable[..., TrainConfig]
) -> None:
    cfg = tiny_config(tmp_path, tmp_path / "run", **change)
    with pytest.raises(ConfigError, match=match):
        train(cfg)


def test_yaml_config_and_cli_override(tmp_path: Path) -> None:
    from microdepth.cli._train import add_parser, config_from_args

    path = tmp_path / "cfg.yaml"
    path.write_text("model: resnet18\nepochs: 3\nbatch-size: 4\nlr: 0.01\n")
    assert load_config(path)["batch_size"] == 4
    import argparse

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["train", "-c", str(path), "--epochs", "5", "--no-preprocess"])
    cfg = config_from_args(args)
    assert (cfg.model, cfg.epochs, cfg.batch_size, cfg.lr, cfg.preprocess) == (
        "resnet18",
        5,
        4,
        0.01,
        False,
    )
    path.write_text("modle: resnet18\n")
    with pytest.raises(ConfigError, match=r"unknown option.*modle"):
        config_from_args(parser.parse_args(["train", "-c", str(path)]))


def test_train_cli(
    blur_data: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[[str, list[str]], int],
) -> None:
    argv = ["train", "--data", str(blur_data), "--model", "cnn", "--out", str(tmp_path / "r")]
    argv += ["--image-size", "32", "--epochs", "1", "--batch-size", "8", "--no-preprocess"]
    argv += ["--device", "cpu", "--no-progress", "--json"]
    assert run_cli("_train", argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["best_epoch"] == 1 and summary["test"]["n"] > 0
    bad = ["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r2")]
    assert run_cli("_train", [*bad, "--no-progress"]) == 2


_DDP_SCRIPT = """
import json, sys
import torch
from microdepth.train import TrainConfig, train
torch.set_num_threads(1)
cfg = TrainConfig.from_dict(json.loads(sys.argv[1]))
train(cfg)
"""


def test_ddp_two_processes_equal_one(
    tmp_path: Path,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> None:
    # 32 training frames: whole global batches, so no process pads its share.
    make_blur_dataset(tmp_path / "data", n=40, size=32, seed=3)
    script = tmp_path / "ddp_train.py"
    script.write_text(textwrap.dedent(_DDP_SCRIPT))
    common = tiny_config(tmp_path / "data", tmp_path / "x", fractions=(0.8, 0.1, 0.1)).to_dict()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for out, nproc in (("one", 1), ("two", 2)):
        cfg = {**common, "out": str(tmp_path / out)}
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        cmd += [f"--nproc-per-node={nproc}", str(script), json.dumps(cfg)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
    run = json.loads((tmp_path / "two" / "run.json").read_text())
    assert run["world_size"] == 2
    wa = _weights(tmp_path / "one" / "last.safetensors")
    wb = _weights(tmp_path / "two" / "last.safetensors")
    for key in wa:
        torch.testing.assert_close(wa[key], wb[key], rtol=1e-3, atol=1e-5)


def test_bad_input_on_the_command_line(
    blur_data: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[[str, list[str]], int],
) -> None:
    common = ["--data", str(blur_data), "--image-size", "32", "--no-preprocess", "--epochs", "1"]
    common += ["--no-progress"]
    # an unknown model: non-zero exit, the valid names listed
    argv = ["train", *common, "--model", "resnet51", "--out", str(tmp_path / "a")]
    assert run_cli("_train", argv) == 2
    assert "unknown model 'resnet51'" in capsys.readouterr().out
    # fewer training frames than one batch
    argv = ["train", *common, "--model", "cnn", "--batch-size", "100", "--out", str(tmp_path / "b")]
    assert run_cli("_train", argv) == 2
    assert "fewer than one batch of 100" in capsys.readouterr().out
    # weights of another architecture under a checkpoint's name
    path = tmp_path / "other" / "model.safetensors"
    meta = ckpt.CheckpointMeta.from_json({"model": {"name": "cnn", "kwargs": {"image_size": 32}}})
    ckpt.write_checkpoint(path, ckpt.model_tensors(create_model("resnet18", image_size=32)), meta)
    frame = str(sorted(blur_data.glob("*.png"))[0])
    assert run_cli("_predict", ["predict", "--checkpoint", str(path.parent), frame]) == 2
    assert "do not fit the architecture" in capsys.readouterr().out


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_mixed_precision_on_cuda(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    for head in ("point", "gaussian"):
        cfg = tiny_config(blur_data, tmp_path / head, model="physics-resnet18", image_size=48)
        cfg.device, cfg.amp, cfg.epochs, cfg.head = "cuda", True, 4, head
        result = train(cfg)
        assert result.test_metrics["r2"] > 0.5, result.test_metrics
        res = evaluate(tmp_path / head, device="cuda", cost=True, cost_batch_size=16)
        assert res.cost is not None and res.cost["device"].startswith("cuda")
        assert res.uncertainty["n_sigma"] == res.metrics["n"]


def test_tiff_stack_needs_and_takes_a_z_step(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[[str, list[str]], int],
    make_blur_dataset: Callable[..., np.ndarray],
) -> None:
    import tifffile

    folder = tmp_path / "frames"
    make_blur_dataset(folder, n=40, size=32, seed=3)
    names = sorted(p for p in folder.glob("*.png"))
    stack = np.stack([cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in names])
    tif = tmp_path / "stack.tif"
    tifffile.imwrite(tif, stack)  # no z metadata
    base = ["--model", "cnn", "--image-size", "32", "--epochs", "1", "--batch-size", "8"]
    base += ["--no-preprocess", "--device", "cpu", "--no-progress", "--json"]
    out = tmp_path / "run"
    assert run_cli("_train", ["train", "--data", str(tif), "--out", str(out), *base]) == 2
    assert "--z-step" in capsys.readouterr().out  # run_cli prints the error line there
    argv = ["train", "--data", str(tif), "--z-step", "0.25", "--out", str(out), *base]
    assert run_cli("_train", argv) == 0
    capsys.readouterr()
    _, meta = ckpt.read_checkpoint(out / "model.safetensors")
    assert meta.z_step_um == 0.25
    # depths 0, 0.25, ... 9.75 um: the run's own test split, re-read with its step
    assert run_cli("_evaluate", ["evaluate", "--checkpoint", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["n"] > 0
    assert run_cli("_evaluate", ["evaluate", "--checkpoint", str(out), "--data", str(tif)]) == 2
    assert "--z-step" in capsys.readouterr().out  # run_cli prints the error line there


# ---------------------------------------------------------------------------
# resume, data paths, failed runs, random state
# ---------------------------------------------------------------------------
def test_resume_with_another_lr_is_refused_on_the_command_line(
    blur_data: Path,
    tmp_path: Path,
    run_cli: Callable[[str, list[str]], int],
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "run"
    argv = ["train", "--data", str(blur_data), "--model", "cnn", "--out", str(out)]
    argv += ["--image-size", "32", "--epochs", "2", "--batch-size", "8", "--no-preprocess"]
    argv += ["--device", "cpu", "--no-progress", "--recipe", "paper"]
    assert run_cli("_train", argv) == 0
    files = {name: (out / name).read_bytes() for name in ("run.json", "last.safetensors")}
    capsys.readouterr()
    # the finished run was once "resumed" and its run.json rewritten with lr 0.01
    assert run_cli("_train", [*argv, "--lr", "0.01"]) == 2
    captured = capsys.readouterr()
    assert "other settings (lr: 0.001 -> 0.01)" in captured.out
    assert "resuming" not in captured.err
    assert {name: (out / name).read_bytes() for name in files} == files
    # --no-resume starts a new run, and says so
    assert run_cli("_train", [*argv, "--lr", "0.01", "--no-resume"]) == 0
    assert "starting a new run" in capsys.readouterr().err
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["lr"] == 0.01 and [h["epoch"] for h in run["history"]] == [1, 2]


def test_the_data_path_is_stored_absolute(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    make_blur_dataset: Callable[..., np.ndarray],
    tiny_config: Callable[..., TrainConfig],
) -> None:
    (tmp_path / "a").mkdir()
    make_blur_dataset(tmp_path / "a" / "sim", n=40, size=32, seed=7)
    monkeypatch.chdir(tmp_path / "a")
    train(tiny_config(Path("sim"), Path("run"), epochs=1))
    run = json.loads(Path("run/run.json").read_text())
    _, meta = ckpt.read_checkpoint(Path("run"))
    where = str(tmp_path / "a" / "sim")
    assert run["data"] == run["config"]["data"] == meta.data == where
    # evaluated from another folder: the run's own test split is found
    monkeypatch.chdir(tmp_path)
    assert evaluate(tmp_path / "a" / "run").metrics["n"] == run["n_test"]
    # a dataset that has moved: the message says it is the stored path, and what to do
    (tmp_path / "a" / "sim").rename(tmp_path / "moved")
    with pytest.raises(InputError, match=r"the run's stored dataset path .*sim.* --data"):
        evaluate(tmp_path / "a" / "run")


def test_a_run_that_cannot_start_leaves_no_folder(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    pickled = tmp_path / "whole_model.pth"
    torch.save(create_model("cnn", image_size=32), pickled)
    with pytest.raises(InputError) as info:
        train(tiny_config(blur_data, tmp_path / "a", weights=str(pickled)))
    # torch's seven lines of advice to unpickle it anyway used to come through
    assert "\n" not in str(info.value) and "pickled Python objects" in str(info.value)
    with pytest.raises(InputError, match="fewer than one batch"):
        train(tiny_config(blur_data, tmp_path / "b", batch_size=200))
    with pytest.raises(InputError):
        train(tiny_config(tmp_path / "missing", tmp_path / "c"))
    assert not any((tmp_path / name).exists() for name in ("a", "b", "c"))


@pytest.mark.numerics
def test_training_leaves_the_callers_random_state_alone(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    torch.manual_seed(123)
    before = torch.get_rng_state()
    first = train(tiny_config(blur_data, tmp_path / "a", epochs=1, seed=5))
    assert torch.equal(torch.get_rng_state(), before)
    torch.rand(1000)  # another global state: the same seed still gives the same run
    second = train(tiny_config(blur_data, tmp_path / "b", epochs=1, seed=5))
    assert first.best_val_mse == second.best_val_mse
    wa, wb = _weights(first.checkpoint), _weights(second.checkpoint)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_member_seed_is_the_init_seed_else_the_seed() -> None:
    assert TrainConfig(seed=5).member_seed == 5
    assert TrainConfig(seed=5, init_seed=9).member_seed == 9
    assert TrainConfig(seed=5, init_seed=0).member_seed == 0


def test_the_best_epoch_is_kept_in_memory_while_later_epochs_train_on(
    blur_data: Path,
    tmp_path: Path,
    tiny_config: Callable[..., TrainConfig],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Epoch 2 of 3 scores best: the finished model.safetensors holds exactly the weights a
    2-epoch run of the same seed ends with, and the finish never reads the file back."""
    import microdepth.train._run as run_module

    real_validate = run_module.validate
    scripted = iter([3.0, 1.0, 2.0])

    def scripted_validate(*args: object, **kwargs: object) -> dict[str, float]:
        scores = real_validate(*args, **kwargs)  # type: ignore[arg-type]
        return {**scores, "val_mse": next(scripted)}

    real_read = ckpt.read_checkpoint

    def no_best_read(path: object) -> object:
        assert Path(str(path)).name != ckpt.MODEL_FILE, "the best model was read back"
        return real_read(path)  # type: ignore[arg-type]

    monkeypatch.setattr(run_module, "validate", scripted_validate)
    monkeypatch.setattr(ckpt, "read_checkpoint", no_best_read)
    result = train(tiny_config(blur_data, tmp_path / "three", epochs=3))
    monkeypatch.undo()
    assert result.best_epoch == 2 and [h["val_mse"] for h in result.history] == [3.0, 1.0, 2.0]

    two = train(tiny_config(blur_data, tmp_path / "two", epochs=2))
    kept, meta = ckpt.read_checkpoint(result.checkpoint)
    after_two, _ = ckpt.read_checkpoint(two.run_dir / ckpt.LAST_FILE)
    last_of_three, _ = ckpt.read_checkpoint(result.run_dir / ckpt.LAST_FILE)
    names = sorted(kept)
    assert names and all(k.startswith("model.") for k in names)
    assert all(torch.equal(kept[k], after_two[k]) for k in names)
    assert not all(torch.equal(kept[k], last_of_three[k]) for k in names)
    assert meta.epoch == 2 and meta.metrics is not None and len(meta.metrics.history) == 2
    assert meta.uncertainty.n > 0  # fitted at the finish, on the validation frames
