"""The command line as a user meets it: option values, help texts and error lines.

The option tests discover every sub-command and every option from the real
parser, so a sub-command added later is covered the day it is registered.
"""

from __future__ import annotations

import argparse
import csv
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from microdepth._errors import FrameError
from microdepth.cli import build_parser, main
from microdepth.cli._args import Number

PARSER = build_parser()


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def subcommand_helps(parser: argparse.ArgumentParser) -> dict[str, str | None]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.help for a in sub._choices_actions}


def typed_options() -> Iterator[tuple[str, argparse.Action]]:
    """(sub-command, action) of every option or positional that converts its text."""
    for name, parser in subcommands(PARSER).items():
        for action in parser._actions:
            if action.type is not None and action.type is not str:
                yield name, action


NUMERIC = [
    pytest.param(name, action, id=f"{name} {(action.option_strings or [action.dest])[-1]}")
    for name, action in typed_options()
    if isinstance(action.type, Number) or action.type in (int, float)
]


def value_tokens(action: argparse.Action, text: str) -> list[str]:
    """The tokens that give `action` the value `text` (twice for LO HI pairs: LO < HI)."""
    if action.nargs == 2:
        value = float(text)
        hi = f"{value + 1:g}" if math.isfinite(value) else text
        return [text, hi]
    return [text]


def valid_text(action: argparse.Action) -> str:
    """Some value the action accepts."""
    kind = action.type
    if isinstance(kind, Number):
        value = 1.0 if kind.low is None else kind.low + 1
        value = min(value, kind.high) if kind.high is not None else value
        return str(int(value)) if kind.integer else f"{value:g}"
    return "1"


def command_line(name: str, tested: argparse.Action, text: str) -> list[str]:
    """A complete command line of sub-command `name` giving `tested` the value `text`."""
    out, last = [name], []
    for action in subcommands(PARSER)[name]._actions:
        if action is tested:
            tokens = value_tokens(action, text)
            if action.option_strings:
                last = [action.option_strings[-1], *tokens]
            else:
                out += tokens
        elif not action.option_strings and action.nargs not in ("?", "*"):
            out.append(valid_text(action) if action.type is not None else "x")
        elif action.option_strings and action.required:
            value = str(action.choices[0]) if action.choices else None
            if value is None:
                value = valid_text(action) if action.type is not None else "x"
            out += [action.option_strings[-1], *value_tokens(action, value)]
    return out + last


def accepts(kind: object, text: str) -> bool | None:
    """Whether a type should accept `text`, from what it declares; None when it declares
    nothing (a bare int or float: only NaN and infinity are known to be wrong)."""
    value = float(text)
    if not math.isfinite(value):
        return False
    if not isinstance(kind, Number):
        return None
    if kind.integer and (value != int(value) or "." in text):
        return False
    if kind.low is not None and (value < kind.low or (kind.low_open and value == kind.low)):
        return False
    if kind.high is not None and value > kind.high:
        return False
    return not (kind.nonzero and value == 0)


