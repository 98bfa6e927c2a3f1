"""The thread policy (`microdepth._threads`) and the ``--threads`` option of the commands."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from collections.abc import Iterator

import pytest
import torch

from microdepth._errors import ConfigError
from microdepth._threads import (
    ThreadChoice,
    choose_threads,
    cpu_cores,
    default_threads,
    set_threads,
)
from microdepth.cli import build_parser
from microdepth.cli._threads import start_threads
from microdepth.cli._train import config_from_args
from microdepth.experiments import DemoSettings
from microdepth.physics import _kernels
from microdepth.train import TrainConfig

#: The commands that run a model and take ``--threads``, with their required arguments.
COMMANDS = {
    "train": ["train"],
    "predict": ["predict", "--checkpoint", "model.safetensors", "a.png"],
    "watch": ["watch", "frames/", "--checkpoint", "model.safetensors"],
    "lock": ["lock", "--checkpoint", "model.safetensors"],
    "demo": ["demo"],
}


@pytest.fixture
def torch_threads() -> Iterator[None]:
    """Restore torch's thread count after a test that sets it."""
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize(("cores", "expected"), [(1, 1), (2, 1), (3, 2), (4, 3), (16, 15)])
def test_default_leaves_one_core_free_and_uses_at_least_one(cores: int, expected: int) -> None:
    assert default_threads(cores) == expected
    choice = choose_threads(None, cores=cores, environ={})
    assert choice == ThreadChoice(expected, cores, "default")


def test_a_request_wins_over_the_environment_which_wins_over_the_default() -> None:
    env = {"OMP_NUM_THREADS": "3"}
    assert choose_threads(5, cores=2, environ=env) == ThreadChoice(5, 2, "--threads")
    assert choose_threads(None, cores=2, environ=env) == ThreadChoice(3, 2, "OMP_NUM_THREADS")


@pytest.mark.parametrize("text", ["0", "-2", "two", "1.5", ""])
def test_an_unusable_omp_num_threads_is_ignored_as_openmp_ignores_it(text: str) -> None:
    assert choose_threads(None, cores=4, environ={"OMP_NUM_THREADS": text}).threads == 3


@pytest.mark.parametrize("bad", [0, -1, 1.5])
def test_a_request_below_one_or_not_whole_is_refused(bad: float) -> None:
    with pytest.raises(ConfigError, match="threads must be an integer of at least 1"):
        choose_threads(bad, cores=2, environ={})  # type: ignore[arg-type]


def test_the_line_says_the_count_where_it_came_from_and_how_to_change_it() -> None:
    assert ThreadChoice(1, 2, "default").describe() == (
        "threads: 1 (default on a 2-core machine; --threads to change)"
    )
    assert (
        str(ThreadChoice(4, 2, "--threads"))
        == "threads: 4 (--threads, 2 cores; --threads to change)"
    )


@pytest.mark.usefixtures("torch_threads")
@pytest.mark.parametrize("n", [1, 2, 3])
def test_set_threads_applies_the_count_to_torch_and_the_kernel_follows(n: int) -> None:
    choice = set_threads(n)
    assert (choice.threads, torch.get_num_threads()) == (n, n)
    # the compiled kernel's pool: the calling thread plus n - 1 workers (at least one)
    assert _kernels._pool()._max_workers == max(1, n - 1)


@pytest.mark.usefixtures("torch_threads")
def test_start_threads_prints_one_line_and_returns_the_count_applied(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert start_threads(2) == 2 == torch.get_num_threads()
    cores = cpu_cores()
    assert (
        capsys.readouterr().err == f"threads: 2 (--threads, {cores} cores; --threads to change)\n"
    )


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("bad", ["0", "-1", "1.5", "nan"])
def test_every_command_refuses_a_thread_count_below_one(
    command: str, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args([*COMMANDS[command], "--threads", bad])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"microdepth {command}: error: argument --threads:")


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_command_takes_threads_and_defaults_to_the_policy(command: str) -> None:
    parser = build_parser()
    assert parser.parse_args([*COMMANDS[command], "--threads", "3"]).threads == 3
    assert parser.parse_args(COMMANDS[command]).threads is None


def test_train_passes_threads_to_its_config_and_the_config_checks_it() -> None:
    args = build_parser().parse_args(["train", "--threads", "3"])
    cfg = config_from_args(args)
    assert cfg.threads == 3
    assert "threads" not in cfg.identity()  # a resumed run may use another count
    with pytest.raises(ConfigError, match="threads must be at least 1, got 0"):
        dataclasses.replace(cfg, threads=0, data="x").validate()
    assert TrainConfig().threads is None  # the library leaves the process's setting


def test_the_demo_trains_a_number_of_epochs_not_for_a_time() -> None:
    fields = {f.name: f for f in dataclasses.fields(DemoSettings)}
    assert not [n for n in fields if "time" in n or "min" in n.split("_")]
    epochs = DemoSettings().epochs
    assert isinstance(epochs, int) and epochs >= 1


@pytest.mark.parametrize(("given", "expected"), [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_importing_the_package_makes_idle_openmp_threads_sleep_unless_told_otherwise(
    given: str | None, expected: str
) -> None:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    code = (
        "import os, sys, microdepth; print(os.environ['OMP_WAIT_POLICY'], 'torch' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    # set before torch is imported (OpenMP reads it once, when torch loads it)
    assert out.stdout.split() == [expected, "False"]
