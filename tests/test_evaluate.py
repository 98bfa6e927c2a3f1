"""Tests for microdepth.evaluate: metrics against hand values, the command, cost, the bound."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from microdepth._errors import InputError
from microdepth.cli import main
from microdepth.cost import measure_cost
from microdepth.evaluate import BAND_BOUND_COLUMNS, EvalResult, evaluate, format_ratio
from microdepth.metrics import depth_bands, regression_metrics
from microdepth.models import create_model
from microdepth.report import evaluation_figures
from microdepth.simulate import list_robots, simulate_dataset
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
    assert run_cli("_evaluate", [*argv, "--no-bound"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["bound"] is None
    assert not (run_dir / "run" / "eval" / "rmse_vs_bound.png").exists()
    run = json.loads((run_dir / "run" / "run.json").read_text())
    assert out["n"] == run["n_test"] == len(run["split"]["test"])
    assert {"mse", "rmse", "mae", "r2", "n", "bands"} <= set(out)
    assert out["mse"] == pytest.approx(run["test_metrics"]["mse"], rel=1e-5)
    assert out["rmse"] == pytest.approx(np.sqrt(out["mse"]))
    for name in ("pred_vs_true.png", "residual_vs_depth.png", "evaluation.json"):
        assert (run_dir / "run" / "eval" / name).stat().st_size > 0


def test_evaluate_on_a_whole_dataset(run_dir: Path, tmp_path: Path) -> None:
    res = evaluate(run_dir / "run", run_dir / "data", out_dir=tmp_path, device="cpu", bound=False)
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
    assert run_cli("_evaluate", [*argv, "--bound-depths", "2"]) == 0
    printed = _strict(capsys.readouterr().out.strip().splitlines()[-1])
    written = _strict((tmp_path / "eval" / "evaluation.json").read_text())
    assert printed == written
    assert isinstance(written, dict)
    empty = [b for b in written["bands"] if b["n"] == 0]
    assert empty and all(b["mse"] is None for b in empty)
    assert written["sign_error_rate_near_focus"] is None
    # no band of the bound has frames in the gap: no RMSE, no ratio, but a bound
    bound = written["bound"]
    gap = [b for b in bound["bands"] if b["n"] == 0]
    assert len(gap) == len(empty)
    assert all(b["rmse_um"] is None and b["ratio"] is None and b["bound_full_um"] > 0 for b in gap)
    # a CSV manifest of frames the simulator did not write: the nearest simulated robot
    assert bound["origin"] == "nearest" and bound["robot"] in list_robots()
    assert bound["label"].startswith(f"bound computed for the simulated {bound['robot']}, nearest")
    run = _strict((run_dir / "run" / "run.json").read_text())
    assert isinstance(run, dict) and run["finished"]


# ---------------------------------------------------------------------------
# against the bound of the same simulated setup
# ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def simulated_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ``cnn`` trained on a dataset written by `simulate_dataset` (three scans)."""
    root = tmp_path_factory.mktemp("simulated")
    simulate_dataset(root / "data", robot="dumbbell", n=24, frames_per_scan=8, size=96,
                     z_range=(1.0, 5.0), seed=2, progress=False)  # fmt: skip
    cfg = TrainConfig(
        out=str(root / "run"), data=str(root / "data"), recipe="paper", model="cnn",
        image_size=32, epochs=2,
        batch_size=8, preprocess=False, fractions=(0.5, 0.25, 0.25), device="cpu",
        progress=False,
    )  # fmt: skip
    train(cfg)
    return root


@pytest.fixture(scope="module")
def against(simulated_run: Path) -> EvalResult:
    """The tiny model on all 24 frames, in two depth bands, the bound at four depths, drawn."""
    res = evaluate(
        simulated_run / "run", simulated_run / "data", out_dir=simulated_run / "eval",
        device="cpu", n_bands=2, bound_depths=4,
    )  # fmt: skip
    assert res.plots == []  # evaluate draws nothing; the report package does
    evaluation_figures(res)
    return res


def test_each_band_has_its_rmse_beside_the_bound(against: EvalResult) -> None:
    comparison = against.bound
    assert comparison is not None
    bands = comparison.bands
    assert len(bands) == 2 and sum(b.n for b in bands) == 24
    for band, plain in zip(bands, against.bands, strict=True):
        assert (band.lo_um, band.hi_um, band.n) == (plain["lo_um"], plain["hi_um"], plain["n"])
        inside = (against.true >= band.lo_um) & (against.true <= band.hi_um)
        err = against.predicted[inside] - against.true[inside]
        assert band.rmse_um == pytest.approx(float(np.sqrt(np.mean(err**2))), rel=1e-9)
        assert band.rmse_um == pytest.approx(np.sqrt(plain["mse"]), rel=1e-9)
        for value in (band.bound_known_um, band.bound_full_um, band.full_res_full_um):
            assert np.isfinite(value) and 0 < value < 0.1  # nanometres, where a robot shows
        # pose unknown never lowers the bound, nor does the smaller network input
        assert band.bound_full_um >= band.bound_known_um
        assert band.bound_full_um >= band.full_res_full_um * (1 - 1e-9)
        assert band.ratio == pytest.approx(band.rmse_um / band.bound_full_um)
        # no estimator beats the bound; this one misses it by orders of magnitude
        assert band.rmse_um >= band.bound_full_um and band.ratio > 10
    s = comparison.bound.settings
    assert comparison.bound.depths_um.size == 4 and s.robot == "dumbbell"
    # the checkpoint's input: the whole 96 px frame resized to 32 px (no preprocessing)
    assert (s.size, s.image_size, s.crop, s.roi_size) == (96, 32, False, 96)


