"""Tests for microdepth.experiments: a tiny end-to-end reproduction and the demo.

One module-scoped reproduction with the ``smoke`` preset (one simulated
robot, the physics branch alone and fused with the small CNN, one seed,
32 px, one epoch) is shared by the tests; each checks that what the report
says follows from what was saved.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from microdepth._errors import ConfigError
from microdepth.experiments import (
    STUDIES,
    DemoSettings,
    ReproduceConfig,
    ReproduceResult,
    RunSpec,
    Study,
    StudyContext,
    plan_runs,
    reproduce,
    run_demo,
)
from microdepth.experiments.config import RUN_FIELDS
from microdepth.experiments.diagnostics import PROBE_PENALTIES, ridge_fit
from microdepth.experiments.plan import resolve_weights, run_dir, run_state, train_config
from microdepth.experiments.runner import Predictions, RunRecord, train_all
from microdepth.experiments.summary import per_seed, summarise
from microdepth.io import write_csv
from microdepth.report.records import BOUND_COLUMNS, Claim
from microdepth.samples import real_frame_paths
from microdepth.train import TrainConfig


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
            ablation={"grids": ("adaptive", "uniform:2")},
            datasize={"fractions": (1.0, 0.5)},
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
            ablation={"grids": ()},
            datasize={"methods": ()},
        )
        plan = plan_runs(cfg, ["a", "b"])
        cnn = [s for s in plan if s.method == "cnn"]
        big = [s for s in plan if s.method == "resnet50"]
        assert len(cnn) == 2 * 2 * 3  # robots x splits x seeds
        assert {s.robot for s in big} == {"a"} and {s.seed for s in big} == {0}

    def test_a_new_study_adds_its_runs_in_registry_order(self) -> None:
        cfg = ReproduceConfig.preset_config(
            "smoke",
            methods=("physics-only",),
            splits=("random",),
            ablation={"grids": ()},
            datasize={"methods": ()},
        )
        own = RunSpec("b", "cnn", "adaptive", "random", 0.5, 7)
        shared = RunSpec("a", "physics-only", "adaptive", "random", 1.0, 0)
        extra = Study("extra", runs=lambda cfg, robots: [own, shared])
        plan = plan_runs(cfg, ["a", "b"], (*STUDIES, extra))
        assert plan[own] == {"extra"} and plan[shared] == {"table", "extra"}
        assert list(plan)[-1] == own  # Table I's runs first
        assert own not in plan_runs(cfg, ["a", "b"])

    def test_bad_options_are_named(self) -> None:
        with pytest.raises(ConfigError, match="unknown preset"):
            ReproduceConfig.preset_config("fastest")
        with pytest.raises(ConfigError, match="unknown reproduce option"):
            ReproduceConfig.preset_config("smoke", epoch=3)
        with pytest.raises(ConfigError, match="split must be"):
            ReproduceConfig.preset_config("smoke", splits=("shuffled",))
        with pytest.raises(ConfigError, match="unknown model"):
            ReproduceConfig.preset_config("smoke", methods=("resnet51",))


class TestConfig:
    def test_presets_build_the_recipe(self) -> None:
        quick = ReproduceConfig.preset_config("quick")
        paper = ReproduceConfig.preset_config("paper")
        assert isinstance(quick.recipe, TrainConfig)
        assert (quick.recipe.image_size, quick.recipe.epochs) == (48, 4)
        assert quick.recipe.fractions == (0.7, 0.15, 0.15)
        assert (paper.recipe.image_size, paper.recipe.epochs) == (224, 20)
        assert paper.recipe.weights == "imagenet-if-available"
        assert paper.ablation.splits == paper.datasize.splits == ("random", "blocked")
        # a fresh config per call: changing one does not change the preset
        quick.method_seeds["cnn"] = (0,)
        assert ReproduceConfig.preset_config("quick").method_seeds == {}

    def test_overrides_go_into_the_recipe_and_the_named_settings(self) -> None:
        cfg = ReproduceConfig.preset_config(
            "smoke", epochs=3, lr=0.01, device="cpu", ablation={"grids": ["adaptive"]}
        )
        assert (cfg.recipe.epochs, cfg.recipe.lr, cfg.recipe.device) == (3, 0.01, "cpu")
        assert cfg.recipe.image_size == 32  # the preset's
        assert cfg.ablation.grids == ("adaptive",)  # a list becomes a tuple
        assert cfg.ablation.model == "physics-only"  # not named: the preset's
        again = ReproduceConfig.preset_config("smoke", recipe={"epochs": 3})
        assert again.recipe == dataclasses.replace(
            ReproduceConfig.preset_config("smoke").recipe, epochs=3
        )

    def test_per_run_settings_are_refused(self) -> None:
        with pytest.raises(ConfigError, match="set for each run"):
            ReproduceConfig.preset_config("smoke", seed=3)
        with pytest.raises(ConfigError, match="set for each run"):
            ReproduceConfig.preset_config("smoke", recipe={"model": "cnn"})
        with pytest.raises(ConfigError, match="unknown ablation option"):
            ReproduceConfig.preset_config("smoke", ablation={"grid": ()})
        with pytest.raises(ConfigError, match="epochs must be at least 1"):
            ReproduceConfig.preset_config("smoke", epochs=0)

    @pytest.mark.parametrize("preset", ["paper", "quick", "demo", "smoke"])
    def test_config_json_round_trip(self, preset: str) -> None:
        cfg = ReproduceConfig.preset_config(preset, method_seeds={"cnn": (0, 1)})
        saved = json.loads(json.dumps(cfg.to_dict()))
        assert not set(saved["recipe"]) & set(RUN_FIELDS)
        assert ReproduceConfig.from_dict(saved) == cfg


class TestRunConfig:
    def test_a_run_is_the_recipe_with_its_own_fields(self, tmp_path: Path) -> None:
        cfg = ReproduceConfig.preset_config("smoke", lr=0.005, progress=False)
        spec = RunSpec("spring", "physics-cnn", "uniform:4", "blocked", 0.5, 7)
        assert spec.name == "physics-cnn_uniform4_blocked_f050_s7"
        assert RunSpec("a", "cnn", "adaptive", "random", 1.0, 0).name == "cnn_random_f100_s0"
        folder = run_dir(tmp_path, spec)
        assert folder == tmp_path / "runs" / "spring" / spec.name
        tcfg = train_config(spec, cfg, tmp_path / "data", folder)
        assert (tcfg.model, tcfg.grid, tcfg.split, tcfg.fraction, tcfg.seed) == (
            "physics-cnn", "uniform:4", "blocked", 0.5, 7,
        )  # fmt: skip
        assert (tcfg.out, tcfg.data) == (str(folder), str(tmp_path / "data"))
        assert (tcfg.lr, tcfg.image_size, tcfg.batch_size) == (0.005, 32, 8)
        assert tcfg.progress is False and tcfg.resume is True

    def test_imagenet_if_available_has_no_weights_for_the_small_models(self) -> None:
        for method in ("cnn", "physics-cnn", "physics-only"):
            assert resolve_weights("imagenet-if-available", method) == "none"
        assert resolve_weights("none", "resnet18") == "none"
        assert resolve_weights("weights.safetensors", "cnn") == "weights.safetensors"


class TestReuseRule:
    """A finished run is reused only with the same identity and the same epochs."""

    @staticmethod
    def _finished_run(folder: Path, tcfg: TrainConfig, *, finished: bool = True) -> None:
        folder.mkdir(parents=True)
        record = {"config": tcfg.to_dict(), "finished": finished}
        (folder / "run.json").write_text(json.dumps(record))
        (folder / "predictions.csv").write_text("index,file,scan,true_um,predicted_um\n")

    def _wanted(self, tmp_path: Path, **change: object) -> TrainConfig:
        cfg = ReproduceConfig.preset_config("smoke")
        spec = RunSpec("spring", "physics-only", "adaptive", "random", 1.0, 0)
        recipe = dataclasses.replace(cfg.recipe, **change)
        folder = run_dir(tmp_path, spec)
        return train_config(spec, dataclasses.replace(cfg, recipe=recipe), tmp_path, folder)

    def test_same_identity_and_epochs_is_reused(self, tmp_path: Path) -> None:
        wanted = self._wanted(tmp_path)
        folder = Path(wanted.out)
        assert run_state(folder, wanted) == "todo"  # nothing there yet
        self._finished_run(folder, wanted)
        assert run_state(folder, wanted) == "done"
        # settings outside the identity do not matter
        for change in ({"device": "cpu"}, {"num_workers": 2}):
            assert run_state(folder, self._wanted(tmp_path, **change)) == "done", change

    def test_other_settings_make_the_run_stale(self, tmp_path: Path) -> None:
        wanted = self._wanted(tmp_path)
        folder = Path(wanted.out)
        self._finished_run(folder, wanted)
        for change in ({"lr": 0.01}, {"weight_decay": 1e-4}, {"epochs": 2}, {"image_size": 48}):
            assert run_state(folder, self._wanted(tmp_path, **change)) == "stale", change

    def test_unfinished_run_is_resumed(self, tmp_path: Path) -> None:
        wanted = self._wanted(tmp_path)
        folder = Path(wanted.out)
        self._finished_run(folder, wanted, finished=False)
        assert run_state(folder, wanted) == "todo"
        (folder / "run.json").write_text(json.dumps({"config": wanted.to_dict(), "finished": True}))
        (folder / "predictions.csv").unlink()
        assert run_state(folder, wanted) == "todo"  # predictions still to be written
        (folder / "run.json").write_text("{not json")
        assert run_state(folder, wanted) == "todo"


def _record(seed: int, mse: float, r2: float, **fields: object) -> RunRecord:
    empty = np.zeros(0)
    base: dict[str, object] = dict(
        robot="spring", method="cnn", grid="", split="random", fraction=1.0, seed=seed,
        n_train=10, n_val=3, n_test=3, mse=mse, r2=r2, rmse=mse**0.5, mae=0.0, bias=0.0,
        best_epoch=1, train_seconds=1.0, weights="none", studies="table", run=f"cnn_s{seed}",
        predictions=Predictions(empty, empty, empty, empty, empty),
    )  # fmt: skip
    return RunRecord(**{**base, **fields})


def test_summaries_are_mean_and_sample_sd_over_the_seeds() -> None:
    records = [
        _record(0, 1.0, 0.5),
        _record(1, 3.0, 0.7),
        _record(2, float("nan"), float("nan")),  # a failed score is left out
        _record(0, 8.0, 0.1, method="resnet18"),
    ]
    cnn, resnet = summarise(records, ("robot", "split", "method"))
    assert (cnn.method, cnn.n_seeds, cnn.seeds) == ("cnn", 2, "0 1 2")
    assert cnn.mse_mean == pytest.approx(2.0) and cnn.mse_std == pytest.approx(2**0.5)
    assert cnn.r2_mean == pytest.approx(0.6) and cnn.r2_std == pytest.approx(0.02**0.5)
    assert (resnet.n_seeds, resnet.mse_mean, resnet.mse_std) == (1, 8.0, 0.0)
    assert per_seed(records, method="cnn", split="random")[1] == 3.0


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

        blocked = [r for r in smoke.runs if r.split == "blocked"]
        assert blocked
        for rec in blocked:
            folder = smoke.out_dir / "runs" / rec.robot / rec.run
            record = json.loads((folder / "run.json").read_text())
            index = read_dataset(record["data"])
            sides = [set(index.scan[np.asarray(record["split"][s], int)]) for s in
                     ("train", "val", "test")]  # fmt: skip
            assert all(sides)
            assert not (sides[0] & sides[1] or sides[0] & sides[2] or sides[1] & sides[2])
            # and the saved predictions are of test-scan frames only
            assert set(rec.predictions.scan.tolist()) <= sides[2]

    def test_params_column_is_the_models_parameter_count(self, smoke: ReproduceResult) -> None:
        from microdepth import _checkpoint as ckpt
        from microdepth.cost import count_parameters

        table = read_csv(smoke.out_dir / "table1.csv")
        for method in ("physics-cnn", "physics-only"):
            rec = next(r for r in smoke.runs if r.method == method)
            model, _ = ckpt.load_model(smoke.out_dir / "runs" / rec.robot / rec.run)
            for row in (r for r in table if r["method"] == method):
                assert float(row["params_m"]) * 1e6 == pytest.approx(count_parameters(model))

    def test_ablation_and_datasize_rows(self, smoke: ReproduceResult) -> None:
        abl = read_csv(smoke.out_dir / "ablation.csv")
        assert sorted(r["grid"] for r in abl) == ["adaptive", "uniform:2"]
        ds = read_csv(smoke.out_dir / "datasize.csv")
        n_train = {float(r["fraction"]): int(r["n_train"]) for r in ds}
        assert n_train[0.5] == pytest.approx(n_train[1.0] / 2, abs=1)
        assert {c.split for c in smoke.claims} <= {"random", "blocked"}
        # the grid claim, seed by seed, from the saved runs
        runs = [r for r in read_csv(smoke.out_dir / "runs.csv") if "ablation" in r["studies"]]
        mse = {r["grid"]: float(r["mse"]) for r in runs if r["split"] == "random"}
        claim = next(c for c in smoke.claims if c.claim.startswith("adaptive grid"))
        assert claim.seeds == f"{int(mse['adaptive'] < mse['uniform:2'])} of 1"
        assert claim.holds == (mse["adaptive"] < mse["uniform:2"])

    def test_bound_rows_follow_from_saved_predictions(self, smoke: ReproduceResult) -> None:
        path = smoke.out_dir / "bound.csv"
        with open(path, newline="") as fh:
            assert tuple(next(csv.reader(fh))) == BOUND_COLUMNS
        rows = read_csv(path)
        assert len(rows) == 2 * 2 * 5  # methods x splits x bands, one robot
        preds = read_csv(smoke.out_dir / "predictions.csv")
        runs = {r["run"] for r in read_csv(smoke.out_dir / "runs.csv") if "table" in r["studies"]}
        bound_of_band: dict[str, float] = {}
        for row in rows:
            mine = [p for p in preds if p["run"] in runs and p["method"] == row["method"]
                    and p["split"] == row["split"]]  # fmt: skip
            t = np.array([float(p["true_um"]) for p in mine])
            e = np.array([float(p["predicted_um"]) for p in mine]) - t
            lo, hi = float(row["lo_um"]), float(row["hi_um"])
            inside = (t >= lo - 1e-6) & (t < hi - 1e-6)
            if int(row["n"]) != inside.sum():  # the last band is closed
                inside = (t >= lo - 1e-6) & (t <= hi + 1e-6)
            assert int(row["n"]) == inside.sum()
            bound = float(row["bound_full_um"])
            assert 0 < float(row["bound_known_um"]) <= bound < 0.1
            # one bound per band, whichever cell it sits beside
            assert bound_of_band.setdefault(row["lo_um"], bound) == bound
            if inside.any():
                rmse = float(np.sqrt(np.mean(e[inside] ** 2)))
                assert float(row["rmse_um"]) == pytest.approx(rmse, rel=1e-6)
                assert float(row["ratio"]) == pytest.approx(rmse / bound, rel=1e-6)
                assert rmse >= bound  # no estimator beats the bound
        assert (smoke.out_dir / "figures" / "bound.png").stat().st_size > 1000
        report = smoke.report.read_text()
        assert "## Against the physical limit" in report and "figures/bound.png" in report
        assert "bound computed for this dataset's simulated setup" in report

    def test_rerun_skips_finished_runs(self, smoke: ReproduceResult) -> None:
        again = reproduce(_config_of(smoke))
        assert again.trained == 0 and again.skipped == len(smoke.runs)
        before = read_csv(smoke.out_dir / "runs.csv")
        assert [r["mse"] for r in before] == [f"{r.mse:.9g}" for r in again.runs]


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
        w, b, alpha = ridge_fit(x[:300], y[:300], x[300:], y[300:])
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
        train_all(cfg, specs, datasets, tmp_path)
        for spec in specs:
            serial = read_csv(run_dir(smoke.out_dir, spec) / "predictions.csv")
            parallel = read_csv(run_dir(tmp_path, spec) / "predictions.csv")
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
    folder = run_dir(smoke.out_dir, spec)
    same = train_config(spec, cfg, data, folder)
    assert run_state(folder, same) == "done"
    for change in ({"epochs": 2}, {"image_size": 48}, {"lr": 1e-2}):
        recipe = dataclasses.replace(cfg.recipe, **change)
        other = train_config(spec, dataclasses.replace(cfg, recipe=recipe), data, folder)
        assert run_state(folder, other) == "stale", change
    elsewhere = train_config(spec, cfg, smoke.out_dir / "data" / "other", folder)
    assert run_state(folder, elsewhere) == "stale"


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
    assert cfg.recipe.epochs == 20 and cfg.robots == ("cross4",) and cfg.jobs == 1
    assert cfg.methods == ("resnet18", "physics-resnet18")
    assert cfg.splits == cfg.datasize.splits == ("blocked",)
    assert cfg.ablation.grids == () and cfg.datasize.methods == ("physics-resnet50", "resnet50")
    assert cfg.seeds == cfg.datasize.seeds == (3, 4)
    assert cfg.recipe.image_size == 48  # the preset's, not overridden
    # the command quoted in the report parses back to the same config
    again = build_parser().parse_args(_command_line(args).split()[1:])
    assert config_from_args(again) == cfg


def _config_of(result: ReproduceResult) -> ReproduceConfig:
    return ReproduceConfig.from_dict(json.loads((result.out_dir / "config.json").read_text()))


def test_run_demo_trains_measures_held_out_frames_and_predicts_the_real_ones(
    tmp_path: Path,
) -> None:
    small = DemoSettings(n_train=40, n_heldout=12, frames_per_scan=4, image_size=32, epochs=2)
    threads = torch.get_num_threads()
    try:
        result = run_demo(tmp_path / "demo", progress=False, settings=small, threads=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    # the budget is the epochs (a count, whatever the machine's load), not a time
    run = json.loads((tmp_path / "demo" / "train" / "run.json").read_text())
    assert (run["config"]["epochs"], run["config"]["time_limit_min"]) == (2, None)
    assert [h["epoch"] for h in run["history"]] == [1, 2] and run["threads"] == 1
    features = read_csv(result.files["features"])
    assert len(features) == 6 and len(features[0]) == 1 + 52 * 6
    assert len(sorted((tmp_path / "demo" / "overlays").glob("*.png"))) == 6
    assert result.files["pred_vs_true"].is_file()
    evaluation = json.loads((tmp_path / "demo" / "heldout" / "evaluation.json").read_text())
    assert evaluation["n"] == 12 and evaluation["r2"] == pytest.approx(result.heldout_r2)
    # the held-out scans are other poses: none of their frames is a training frame
    train_files = {p.read_bytes() for p in (tmp_path / "demo" / "data" / "train").glob("*.png")}
    held = list((tmp_path / "demo" / "data" / "heldout").glob("*.png"))
    assert len(held) == 12 and not any(p.read_bytes() in train_files for p in held)
    real = read_csv(result.files["real_depths"])
    assert [Path(r["file"]).name for r in real] == [p.name for p in real_frame_paths()]
    assert all(np.isfinite(float(r["depth_um"])) for r in real)


def test_a_new_study_is_one_record(smoke: ReproduceResult, monkeypatch: pytest.MonkeyPatch) -> None:
    """A study added to the registry gets the finished runs, writes its table and section."""

    def rows(ctx: StudyContext) -> list[tuple[str, float]]:
        return [(r.run, r.mse) for r in ctx.runs if r.split == "random"]

    def claim(ctx: StudyContext, found: list[tuple[str, float]], split: str) -> Claim:
        n = str(len(found))
        return Claim("extra", "-", split, n, True, True, n, n)

    extra = Study(
        "extra",
        rows=rows,
        table=lambda ctx, found: {"extra": write_csv(ctx.out / "extra.csv", ("run", "mse"), found)},
        section=lambda ctx, found: ["## Extra", "", f"{len(found)} runs, {len(ctx.claims)}", ""],
        claim=claim,
    )
    # the module, not the function the package exports under the same name
    reproduce_module = importlib.import_module("microdepth.experiments.reproduce")
    monkeypatch.setattr(reproduce_module, "STUDIES", (*STUDIES, extra))
    again = reproduce(_config_of(smoke))
    random_runs = [r for r in again.runs if r.split == "random"]
    assert again.trained == 0 and again.rows["extra"] == [(r.run, r.mse) for r in random_runs]
    written = read_csv(again.files["extra"])
    assert [r["run"] for r in written] == [name for name, _ in again.rows["extra"]]
    mse = [float(r["mse"]) for r in written]
    np.testing.assert_allclose(mse, [m for _, m in again.rows["extra"]], rtol=1e-6)
    assert [c.observed for c in again.claims if c.claim == "extra"] == [str(len(random_runs))] * 2
    report = again.report.read_text()
    n_claims = len(again.claims)
    assert f"## Extra\n\n{len(random_runs)} runs, {n_claims}\n" in report
    assert report.index("## Grids") < report.index("## Extra") < report.index("## Files")
