"""Experiments: the paper's Table I, grid ablation and data-size study, diagnostics, the demo.

`reproduce` takes a `ReproduceConfig` (built from a preset,
`ReproduceConfig.preset_config`) and runs, on three simulated robots or on
the user's own recordings:

1. **Table I** (`table1`): every method of ``methods`` on every robot, for
   each split (``random``, the OTMR protocol, and ``blocked``, whole scans on
   one side) and each seed; MSE and R^2 on the test split (mean and spread
   over the seeds), parameters, GFLOPs and throughput (`cost_table`).
2. **Grid ablation** (`ablation`, Fig. 5): the ablation model on the first
   robot with the uniform 2x2, 4x4, 6x6, 8x8 grids and the adaptive grid.
3. **Training-data size** (`datasize`, Fig. 6): the fused model and its plain
   backbone on the first robot, trained on nested 100/80/60/40/20 % subsets
   of the training split (same validation and test frames).
4. **Diagnostics** (`diagnostics`): how each of the six focus measures varies
   with depth z and with |z|, a linear probe of the physics features, and the
   fused models' physics features knocked out.
5. **Against the physical limit** (`bound`): each Table I cell's test RMSE
   per depth band beside the Cramer-Rao bound of its robot's simulated setup.

6. **Grids** (`grids`, Fig. 4): the uniform and adaptive grids drawn on real
   and simulated frames.

Each study is one `Study` record (`study`): its runs, rows, tables,
figures, claim and report section; `studies.STUDIES` lists them once, in
the order of the report's sections, so a new study is one module and one
line there. The modules, in the order a reproduction uses them: `config`
(the config and presets), `datasets` (the robots' data), `studies`
(`plan_runs`: every study's runs, each once), `plan` (the runs' configs and
the reuse rule), `runner` (training them, in a process pool with ``jobs``),
the study modules above, `reproduce` (runs the studies and writes the
report; its text is `microdepth.report.text`) and `demo`.

Every training run is one `microdepth.train.train` call with its own run
folder under ``<out>/runs``; its test predictions are written next to it
(``predictions.csv``) by `microdepth.evaluate.evaluate`. A finished run made
with the same settings is not trained again, and an interrupted one resumes
after its last finished epoch, so running the same command again continues
where it stopped. Runs shared by several studies are trained once.

The outputs (``<out>``): ``report.md``; ``table1.csv``, ``ablation.csv``,
``datasize.csv``, ``runs.csv`` (one row per run), ``predictions.csv`` (every
test prediction of every run), ``cost.csv``, ``focus_correlation.csv``,
``physics_probe.csv``, ``fusion_knockout.csv``, ``bound.csv``; figures under ``figures/``;
``config.json``; ``invocations.jsonl``.
"""

from microdepth.experiments.config import PRESETS, ReproduceConfig
from microdepth.experiments.demo import DemoResult, DemoSettings, run_demo
from microdepth.experiments.plan import RunSpec
from microdepth.experiments.reproduce import ReproduceResult, reproduce
from microdepth.experiments.runner import RunRecord
from microdepth.experiments.studies import STUDIES, plan_runs
from microdepth.experiments.study import Study, StudyContext

__all__ = [
    "PRESETS",
    "STUDIES",
    "DemoResult",
    "DemoSettings",
    "ReproduceConfig",
    "ReproduceResult",
    "RunRecord",
    "RunSpec",
    "Study",
    "StudyContext",
    "plan_runs",
    "reproduce",
    "run_demo",
]
