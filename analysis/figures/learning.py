"""Learning curves: success rate and episode return vs env step, mean ± sd over seeds, from train_log."""

from __future__ import annotations

import duckdb
import matplotlib
import matplotlib.ticker
import numpy as np

from pgsim.analysis.aggregates import query_rows
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.figures.base import (
    FigureResult,
    figure_budget,
    labelled,
    mean_sd,
    method_color,
    panel_grid,
    shown_study,
)
from pgsim.analysis.formatting import of_study
from pgsim.analysis.vocabulary import (
    method_order,
)
from pgsim.analysis.vocabulary import short_label as label

# -- learning curves ---------------------------------------------------------------------------------------------
LEARNING_SQL = """
SELECT task, method, step, study, cell_id, seed, success_rate, episode_return
FROM train_log
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR step <= $budget)
ORDER BY task, method, step, study, seed, cell_id, iteration
"""


def learning_curves(con: duckdb.DuckDBPyConnection, study: str | None = None,
                    budget: int | None = None) -> FigureResult:
    """Training curves from `train_log`: success rate and episode return vs env step up to the figure's budget,
    mean ± sd over seeds.

    data[task][method] = {"step", "seeds", "success", "success_sd", "episode_return", "episode_return_sd"} arrays.
    """
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    rows = query_rows(con, LEARNING_SQL, {"study": study, "budget": budget})
    if not rows:
        up_to = f" up to {budget:,} steps" if budget is not None else ""
        raise MissingEvidence(f"learning curves need train_log rows{of_study(study)}{up_to}; the store has none — "
                              "run the study's train cells")
    per_step: dict[tuple[str, str, int], list[dict]] = {}
    for row in rows:
        per_step.setdefault((row["task"], row["method"], row["step"]), []).append(row)
    collected: dict[str, dict[str, dict[str, list[float]]]] = {}
    for (task, method, step), seeds in per_step.items():  # rows came sorted by step
        columns = collected.setdefault(task, {}).setdefault(method, {})
        columns.setdefault("step", []).append(step)
        columns.setdefault("seeds", []).append(len(seeds))
        for key, source in (("success", "success_rate"), ("episode_return", "episode_return")):
            step_mean, step_sd, _ = mean_sd([np.nan if s[source] is None else s[source] for s in seeds])
            columns.setdefault(key, []).append(step_mean)
            columns.setdefault(f"{key}_sd", []).append(step_sd)
    data: dict[str, dict[str, dict[str, np.ndarray]]] = {
        task: {method: {key: np.asarray(values) for key, values in lists.items()} for method, lists in methods.items()}
        for task, methods in collected.items()}
    tasks = sorted(data)
    figure, axes = panel_grid(len(tasks), rows=2, height=3.0)
    for column, task in enumerate(tasks):
        for row_index, (key, name) in enumerate((("success", "training success rate"),
                                                  ("episode_return", "episode return"))):
            axis = axes[row_index, column]
            for method in method_order(data[task]):
                series = data[task][method]
                mean, sd = series[key], np.nan_to_num(series[f"{key}_sd"])
                axis.plot(series["step"], mean, color=method_color(method), label=label(method), linewidth=1.3,
                          marker="o" if len(mean) <= 3 else None)  # a lone point needs a marker to be seen
                axis.fill_between(series["step"], mean - sd, mean + sd, color=method_color(method), alpha=0.15,
                                  linewidth=0)
            axis.set(title=task if row_index == 0 else None, xlabel="env steps (thousands)", ylabel=f"{name} (± sd)")
            axis.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda steps, _: f"{steps / 1000:g}"))
            if row_index == 0:
                axis.legend(fontsize=7, ncols=2)
    return labelled(FigureResult("learning_curves", "Learning curves (mean ± sd over seeds)", figure, data), study,
                     budget)
