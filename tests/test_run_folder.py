"""Tests of a run folder: its typed record, its lock, the reuse rule, and what training refuses.

Numbers in comments refer to the defects each test guards against (see the
module's functions): A the typed record, 1 the dataset fingerprint, 2 the
lock, 3 flat labels, 10 starting from a checkpoint, 11 YAML types and
option names, 15 the time-limit ceiling, and the options a model ignores.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from microdepth import _checkpoint as ckpt
from microdepth._errors import ConfigError, InputError
from microdepth.evaluate import evaluate
from microdepth.experiments.plan import run_state
from microdepth.train import (
    RUN_FILE,
    TrainConfig,
    TrainRecord,
    TrainRecordError,
    load_config,
    reusable,
    train,
)
from microdepth.train._record import locked_run_folder
from microdepth.train._stages import make_model

OLD_RECORD = Path(__file__).parent / "data" / "run_v0.json"


@pytest.fixture(autouse=True)
def one_thread() -> object:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ---------------------------------------------------------------------------
# A: the typed record
# ---------------------------------------------------------------------------
def test_a_record_written_before_the_typed_record_loads_and_round_trips() -> None:
    # run.json as the trainer wrote it before TrainRecord (a 1-epoch cnn run of 40 frames)
    raw = json.loads(OLD_RECORD.read_text())
    record = TrainRecord.from_json(raw)
    assert record.finished and record.config["model"] == "cnn"
    assert (record.n_train, record.n_val, record.n_test, record.n_frames) == (24, 8, 8, 40)
    assert record.split is not None and record.split.test.tolist() == raw["split"]["test"]
    assert record.metrics.best_epoch == 1
    assert record.metrics.best_val_mse == raw["best_val_mse"]
    assert record.uncertainty is not None and record.uncertainty.residual_um == pytest.approx(
        raw["uncertainty"]["residual_um"], rel=0, abs=0
    )
    assert record.train_seconds == raw["history"][0]["seconds"]
    assert record.data_fingerprint is None  # not kept then
    # every key it had is written back with the same value
    again = record.to_json()
    assert {k: again[k] for k in raw} == raw
    assert TrainRecord.from_json(again).to_json() == again


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"n_train": "ten"}, r"field 'n_train' must be an integer >= 0, got 'ten'"),
        ({"finished": "yes"}, r"field 'finished' must be true or false"),
        ({"best_epoch": -1}, r"field 'best_epoch' must be an integer >= 0"),
        ({"uncertainty": {"kind": "residual", "scale": 0}}, r"field 'uncertainty.scale'"),
        ({"split": {"train": [0], "val": [], "test": [], "n": 9}}, r"field 'split'"),
    ],
)
def test_a_bad_field_is_named_with_the_file(
    tmp_path: Path, change: dict[str, object], match: str
) -> None:
    raw = {**json.loads(OLD_RECORD.read_text()), **change}
    (tmp_path / RUN_FILE).write_text(json.dumps(raw))
    with pytest.raises(TrainRecordError, match=rf"^{tmp_path / RUN_FILE}: {match}"):
        TrainRecord.read(tmp_path)


def test_a_studies_and_training_share_the_reuse_rule(
    tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    # A record from before --recipe and --gaussian-loss existed: those runs trained the
    # paper's way with the plain NLL. Training resumed such runs; the studies called them
    # stale. Both now use one rule.
    wanted = tiny_config(tmp_path / "data", tmp_path / "run", head="gaussian", gaussian_loss="nll")
    saved = {k: v for k, v in wanted.resolved().to_dict().items()}
    del saved["recipe"], saved["gaussian_loss"]
    folder = tmp_path / "run"
    folder.mkdir()
    TrainRecord(config=saved, finished=True).write(folder)
    (folder / "predictions.csv").write_text("index,file,scan,true_um,predicted_um\n")
    assert reusable(folder, wanted) is not None
    assert run_state(folder, wanted) == "done"
    other = tiny_config(tmp_path / "data", tmp_path / "run", head="gaussian")  # detached
    with pytest.raises(ConfigError, match=r"gaussian_loss: 'nll' -> 'detached'"):
        reusable(folder, other)
    assert run_state(folder, other) == "stale"


# ---------------------------------------------------------------------------
# 1: a regenerated dataset
# ---------------------------------------------------------------------------
def test_1_evaluate_refuses_a_regenerated_dataset(
    tmp_path: Path,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> None:
    data = tmp_path / "data"
    make_blur_dataset(data, n=40, size=32, seed=0)
    train(tiny_config(data, tmp_path / "run", epochs=1))
    record = TrainRecord.read(tmp_path / "run")
    assert record is not None and record.data_fingerprint is not None
    _, meta = ckpt.read_checkpoint(tmp_path / "run" / ckpt.MODEL_FILE)
    assert meta.data_fingerprint == record.data_fingerprint
    evaluate(tmp_path / "run", out_dir=tmp_path / "e1", device="cpu", bound=False)
    # the same number of frames, other depths: the split's indices mean other frames now
    shutil.rmtree(data)
    make_blur_dataset(data, n=40, size=32, seed=1)
    with pytest.raises(InputError, match=r"is not the dataset the run was trained on"):
        evaluate(tmp_path / "run", out_dir=tmp_path / "e2", device="cpu", bound=False)
    # and a resume on it is refused too
    with pytest.raises(ConfigError, match=r"the dataset changed since the run"):
        train(tiny_config(data, tmp_path / "run", epochs=2))


# ---------------------------------------------------------------------------
# 2: two processes on one run folder
# ---------------------------------------------------------------------------
def test_2_a_second_training_process_is_refused(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    out = tmp_path / "run"
    with locked_run_folder(out):  # held as another process's train would hold it
        assert (out / ".lock").read_text().strip() == str(os.getpid())
        with pytest.raises(
            ConfigError, match=rf"{out}: another training process \(pid {os.getpid()}\)"
        ):
            train(tiny_config(blur_data, out, epochs=1))
        assert not (out / RUN_FILE).exists()
    result = train(tiny_config(blur_data, out, epochs=1))  # released: it runs
    assert result.best_epoch == 1


def test_2_a_run_that_cannot_start_leaves_no_folder_despite_the_lock(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        with locked_run_folder(tmp_path / "new"):
            raise ConfigError("set-up failed")
    assert not (tmp_path / "new").exists()


# ---------------------------------------------------------------------------
# 3: labels without spread
# ---------------------------------------------------------------------------
def test_3_labels_without_spread_are_refused(
    tmp_path: Path,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> None:
    data = tmp_path / "data"
    make_blur_dataset(data, n=24, size=32)
    labels = data / "labels.txt"
    labels.write_text(
        "".join(f"{ln.split()[0]} 0 1.0\n" for ln in labels.read_text().split("\n") if ln)
    )
    with pytest.raises(
        InputError, match=rf"{labels}: the 14 training labels have no spread \(all 1 um"
    ):
        train(tiny_config(data, tmp_path / "run"))
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------
# 10: starting from a microdepth checkpoint
# ---------------------------------------------------------------------------
def test_10_weights_from_a_checkpoint_of_the_same_architecture(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    train(tiny_config(blur_data, tmp_path / "a", epochs=1))
    start = tmp_path / "a" / ckpt.MODEL_FILE
    model = make_model(tiny_config(blur_data, tmp_path / "b", weights=str(start)).resolved())
    tensors, _ = ckpt.read_checkpoint(start)
    for name, value in model.state_dict().items():
        torch.testing.assert_close(value, tensors[f"model.{name}"], rtol=0, atol=0)
    assert "microdepth checkpoint" in model.weights_source
    # another architecture: one line that says which
    with pytest.raises(ConfigError, match=r"holds a cnn model, not resnet-small; use --model cnn"):
        make_model(tiny_config(blur_data, tmp_path / "c", model="resnet-small",
                               weights=str(start)).resolved())  # fmt: skip
    with pytest.raises(ConfigError, match=r"do not fit this run's model"):
        make_model(tiny_config(blur_data, tmp_path / "c", image_size=48,
                               weights=str(start)).resolved())  # fmt: skip


# ---------------------------------------------------------------------------
# 11: YAML files
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('epochs: "abc"\n', r"cfg.yaml: epochs: must be an integer or null, got 'abc'"),
        ("epochs: 1.7\n", r"cfg.yaml: epochs: must be an integer or null, got 1.7"),
        ("lr: fast\n", r"cfg.yaml: lr: must be a number or null, got 'fast'"),
        ("preprocess: 3\n", r"cfg.yaml: preprocess: must be true or false"),
        ("fractions: [0.5, 0.5]\n", r"cfg.yaml: fractions: must be three numbers"),
        ("time-limits: 3\n", r"cfg.yaml: unknown option 'time-limits'"),
    ],
)
def test_11_yaml_values_of_the_wrong_type(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(path)


def test_11_yaml_takes_the_long_option_names(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("time-limit: 2\nn-simulated: 40\nz-step: 0.5\nrobot: ring\nno-resume: true\n")
    values = load_config(path)
    assert values == {
        "time_limit_min": 2.0, "simulate_n": 40, "z_step_um": 0.5, "simulate_robot": "ring",
        "resume": False,
    }  # fmt: skip
    cfg = TrainConfig.from_dict(values)
    assert isinstance(cfg.time_limit_min, float) and cfg.resume is False


# ---------------------------------------------------------------------------
# 15: absurd time budgets; options a model ignores
# ---------------------------------------------------------------------------
def test_15_a_time_limit_beyond_seven_days_is_refused(
    blur_data: Path, tmp_path: Path, tiny_config: Callable[..., TrainConfig]
) -> None:
    with pytest.raises(ConfigError, match=r"time_limit_min must be .* up to 10080 \(7 days"):
        train(tiny_config(blur_data, tmp_path / "run", epochs=None, time_limit_min=1e9))
    cfg = tiny_config(blur_data, tmp_path / "run", epochs=None, time_limit_min=10080)
    cfg.validate()
    assert not (tmp_path / "run").exists()


def test_options_the_model_ignores_are_said() -> None:
    cfg = TrainConfig(model="cnn", measures="signed", fusion="mlp", gaussian_loss="nll")
    lines = cfg.ignored_options()
    assert lines == [
        "--measures signed is ignored: cnn has no physics branch",
        "--fusion mlp is ignored: cnn fuses no physics features with a backbone",
        "--gaussian-loss nll is ignored: it is the loss of --head gaussian, and this run "
        "trains a point head",
    ]
    assert TrainConfig(model="physics-cnn", measures="signed", fusion="mlp").ignored_options() == []
    only = TrainConfig(model="physics-only", fusion="mlp", head="gaussian", gaussian_loss="nll")
    assert only.ignored_options() == [
        "--fusion mlp is ignored: physics-only fuses no physics features with a backbone"
    ]


# ---------------------------------------------------------------------------
# 9: a blocked split that cannot be made names the options there are
# ---------------------------------------------------------------------------
def test_9_a_blocked_split_of_too_few_frames_names_the_real_options(
    tmp_path: Path,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> None:
    make_blur_dataset(tmp_path / "data", n=12, size=32)  # one scan: 2 bands of 6 frames
    with pytest.raises(ConfigError) as err:
        train(tiny_config(tmp_path / "data", tmp_path / "run", split="blocked", batch_size=2))
    message = str(err.value)
    assert "needs at least 3 blocks; blocking by depth gives 2" in message
    assert "use --split random" in message and "block_size" not in message
    assert "\n" not in message
