"""Tests for microdepth.experiments: a tiny end-to-end reproduction and the demo.

One module-scoped reproduction with the ``smoke`` preset (one simulated
robot, the physics branch alone and fused with the small CNN, one seed,
32 px, one epoch) is shared by the tests; each checks that what the report
says follows from what was saved.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from microdepth._errors import ConfigError
from microdepth.experiments import (
    PROBE_PENALTIES,
    ReproduceConfig,
    ReproduceResult,
    RunSpec,
    _ridge_fit,
    _run_dir,
    _run_state,
    _train_all,
    _train_config,
    plan_runs,
    reproduce,
    run_demo,
)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> ReproduceResult:
    out = tmp_path_factory.mktemp("reproduce") / "out"
    cfg = ReproduceConfig.preset_config("smoke", out=str(out), progress=False)
    return reproduce(cfg, command="microdepth reproduce --preset smoke")


class TestPlan:
    def test_shared_runs_are_planned_once(self) -> None:
        cfg = ReproduceConfig.preset_config(
            "smoke",
            methods=("physics-only",),
            splits=("random",),
            ablation_grids=("adaptive", "uniform:2"),
            datasize_fractions=(1.0, 0.5),
        )
        plan = plan_runs(cfg, ["spring"])
        shared = RunSpec("spring", "physics-only", "adaptive", "random", 1.0, 0)
        assert plan[shared] == {"table", "ablation", "datasize"}
        assert len(plan) == 3  # shared, uniform:2, 50 %
        assert len({s.name for s in plan}) == len(plan)

    def test_method_seeds_and_robots_reduce_expensive_rows(self) -> None:
        cfg = ReproduceConfig.preset_config(
            "smoke",
            methods=("cnn", "resnet50"),
            seeds=(0, 1, 2),
            method_seeds={"resnet50": (0,)},
            method_robots={"resnet50": 1},
            ablation_grids=(),
            datasize_methods=(),
        )
        plan = plan_runs(cfg, ["a", "b"])
        cnn = [s for s in plan if s.method == "cnn"]
        big = [s for s in plan if s.method == "resnet50"]
        assert len(cnn) == 2 * 2 * 3  # robots x splits x seeds
        assert {s.robot for s in big} == {"a"} and {s.seed for s in big} == {0}

    def test_bad_options_are_named(self) -> None:
        with pytest.raises(ConfigError, match="unknown preset"):
            ReproduceConfig.preset_config("fastest")
        with pytest.raises(ConfigError, match="unknown reproduce option"):
            ReproduceConfig.preset_config("smoke", epoch=3)
        with pytest.raises(ConfigError, match="split must be"):
            ReproduceConfig.preset_config("smoke", splits=("shuffled",))
        with pytest.raises(ConfigError, match="unknown model"):
            ReproduceConfig.preset_config("smoke", methods=("resnet51",))


class TestReproduce:
    def test_outputs_exist(self, smoke: ReproduceResult) -> None:
        out = smoke.out_dir
        for name in (
            "report.md", "table1.csv", "ablation.csv", "datasize.csv", "runs.csv",
            "predictions.csv", "cost.csv", "focus_correlation.csv", "config.json",
        ):  # fmt: skip
            assert (out / name).is_file(), name
        for split in ("random", "blocked"):
            assert (out / "figures" / f"pred_vs_true_{split}.png").stat().st_size > 1000
            assert (out / "figures" / f"residual_vs_depth_{split}.png").is_file()
        for fig in ("ablation_grids", "datasize", "grids", "focus_vs_depth"):
            assert (out / "figures" / f"{fig}.png").stat().st_size > 1000, fig
        report = smoke.report.read_text()
        assert "microdepth reproduce --preset smoke" in report
        assert "## Table I" in report and "### blocked split" in report
        for fig in ("pred_vs_true_random.png", "ablation_grids.png", "grids.png"):
            assert f"figures/{fig}" in report

    def test_table_mse_and_r2_follow_from_saved_predictions(self, smoke: ReproduceResult) -> None:
        preds = read_csv(smoke.out_dir / "predictions.csv")
        runs = read_csv(smoke.out_dir / "runs.csv")
        table = read_csv(smoke.out_dir / "table1.csv")
        assert len(table) == 2 * 2  # methods x splits, one robot
        for row in table:
            per_seed = []
            for run in runs:
                if (run["robot"], run["split"], run["method"]) != (
                    row["robot"],
                    row["split"],
                    row["method"],
                ) or "table" not in run["studies"]:
                    continue
                sel = [p for p in preds if p["run"] == run["run"] and p["robot"] == run["robot"]]
                t = np.array([float(p["true_um"]) for p in sel])
                p = np.array([float(p["predicted_um"]) for p in sel])
                mse = float(np.mean((p - t) ** 2))
                r2 = 1 - np.sum((p - t) ** 2) / np.sum((t - t.mean()) ** 2)
                assert len(sel) == int(run["n_test"]) > 0
                assert float(run["mse"]) == pytest.approx(mse, rel=1e-6)
                assert float(run["r2"]) == pytest.approx(r2, rel=1e-6, abs=1e-9)
                per_seed.append(mse)
            assert int(row["n_seeds"]) == len(per_seed) == 1
            assert float(row["mse_mean"]) == pytest.approx(np.mean(per_seed), rel=1e-6)

    def test_blocked_split_keeps_each_scan_on_one_side(self, smoke: ReproduceResult) -> None:
        from microdepth.io import read_dataset

        blocked = [r for r in smoke.runs if r["split"] == "blocked"]
        assert blocked
        for rec in blocked:
            run_dir = smoke.out_dir / "runs" / rec["robot"] / rec["run"]
            record = json.loads((run_dir / "run.json").read_text())
            index = read_dataset(record["data"])
            sides = [set(index.scan[np.asarray(record["split"][s], int)]) for s in
                     ("train", "val", "test")]  # fmt: skip
            assert all(sides)
            assert not (sides[0] & sides[1] or sides[0] & sides[2] or sides[1] & sides[2])
            # and the saved predictions are of test-scan frames only
            assert set(rec["_pred"]["scan"].tolist()) <= sides[2]

    def test_params_column_is_the_models_parameter_count(self, smoke: ReproduceResult) -> None:
        from microdepth import _checkpoint as ckpt
        from microdepth.cost import count_parameters

        table = read_csv(smoke.out_dir / "table1.csv")
        for method in ("physics-cnn", "physics-only"):
            rec = next(r for r in smoke.runs if r["method"] == method)
            model, _ = ckpt.load_model(smoke.out_dir / "runs" / rec["robot"] / rec["run"])
            for row in (r for r in table if r["method"] == method):
                assert float(row["params_m"]) * 1e6 == pytest.approx(count_parameters(model))

    def test_ablation_and_datasize_rows(self, smoke: ReproduceResult) -> None:
        abl = read_csv(smoke.out_dir / "ablation.csv")
        assert sorted(r["grid"] for r in abl) == ["adaptive", "uniform:2"]
        ds = read_csv(smoke.out_dir / "datasize.csv")
        n_train = {float(r["fraction"]): int(r["n_train"]) for r in ds}
        assert n_train[0.5] == pytest.approx(n_train[1.0] / 2, abs=1)
        assert {c["split"] for c in smoke.claims} <= {"random", "blocked"}
        # the grid claim, seed by seed, from the saved runs
        runs = [r for r in read_csv(smoke.out_dir / "runs.csv") if "ablation" in r["studies"]]
        mse = {r["grid"]: float(r["mse"]) for r in runs if r["split"] == "random"}
        claim = next(c for c in smoke.claims if c["claim"].startswith("adaptive grid"))
        assert claim["seeds"] == f"{int(mse['adaptive'] < mse['uniform:2'])} of 1"
        assert claim["holds"] == (mse["adaptive"] < mse["uniform:2"])

    def test_rerun_skips_finished_runs(self, smoke: ReproduceResult) -> None:
        again = reproduce(_config_of(smoke))
        assert again.trained == 0 and again.skipped == len(smoke.runs)
        before = read_csv(smoke.out_dir / "runs.csv")
        assert [r["mse"] for r in before] == [f"{r['mse']:.9g}" for r in again.runs]


class TestInvestigations:
    def test_knockout_parts_add_up_to_the_saved_predictions(self, smoke: ReproduceResult) -> None:
        rows = read_csv(smoke.out_dir / "fusion_knockout.csv")
        assert {r["method"] for r in rows} == {"physics-cnn"}
        table = {(r["split"], r["method"]): r for r in read_csv(smoke.out_dir / "table1.csv")}
        for r in rows:
            # deep part + physics part + bias recomputed from the checkpoint
            # must give the MSE of the predictions the run saved
            saved = float(table[(r["split"], r["method"])]["mse_mean"])
            assert float(r["mse"]) == pytest.approx(saved, rel=1e-4)
            assert float(r["mse_physics_off"]) != pytest.approx(saved, rel=1e-6)
            assert float(r["sd_physics_um"]) > 0
        report = smoke.report.read_text()
        assert "### What the fused models use" in report

    def test_probe_rows_cover_sizes_splits_and_targets(self, smoke: ReproduceResult) -> None:
        rows = read_csv(smoke.out_dir / "physics_probe.csv")
        keys = {(r["image_size"], r["split"], r["target"]) for r in rows}
        assert keys == {("32", s, t) for s in ("random", "blocked") for t in ("z", "|z|")}
        for r in rows:
            assert float(r["penalty"]) in PROBE_PENALTIES
            assert float(r["mse"]) >= 0 and float(r["r2"]) <= 1

    def test_ridge_recovers_a_linear_law(self) -> None:
        rng = np.random.default_rng(0)
        w_true = rng.normal(size=5)
        x = rng.normal(size=(400, 5))
        y = x @ w_true + 3.0 + rng.normal(scale=0.01, size=400)
        w, b, alpha = _ridge_fit(x[:300], y[:300], x[300:], y[300:])
        assert alpha == min(PROBE_PENALTIES)
        np.testing.assert_allclose(w, w_true, atol=0.01)
        assert b == pytest.approx(3.0, abs=0.01)

    def test_parallel_runs_match_serial_runs(self, smoke: ReproduceResult, tmp_path: Path) -> None:
        """Runs trained in two worker processes give the numbers a serial run gave."""
        cfg = dataclasses.replace(_config_of(smoke), jobs=2, threads=1, out=str(tmp_path))
        specs = [
            RunSpec("spring", "physics-only", "adaptive", split, 1.0, 0)
            for split in ("random", "blocked")
        ]
        datasets = {"spring": smoke.out_dir / "data" / "spring"}
        _train_all(cfg, specs, datasets, tmp_path)
        for spec in specs:
            serial = read_csv(_run_dir(smoke.out_dir, spec) / "predictions.csv")
            parallel = read_csv(_run_dir(tmp_path, spec) / "predictions.csv")
            assert [r["index"] for r in parallel] == [r["index"] for r in serial]
            np.testing.assert_allclose(
                [float(r["predicted_um"]) for r in parallel],
                [float(r["predicted_um"]) for r in serial],
                rtol=1e-4,
                atol=1e-4,
            )


def test_runs_made_with_other_settings_are_not_reused(smoke: ReproduceResult) -> None:
    cfg = _config_of(smoke)
    data = smoke.out_dir / "data" / "spring"
    spec = RunSpec("spring", "physics-only", "adaptive", "random", 1.0, 0)
    run_dir = _run_dir(smoke.out_dir, spec)
    same = _train_config(spec, cfg, data, run_dir).to_dict()
    assert _run_state(run_dir, same) == "done"
    for change in ({"epochs": 2}, {"image_size": 48}, {"lr": 1e-2}):
        other = _train_config(spec, dataclasses.replace(cfg, **change), data, run_dir)
        assert _run_state(run_dir, other.to_dict()) == "stale", change
    elsewhere = _train_config(spec, cfg, smoke.out_dir / "data" / "other", run_dir)
    assert _run_state(run_dir, elsewhere.to_dict()) == "stale"


def test_invocations_are_logged(smoke: ReproduceResult) -> None:
    lines = (smoke.out_dir / "invocations.jsonl").read_text().splitlines()
    first = json.loads(lines[0])
    assert first["trained"] == len(smoke.runs) and first["skipped"] == 0
    assert first["command"] == "microdepth reproduce --preset smoke"
    assert 0 < first["seconds"] and first["cpu_seconds"] > 0


def test_command_line_options_reach_the_config() -> None:
    from microdepth.cli import build_parser
    from microdepth.cli._reproduce import _command_line, config_from_args

    argv = [
        "reproduce", "--preset", "quick", "--epochs", "20", "--robots", "cross4",
        "--methods", "resnet18", "physics-resnet18", "--splits", "blocked",
        "--studies", "table", "datasize", "--seeds", "3", "4", "--jobs", "1",
    ]  # fmt: skip
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    assert cfg.epochs == 20 and cfg.robots == ("cross4",) and cfg.jobs == 1
    assert cfg.methods == ("resnet18", "physics-resnet18")
    assert cfg.splits == cfg.datasize_splits == ("blocked",)
    assert cfg.ablation_grids == () and cfg.datasize_methods == ("physics-resnet50", "resnet50")
    assert cfg.seeds == cfg.datasize_seeds == (3, 4)
    assert cfg.image_size == 48  # the preset's, not overridden
    # the command quoted in the report parses back to the same config
    again = build_parser().parse_args(_command_line(args).split()[1:])
    assert config_from_args(again) == cfg


def _config_of(result: ReproduceResult) -> ReproduceConfig:
    cfg = ReproduceConfig(**json.loads((result.out_dir / "config.json").read_text()))
    return _from_json(cfg)


def _from_json(cfg: ReproduceConfig) -> ReproduceConfig:
    """Tuples come back from JSON as lists: restore them."""
    fixed = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if isinstance(v, list):
            fixed[f.name] = tuple(v)
        elif isinstance(v, dict):
            fixed[f.name] = {k: tuple(x) if isinstance(x, list) else x for k, x in v.items()}
    return dataclasses.replace(cfg, **fixed)


def test_run_demo_writes_features_overlays_and_report(
    smoke: ReproduceResult, tmp_path: Path
) -> None:
    # the smoke run's simulated robot as the demo's data, so nothing is simulated twice
    small = ReproduceConfig.preset_config(
        "smoke",
        data=(str(smoke.out_dir / "data" / "spring"),),
        methods=("physics-only",),
        splits=("random",),
        ablation_grids=(),
        datasize_methods=(),
        progress=False,
    )
    result = run_demo(tmp_path / "demo", progress=False, experiment=small)
    features = read_csv(result.files["features"])
    assert len(features) == 6 and len(features[0]) == 1 + 52 * 6
    overlays = sorted((tmp_path / "demo" / "overlays").glob("*.png"))
    assert len(overlays) == 6
    assert result.files["report"].is_file()
    table = read_csv(tmp_path / "demo" / "reproduce" / "table1.csv")
    assert [(r["robot"], r["method"]) for r in table] == [("spring", "physics-only")]
    assert result.files["pred_vs_true_random"].is_file()