def test_the_bound_is_for_the_recorded_setup(against: EvalResult, simulated_run: Path) -> None:
    comparison = against.bound
    assert comparison is not None
    scans = json.loads((simulated_run / "data" / "simulation.json").read_text())["scans"]
    camera = comparison.setup.camera
    assert camera.gain_e_per_dn == pytest.approx(
        np.median([sc["camera"]["gain_e_per_dn"] for sc in scans])
    )
    assert comparison.setup.scale == pytest.approx(
        np.median([sc["robot"]["scale"] for sc in scans])
    )
    assert comparison.bound.settings.photons_per_pixel == pytest.approx(
        camera.gain_e_per_dn * camera.background_dn
    )
    assert comparison.label.startswith("bound computed for this dataset's simulated setup")
    assert "dumbbell" in comparison.label and "3 of its 3 scan(s)" in comparison.label


def test_bound_in_the_json_summary_and_plot(
    against: EvalResult, simulated_run: Path, capsys: pytest.CaptureFixture[str],
    run_cli: Callable[[str, list[str]], int],
) -> None:  # fmt: skip
    written = _strict((simulated_run / "eval" / "evaluation.json").read_text())
    assert isinstance(written, dict)
    bound = written["bound"]
    assert bound["origin"] == "simulation" and bound["robot"] == "dumbbell"
    assert [list(b) for b in bound["bands"]] == [list(BAND_BOUND_COLUMNS)] * 2
    assert bound["network_input"] == {"image_size": 32, "roi_size": 96, "crop": False}
    assert len(bound["depths"]) == 4 and bound["label"] == against.bound.label  # type: ignore[union-attr]
    names = ["pred_vs_true.png", "residual_vs_depth.png", "rmse_vs_bound.png"]
    assert written["plots"] == [str(simulated_run / "eval" / n) for n in names]
    png = cv2.imread(str(simulated_run / "eval" / "rmse_vs_bound.png"))
    assert png is not None and png.shape[0] > 300 and png.std() > 10
    # the printed summary: one row per band, the label first
    argv = ["evaluate", "--checkpoint", str(simulated_run / "run"), "--device", "cpu",
            "--bands", "1", "--bound-depths", "2", "--no-plots", "--photons-per-dn", "50",
            "--out", str(simulated_run / "eval1")]  # fmt: skip
    assert run_cli("_evaluate", argv) == 0
    out = capsys.readouterr().out
    assert "bound computed for this dataset's simulated setup" in out
    assert "50 photons per gray level (given)" in out
    head = next(i for i, line in enumerate(out.splitlines()) if "RMSE/bound" in line)
    row = out.splitlines()[head + 1].split()
    assert len(row) == 8 and row[-1].endswith("x") and float(row[-1][:-1]) > 10


def test_recordings_get_the_nearest_simulated_robot(simulated_run: Path, tmp_path: Path) -> None:
    # the same frames without the simulator's record: they count as a recording
    data = tmp_path / "recording"
    shutil.copytree(simulated_run / "data", data)
    (data / "simulation.json").unlink()
    res = evaluate(
        simulated_run / "run", data, out_dir=tmp_path / "eval", device="cpu", n_bands=1,
        bound_depths=2, photons_per_dn=7.0,
    )  # fmt: skip
    comparison = res.bound
    assert comparison is not None and comparison.setup.origin == "nearest"
    name = comparison.setup.robot.name
    assert comparison.setup.matches[0].robot == name
    assert comparison.label.startswith(f"bound computed for the simulated {name}, nearest")
    assert "7 photons per gray level" in comparison.label
    assert comparison.setup.camera.gain_e_per_dn == 7.0
    band = comparison.bands[0]
    assert band.n == 24 and 0 < band.bound_full_um <= band.rmse_um


def test_ratios_far_from_one_are_printed_in_scientific_notation() -> None:
    """A bound of a camera with 1e-30 photons per gray level gives a ratio near 1e-15:
    printed as such, not as ``0x``; common ratios keep their plain form."""
    assert [format_ratio(r) for r in (1980.4, 38.46, 0.25, 0.0)] == [
        "1980x",
        "38.5x",
        "0.25x",
        "0x",
    ]
    assert format_ratio(2.5e7) == "2.5e+07x"
    assert format_ratio(3.1e-15) == "3.1e-15x"
    assert format_ratio(float("inf")) == "-"


def test_labels_far_beyond_the_trained_range_get_one_warning(
    sim_run: Path, sim_robot: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The run is trained on 1..5 um; of 12 frames at -7..7 um, those below 0.6 um or
    above 5.4 um (a tenth of the width beyond) are counted in one warning line."""
    depths = np.linspace(-7.0, 7.0, 12)
    data = tmp_path / "data"
    data.mkdir()
    for k, image in enumerate(sim_robot.frames(depths, seed=30)):
        cv2.imwrite(str(data / f"f{k:02d}.png"), image)
    (data / "labels.txt").write_text(
        "".join(f"f{k:02d}.png {z:.4f}\n" for k, z in enumerate(depths))
    )
    argv = ["evaluate", "--checkpoint", str(sim_run), "--data", str(data), "--no-bound"]
    assert main([*argv, "--out", str(tmp_path / "eval"), "--no-plots"]) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    beyond = int(np.count_nonzero((depths < 0.6) | (depths > 5.4)))
    assert len(lines) == 1 and f"{beyond} of 12 labels" in lines[0], lines