def parse(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Exit status of parsing `argv` (0 when it parses) and what went to stderr."""
    capsys.readouterr()
    try:
        PARSER.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0), capsys.readouterr().err
    return 0, capsys.readouterr().err


# --------------------------------------------------------------------------- option values


def test_every_numeric_option_takes_a_checked_type() -> None:
    bare = [
        f"{name} {'/'.join(a.option_strings) or a.dest}"
        for name, a in typed_options()
        if not isinstance(a.type, Number)
    ]
    assert bare == [], f"use a type from microdepth.cli._args for {', '.join(bare)}"
    assert len(NUMERIC) >= 39  # the discovery sees the options


@pytest.mark.parametrize(("name", "action"), NUMERIC)
@pytest.mark.parametrize("text", ["0", "-1", "-0.5", "nan", "inf"])
def test_numeric_option_values(
    name: str, action: argparse.Action, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = command_line(name, action, text)
    status, err = parse(argv, capsys)
    assert "Traceback" not in err
    expected = accepts(action.type, text)
    if expected is None:
        pytest.skip("the option's type declares no range")
    if expected:
        assert status == 0, err
        parsed = getattr(PARSER.parse_args(argv), action.dest)
        first = parsed[0] if isinstance(parsed, list | tuple) else parsed
        assert first == float(text)
    else:
        assert status == 2
        last = err.rstrip("\n").split("\n")[-1]
        option = "/".join(action.option_strings) or action.dest
        assert last.startswith(f"microdepth {name}: error: argument {option}: ")
        assert repr(text) in last


@pytest.mark.parametrize(("name", "action"), NUMERIC)
def test_numeric_defaults_are_values_the_option_accepts(name: str, action: argparse.Action) -> None:
    defaults = action.default if isinstance(action.default, list | tuple) else [action.default]
    for value in defaults:
        if value is not None:
            assert action.type(str(value)) == value


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["evaluate", "--batch-size", "0"], "argument --batch-size: expected an integer >= 1"),
        (["evaluate", "--cost-batch-size", "0"], "argument --cost-batch-size: expected an integer"),
        (["predict", "--batch-size", "0"], "argument --batch-size: expected an integer >= 1"),
        (["features", "--image-size", "7"], "argument --image-size: expected an integer >= 16"),
        (["watch", "--idle-timeout", "-1"], "argument --idle-timeout: expected a number >= 0"),
        (["watch", "--idle-timeout", "nan"], "argument --idle-timeout: 'nan' is not a finite"),
        (["train", "--lr", "1,5"], "argument --lr: '1,5' is not a plain number: decimal commas"),
        (["train", "--fraction", "1.5"], "argument --fraction: expected a number in (0, 1]"),
        (["train", "--z-step", "0"], "argument --z-step: expected a non-zero number"),
        (["simulate", "--z-range", "2", "-2"], "argument --z-range: expected LO < HI, got 2 -2"),
    ],
)
def test_reported_values_are_one_line_usage_errors(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as excinfo:
        main(argv)
    assert excinfo.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: microdepth ")
    assert err.rstrip("\n").split("\n")[-1].startswith(f"microdepth {argv[0]}: error: {message}")


def test_edge_values_that_mean_something_are_kept(capsys: pytest.CaptureFixture[str]) -> None:
    args = PARSER.parse_args(["watch", "x", "--checkpoint", "c", "--idle-timeout", "0"])
    assert args.idle_timeout == 0.0  # 0 waits for Ctrl-C
    args = PARSER.parse_args(["train", "--z-step", "-0.25", "--seed", "0", "--lr", "1e-4"])
    assert (args.z_step, args.seed, args.lr) == (-0.25, 0, 1e-4)
    args = PARSER.parse_args(["features", "a.png", "--out", "f.csv", "--image-size", "16"])
    assert args.image_size == 16 and isinstance(args.image_size, int)


def test_usage_error_from_the_installed_entry_point() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "microdepth", "evaluate", "--checkpoint", "x", "--batch-size", "0"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.splitlines()[-1] == (
        "microdepth evaluate: error: argument --batch-size: expected an integer >= 1, got '0'"
    )


# --------------------------------------------------------------------------- help texts

NUMPYDOC_MARKERS = ("Parameters\n", "Returns\n", "----", "Examples", ">>>", "``")


@pytest.mark.parametrize("name", sorted(subcommands(PARSER)))
def test_every_command_and_option_has_plain_help(name: str) -> None:
    parser = subcommands(PARSER)[name]
    summary = subcommand_helps(PARSER)[name]
    assert summary and summary.strip() and "\n" not in summary
    description = parser.description or ""
    assert len(description.split()) >= 5, f"{name}: the description is not a sentence"
    assert not any(marker in description for marker in NUMPYDOC_MARKERS), description
    assert "\n" not in description.strip()
    missing = [
        "/".join(a.option_strings) or a.dest
        for a in parser._actions
        if not isinstance(a, argparse._HelpAction) and not (a.help and a.help.strip())
    ]
    assert missing == [], f"{name}: options without help: {', '.join(missing)}"


def test_demo_help_is_a_sentence(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as excinfo:
        main(["demo", "--help"])
    assert excinfo.value.code == 0
    out = capsys.readouterr().out
    assert "Run the main job on the built-in data" in out
    assert "----------" not in out and "Parameters" not in out


# --------------------------------------------------------------------------- error lines


def test_frame_error_names_its_file_once() -> None:
    err = FrameError("bad/empty.png", "bad/empty.png: file is empty (0 bytes)")
    assert str(err) == "bad/empty.png: file is empty (0 bytes)"
    assert err.problem == "file is empty (0 bytes)"
    page = FrameError("s.tif", "s.tif [page 3]: unreadable TIFF")
    assert str(page) == "s.tif [page 3]: unreadable TIFF"
    assert str(FrameError("s.tif", "s.tiff is not it")) == "s.tif: s.tiff is not it"


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of ten labelled 32x32 frames of a disc blurred more with depth."""
    folder = tmp_path_factory.mktemp("cli") / "frames"
    folder.mkdir()
    lines = []
    for i in range(10):
        image = np.full((32, 32), 200, np.uint8)
        cv2.circle(image, (16, 16), 6, 60, -1)
        cv2.imwrite(str(folder / f"f{i}.png"), cv2.GaussianBlur(image, (0, 0), 0.5 + 0.3 * i))
        lines.append(f"f{i}.png {0.5 * i}")
    (folder / "labels.txt").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture(scope="module")
def run_dir(frames: Path) -> Path:
    """A one-epoch model trained through the command line on `frames`."""
    out = frames.parent / "run"
    argv = ["train", "--data", str(frames), "--out", str(out), "--model", "cnn"]
    argv += ["--image-size", "16", "--epochs", "1", "--batch-size", "4", "--no-preprocess"]
    assert main([*argv, "--device", "cpu", "--no-progress", "--json"]) == 0
    return out


@pytest.fixture
def bad_files(tmp_path: Path) -> list[Path]:
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    return [tmp_path / "empty.png", tmp_path / "junk.png"]


def assert_named_once(err: str, paths: list[Path]) -> None:
    for path in paths:
        assert err.count(str(path)) == 1, err


def test_features_and_grid_name_a_bad_file_once(
    frames: Path, bad_files: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(
        ["features", str(frames / "f0.png"), *map(str, bad_files), "--out", str(tmp_path / "f.csv")]
    )
    err = capsys.readouterr().err
    assert status == 1
    assert_named_once(err, bad_files)
    assert f"  {bad_files[0]}: file is empty (0 bytes)" in err.splitlines()
    assert main(["grid", str(bad_files[1]), "--out", str(tmp_path / "g.png")]) == 2
    err = capsys.readouterr().err
    reason = "not a readable image (unknown format or damaged file)"
    assert err == f"microdepth grid: error: {bad_files[1]}: {reason}\n"


def test_predict_and_evaluate_name_a_bad_file_once(
    run_dir: Path,
    frames: Path,
    bad_files: list[Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "depths.csv"
    argv = ["predict", str(frames / "f1.png"), *map(str, bad_files), "--checkpoint", str(run_dir)]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert_named_once(err, bad_files)
    assert f"  {bad_files[0]}: file is empty (0 bytes)" in err.splitlines()
    with out.open() as fh:
        assert [row["file"] for row in csv.DictReader(fh)] == [str(frames / "f1.png")]
    # a recording with a frame that cannot be read
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.png").write_bytes((frames / "f2.png").read_bytes())
    (data / "b.png").write_bytes(b"")
    (data / "labels.txt").write_text("a.png 1.0\nb.png 2.0\n")
    argv = ["evaluate", "--checkpoint", str(run_dir), "--data", str(data), "--no-plots"]
    assert main([*argv, "--out", str(tmp_path / "eval"), "--device", "cpu", "--json"]) == 2
    err = capsys.readouterr().err
    assert_named_once(err, [data / "b.png"])
    assert "microdepth evaluate: error: " in err


@pytest.mark.parametrize(
    ("argv", "problem"),
    [
        (["train", "--data", "{tmp}/none", "--out", "{tmp}/a.txt"], "is a file, not a folder"),
        (["limit", "--n-depths", "2", "--out", "{tmp}/a.txt"], "is a file, not a folder"),
        (["limit", "--out", "{tmp}/a.txt/sub"], "a.txt is a file, so no folder"),
        (["predict", "{tmp}", "--checkpoint", "{tmp}/none", "--out", "{tmp}"], "is a folder, not"),
        (["watch", "{tmp}", "--checkpoint", "{tmp}/none", "--csv", "{tmp}/f.png"], "not a CSV"),
    ],
    ids=["train", "limit", "limit-below-file", "predict", "watch"],
)
def test_output_paths_of_the_wrong_kind_are_one_line_errors(
    argv: list[str], problem: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Checked before the command reads a checkpoint or computes anything: each gives
    exit status 2 and one line naming the option's path and the problem."""
    (tmp_path / "a.txt").write_text("x\n")
    cv2.imwrite(str(tmp_path / "f.png"), np.full((8, 8), 9, np.uint8))
    args = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and problem in err, err
    named = args[-1]
    assert named in err


@pytest.mark.parametrize(
    ("argv", "bound"),
    [
        (["lock", "--robot-scale", "100"], "--robot-scale: expected a number in (0, 3]"),
        (["limit", "--image-size", "4096", "--out", "x"], "--image-size: expected an integer in"),
    ],
)
def test_options_that_would_run_out_of_memory_are_bounded(
    argv: list[str], bound: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``lock --robot-scale 100`` and ``limit --image-size 4096`` ran for minutes into a
    MemoryError; the bound is a usage error, before any work."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert bound in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "note"),
    [
        (["predict", "x.png", "--checkpoint", "{tmp}/none", "--fps", "5"], "--fps is for --track"),
        (
            [
                "evaluate",
                "--checkpoint",
                "{tmp}/none",
                "--data",
                "{tmp}",
                "--no-bound",
                "--photons-per-dn",
                "2",
            ],
            "--photons-per-dn is for the bound; ignored with --no-bound",
        ),
    ],
    ids=["predict-fps", "evaluate-photons"],
)
def test_options_that_are_ignored_say_so(
    argv: list[str], note: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert sum(note in line for line in err.splitlines()) == 1, err


@pytest.mark.parametrize(
    ("argv", "bound"),
    [
        (["limit", "--n-depths", "1", "--out", "x"], "--n-depths: expected an integer >= 2"),
        (
            ["evaluate", "--checkpoint", "c", "--data", "d", "--photons-per-dn", "1e-30"],
            "--photons-per-dn: expected a number in [0.001, 10000]",
        ),
    ],
)
def test_degenerate_option_values_are_usage_errors(
    argv: list[str], bound: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        main(argv)
    assert bound in capsys.readouterr().err
