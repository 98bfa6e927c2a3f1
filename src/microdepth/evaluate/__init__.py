"""Evaluation: accuracy of a checkpoint on a dataset, against the physical limit, and its cost.

`evaluate` runs a checkpoint over its run's test split or over a whole
dataset and reports the accuracy and uncertainty metrics of
`microdepth.metrics` (overall and per depth band) and optionally the
model's cost (`microdepth.cost.measure_cost`), as an `EvalResult`, and
writes ``evaluation.json``. Beside the RMSE of each depth band it sets the
Cramer-Rao bound of the same simulated setup
(`microdepth.simulate.dataset_setup`, `microdepth.simulate.setup_bound`):
`compare_to_bound` and `against_bound` make the `BandBound` rows; the
reproduction report uses the same. This package returns data only: the
figures (predicted vs true, residual vs depth, RMSE against the bound) are
`microdepth.report.evaluation_figures`.

Modules: `_run` (`evaluate`, `EvalResult`, the refinement against a
reference) over `_bound` (the bound per depth band).
"""

from microdepth.evaluate._bound import (
    BAND_BOUND_COLUMNS,
    BOUND_DEPTHS,
    BandBound,
    BoundComparison,
    against_bound,
    band_edges,
    bound_grid,
    compare_to_bound,
    format_ratio,
    input_bound,
)
from microdepth.evaluate._run import EvalResult, RefinedDepths, evaluate, refine_depths

__all__ = [
    "BAND_BOUND_COLUMNS",
    "BOUND_DEPTHS",
    "BandBound",
    "BoundComparison",
    "EvalResult",
    "RefinedDepths",
    "against_bound",
    "band_edges",
    "bound_grid",
    "compare_to_bound",
    "evaluate",
    "format_ratio",
    "input_bound",
    "refine_depths",
]
