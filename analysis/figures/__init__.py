"""The paper's figures from the store: SQL over the DuckDB views -> arrays -> one matplotlib figure each.

Every figure function takes a connection from `pgsim.store.duck.connect` (plus an optional study and budget) and
returns a `FigureResult`: the figure and the arrays it plots (`data`), so a test can recompute them independently. A
figure whose inputs are not in the store raises `MissingEvidence` naming what is missing, never an empty plot.

  2         toy rollout trajectories: position vs step per method, with the goal band      (trajectories)
  3         energy-coefficient sweep: shift average vs lambda, error bars = sd over seeds  (episodes)
  4         strict-replay heatmap: method x replay family source-success %                 (episodes)
  5         best baseline under true dynamics: PG vs the best of vanilla/smooth/dr         (episodes)
  6, 7, 12  the result figures beside the tables (analysis/figures/results.py): evidence dashboard, same-budget
            comparison, DR-tuning comparison                                   (seed_summary, family_success)
  8         success vs effort: source success vs mean effort, Pareto frontier              (episodes)
  9-13      the visual audit (analysis/figures/audit.py): selection score vs shift, bootstrap diagnostic,
            audit gap scatter, saved nominal frames                            (episodes, visual_costs, frames)
  learning  learning curves: success rate and episode return vs step, mean ± sd            (train_log)

Each figure shows one study at one training budget, and says which in its title: `budget` if given, else the
study's largest (`aggregates.largest_budget`, the budget the report draws every section at unless told otherwise),
so a figure shows the checkpoints of the tables beside it. Learning curves run up to that budget.
"""

from __future__ import annotations

from collections.abc import Callable

from pgsim.analysis.figures.audit import AUDIT_FIGURES
from pgsim.analysis.figures.base import (
    EFFORT_METRICS,
    GOAL_BANDS,
    SHOWN_STUDIES_SQL,
    TOY_TASK,
    VARIANT_SQL,
    FigureResult,
    SeveralStudies,
    family_seed_success,
    figure_budget,
    labelled,
    method_color,
    panel_grid,
    selection_label,
    shown_study,
    success_heatmap,
    view_names,
)
from pgsim.analysis.figures.baselines import effort_pareto, energy_sweep, pareto_frontier
from pgsim.analysis.figures.learning import learning_curves
from pgsim.analysis.figures.replay import strict_replay_heatmap, toy_trajectories, true_dynamics_baselines
from pgsim.analysis.figures.results import RESULT_FIGURES

FIGURES: dict[str, Callable[..., FigureResult]] = {
    "2": toy_trajectories, "3": energy_sweep, "4": strict_replay_heatmap, "5": true_dynamics_baselines,
    "6": RESULT_FIGURES["6"], "7": RESULT_FIGURES["7"], "8": effort_pareto, "9": AUDIT_FIGURES["9"],
    "10": AUDIT_FIGURES["10"], "11": AUDIT_FIGURES["11"], "12": RESULT_FIGURES["12"], "13": AUDIT_FIGURES["13"],
    "learning": learning_curves,
}
"""Every figure by its paper number, in paper order; each takes (connection, study=None, budget=None)."""

__all__ = ["AUDIT_FIGURES", "FIGURES", "RESULT_FIGURES", "effort_pareto", "energy_sweep", "learning_curves",
           "pareto_frontier", "strict_replay_heatmap", "toy_trajectories", "true_dynamics_baselines",
           "EFFORT_METRICS",
           "FigureResult",
           "GOAL_BANDS",
           "SHOWN_STUDIES_SQL",
           "SeveralStudies",
           "TOY_TASK",
           "VARIANT_SQL",
           "labelled",
           "panel_grid",
           "family_seed_success",
           "figure_budget",
           "method_color",
           "selection_label",
           "shown_study",
           "success_heatmap",
           "view_names",
]
