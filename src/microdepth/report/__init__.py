"""Figures and written reports: what people would rather look at than read.

- `microdepth.report.accuracy`: PNG figures of one estimator's accuracy
  (`evaluation_figures`: what ``microdepth evaluate`` draws) and of the
  Cramer-Rao bound (`plot_bound`: what ``microdepth limit`` draws).
- `microdepth.report.figures`: the reproduction's PNG figures (grid
  overlays, prediction panels, metric bars and curves, focus measures
  against depth, test RMSE against the depth bound).
- `microdepth.report.records`: the results the reproduction report shows,
  one frozen dataclass per kind of row (also the rows of its CSV files).
- `microdepth.report.text`: the reproduction report's markdown, one function
  per section, and `markdown_table`.

All of microdepth's matplotlib drawing is in this package; the modules
below it (`microdepth.evaluate`, `microdepth.simulate`) return data only.
"""

from microdepth.report.accuracy import (
    draw_against_bound,
    evaluation_figures,
    plot_against_bound,
    plot_bound,
    plot_predictions,
)
from microdepth.report.figures import (
    grid_overlay_for_file,
    plot_bound_panels,
    plot_focus_vs_depth,
    plot_grid_comparison,
    plot_grid_overlay,
    plot_metric_bars,
    plot_metric_curves,
    plot_prediction_panels,
)
from microdepth.report.text import markdown_table

__all__ = [
    "draw_against_bound",
    "evaluation_figures",
    "grid_overlay_for_file",
    "markdown_table",
    "plot_against_bound",
    "plot_bound",
    "plot_bound_panels",
    "plot_focus_vs_depth",
    "plot_grid_comparison",
    "plot_grid_overlay",
    "plot_metric_bars",
    "plot_metric_curves",
    "plot_prediction_panels",
    "plot_predictions",
]
