"""Tests for microdepth.evaluate: metrics against hand values, the command, cost."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from microdepth._errors import InputError
from microdepth.cost import measure_cost
from microdepth.evaluate import evaluate
from microdepth.metrics import depth_bands, regression_metrics
from microdepth.models import create_model
from microdepth.train import TrainConfig, train


@pytest.fixture(scope="module")
def run_dir(
    tmp_path_factory: pytest.TempPathFactory,
    tiny_config: Callable[..., TrainConfig],
    make_blur_dataset: Callable[..., np.ndarray],
) -> Path:
    root = tmp_path_factory.mktemp("eval")
    make_blur_dataset(root / "data", n=48, size=32, seed=1)
    train(tiny_config(root / "data", root / "run", model="physics-cnn", epochs=2))
    return root


def test_metrics_by_hand() -> None:
    m = regression_metrics([1.0, 2.0, 3.0], [1.0, 2.0, 4.0])
    # mean(true) = 7/3; SS_tot = 16/9 + 1/9 + 25/9 = 42/9; SS_res = 1.
    assert m["n"] == 3
    assert m["mse"] == pytest.approx(1 / 3)
    assert m["rmse"] == pytest.approx(np.sqrt(1 / 3))
    assert m["mae"] == pytest.approx(1 / 3)
    assert m["bias"] == pytest.approx(-1 / 3)
    assert m["r2"] == pytest.approx(1 - 9 / 42)


def test_metrics_perfect_and_mean_predictors() -> None:
    rng = np.random.default_rng(0)
    true = rng.uniform(-5, 5, 50)
    assert regression_metrics(true, true)["r2"] == 1.0
    mean = regression_metrics(np.full(50, true.mean()), true)
    assert mean["r2"] == pytest.approx(0.0, abs=1e-12)
    assert mean["mse"] == pytest.approx(true.var())
    with pytest.raises(InputError, match="0 frames"):
        regression_metrics([], [])


def test_depth_bands_partition_the_frames() -> None:
    true = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 10.0])
    bands = depth_bands(true + 1.0, true, n_bands=5)
    assert [b["n"] for b in bands] == [2, 2, 1, 0, 1]
    assert bands[0]["bias"] == pytest.approx(1.0)
    assert np.isnan(bands[3]["mse"])
    assert bands[-1]["hi_um"] == 10.0


def test_evaluate_on_the_runs_test_split(
    run_dir: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[[str, list[str]], int]
) -> None:
    argv = ["evaluate", "--checkpoint", str(run_dir / "run"), "--device", "cpu", "--json"]
    assert run_cli("_evaluate", argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    run = json.loads((run_dir / "run" / "run.json").read_text())
    assert out["n"] == run["n_test"] == len(run["split"]["test"])
    assert {"mse", "rmse", "mae", "r2", "n", "bands"} <= set(out)
    assert out["mse"] == pytest.approx(run["test_metrics"]["mse"], rel=1e-5)
    assert out["rmse"] == pytest.approx(np.sqrt(out["mse"]))
    for name in ("pred_vs_true.png", "residual_vs_depth.png", "evaluation.json"):
        assert (run_dir / "run" / "eval" / name).stat().st_size > 0


def test_evaluate_on_a_whole_dataset(run_dir: Path, tmp_path: Path) -> None:
    res = evaluate(run_dir / "run", run_dir / "data", out_dir=tmp_path, device="cpu", plots=False)
    assert res.metrics["n"] == 48
    assert sum(b["n"] for b in res.bands) == 48
    assert res.plots == []


def test_cost_fields() -> None:
    cost = measure_cost(
        create_model("cnn", image_size=32), batch_size=4, warmup=1, repeats=1, latency_repeats=1
    )
    assert cost["batch_size"] == 4 and cost["device"] == "cpu" and cost["threads"] >= 1
    assert cost["throughput_fps"] > 0 and cost["latency_ms"] > 0
    assert cost["params"] == 618049


def test_cost_times_the_frames_it_is_given() -> None:
    class Recorder(torch.nn.Module):
        image_size = 8

        def __init__(self) -> None:
            super().__init__()
            self.scale = torch.nn.Parameter(torch.ones(1))
            self.seen: list[torch.Tensor] = []

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            self.seen.append(x.clone())
            return x.mean((1, 2, 3)) * self.scale

    frames = torch.stack([torch.full((1, 8, 8), v) for v in (0.1, 0.5, 0.9)])
    model = Recorder()
    measure_cost(model, batch_size=7, warmup=1, repeats=1, latency_repeats=1, frames=frames)
    batch = max(model.seen, key=len)
    assert batch.shape == (7, 1, 8, 8)
    expected = torch.tensor([0.1, 0.5, 0.9, 0.1, 0.5, 0.9, 0.1])
    torch.testing.assert_close(batch[:, 0, 0, 0], expected)
    with pytest.raises(InputError, match=r"\(N, 1, 8, 8\)"):
        measure_cost(model, batch_size=2, frames=torch.zeros(2, 1, 4, 4))


def test_evaluate_bad_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[[str, list[str]], int]
) -> None:
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"\x00" * 64)
    assert run_cli("_evaluate", ["evaluate", "--checkpoint", str(bad)]) == 2
    assert "not a safetensors file" in capsys.readouterr().out
    assert run_cli("_evaluate", ["evaluate", "--checkpoint", str(tmp_path / "nope")]) == 2


def _strict(text: str) -> object:
    """Parse JSON as strictly as other readers do: NaN and Infinity are not JSON."""

    def refuse(token: str) -> float:
        raise ValueError(f"{token} in the JSON text")

    return json.loads(text, parse_constant=refuse)


def test_results_are_strict_json(
    run_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[[str, list[str]], int],
) -> None:
    # Depths in two clusters, none near focus: empty depth bands and no near-focus
    # sign error, both NaN, which used to be written as NaN.
    data = run_dir / "data"
    lines = (data / "labels.txt").read_text().splitlines()
    gapped = tmp_path / "labels.csv"
    rows = ["path,depth_um"]
    for k, line in enumerate(lines):
        name, _, depth = line.split()
        rows.append(f"{data / name},{(2.0 if k % 2 else 8.0) + float(depth) / 20:.4f}")
    gapped.write_text("\n".join(rows) + "\n")
    argv = ["evaluate", "--checkpoint", str(run_dir / "run"), "--data", str(gapped)]
    argv += ["--device", "cpu", "--json", "--out", str(tmp_path / "eval"), "--no-plots"]
    assert run_cli("_evaluate", argv) == 0
    printed = _strict(capsys.readouterr().out.strip().splitlines()[-1])
    written = _strict((tmp_path / "eval" / "evaluation.json").read_text())
    assert printed == written
    assert isinstance(written, dict)
    empty = [b for b in written["bands"] if b["n"] == 0]
    assert empty and all(b["mse"] is None for b in empty)
    assert written["sign_error_rate_near_focus"] is None
    run = _strict((run_dir / "run" / "run.json").read_text())
    assert isinstance(run, dict) and run["finished"]
