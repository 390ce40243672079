"""The replay figures: toy rollout trajectories (Fig. 2), the strict-replay heatmap (Fig. 4) and the best
baseline under true dynamics (Fig. 5)."""

from __future__ import annotations

from typing import Any

import duckdb
import numpy as np

from pgsim.analysis.aggregates import query_rows
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.figures.base import (
    GOAL_BANDS,
    TOY_TASK,
    FigureResult,
    family_seed_success,
    figure_budget,
    labelled,
    mean_sd,
    method_color,
    panel_grid,
    shown_study,
    success_heatmap,
    view_names,
)
from pgsim.analysis.formatting import at_budget, of_study
from pgsim.analysis.vocabulary import (
    FAMILY_LABELS,
    ORIGINAL_NON_PG,
    STRICT_FAMILIES,
    STRICT_SHIFT_FAMILIES,
    TRUE_DYNAMICS_FAMILIES,
    method_order,
)
from pgsim.analysis.vocabulary import short_label as label

# -- Fig. 2 ------------------------------------------------------------------------------------------------------
TRAJECTORY_SQL = """
SELECT task, method, seed, budget, variant, episode, list(step ORDER BY step) AS steps,
       list(position ORDER BY step) AS position, list(in_goal ORDER BY step) AS in_goal
FROM trajectories
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget) AND family = $family
GROUP BY task, method, study, cell_id, seed, budget, variant, episode
ORDER BY task, method, seed, budget, variant, episode
"""


def toy_trajectories(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None, *,
                     family: str = "nominal", episodes_per_method: int = 3) -> FigureResult:
    """Fig. 2: position vs step for the first replayed episodes of each method (the toy task when present).

    data[task][method] = list of {"seed", "budget", "variant", "episode", "steps", "position", "in_goal"}.
    """
    if "trajectories" not in view_names(con):
        raise MissingEvidence("Fig. 2 needs the trajectories table; the store has none — enable "
                              "`replay.trajectories` in the study spec and rerun its replay cells")
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    rows = query_rows(con, TRAJECTORY_SQL, {"study": study, "budget": budget, "family": family})
    if not rows:
        raise MissingEvidence(f"Fig. 2 needs {family}-family trajectory rows{of_study(study)}{at_budget(budget)}; "
                              "the store has none — enable `replay.trajectories` in the study spec and rerun its "
                              "replay cells")
    tasks = sorted({row["task"] for row in rows})
    if TOY_TASK in tasks:
        tasks = [TOY_TASK]  # the figure is the toy's exploit; ManiSkill trajectories only when there is no toy
    data: dict[str, dict[str, list]] = {}
    for row in rows:
        if row["task"] in tasks:
            episodes = data.setdefault(row["task"], {}).setdefault(row["method"], [])
            if len(episodes) < episodes_per_method:
                episodes.append({key: np.asarray(value) if isinstance(value, list) else value
                                 for key, value in row.items() if key not in ("task", "method")})
    figure, axes = panel_grid(len(tasks), width=6.0, height=3.8)
    for axis, task in zip(axes[0], tasks):
        band = GOAL_BANDS.get(task)
        if band:
            axis.axhspan(*band, color="#2ca02c", alpha=0.12, label="goal band (target: hold it)")
            axis.axhline(band[0], color="#2ca02c", linestyle="--", linewidth=1, label="success line (source event)")
        for method in method_order(data[task]):
            for index, episode in enumerate(data[task][method]):
                axis.plot(episode["steps"], episode["position"], color=method_color(method), linewidth=1.4,
                          alpha=0.85, label=label(method) if index == 0 else None)
                if not band:
                    inside = episode["in_goal"].astype(bool)
                    axis.plot(episode["steps"][inside], episode["position"][inside], "o", markersize=2.5,
                              color=method_color(method))
        axis.set(title=f"{task} ({family} replay)", xlabel="step",
                 ylabel="position" if band else "object-to-goal distance (dots: in goal)")
        axis.legend(fontsize=7, loc="best")
    return labelled(FigureResult("fig2_trajectories", "Fig. 2. Rollout trajectories: a high-impulse shortcut "
                                  "crosses the success line but does not hold the goal", figure, data), study, budget)


# -- Fig. 4 ------------------------------------------------------------------------------------------------------
def strict_replay_heatmap(con: duckdb.DuckDBPyConnection, study: str | None = None,
                          budget: int | None = None) -> FigureResult:
    """Fig. 4: source (event) success % per method x strict replay family, mean over seeds of the per-seed
    family success (variants weighted equally), per task at the figure's budget.

    data[task] = {"budget", "methods": [...], "families": [...], "success": (methods, families) array, nan where
    a method lacks the family}.
    """
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    rows = family_seed_success(con, STRICT_FAMILIES, study, budget)
    by_task: dict[str, dict] = {}
    for row in rows:
        entry = by_task.setdefault(row["task"], {"budget": row["budget"], "cells": {}})
        entry["cells"].setdefault((row["method"], row["family"]), []).append(row["success"])
    data: dict[str, dict[str, Any]] = {}
    for task, info in by_task.items():
        families = [f for f in STRICT_FAMILIES if any(key[1] == f for key in info["cells"])]
        if families == ["nominal"]:
            continue
        methods = method_order(key[0] for key in info["cells"])
        success = np.full((len(methods), len(families)), np.nan)
        for (method, family), values in info["cells"].items():
            success[methods.index(method), families.index(family)] = 100 * np.mean(values)
        data[task] = {"budget": info["budget"], "methods": methods, "families": families, "success": success}
    if not data:
        raise MissingEvidence(f"Fig. 4 needs strict-replay episodes ({', '.join(STRICT_SHIFT_FAMILIES[:-1])} or "
                              f"{STRICT_SHIFT_FAMILIES[-1]} besides nominal){of_study(study)}{at_budget(budget)}; the "
                              "store has none — add them to `replay.families`")
    tasks = sorted(data)
    figure, axes = panel_grid(len(tasks), width=5.2, height=0.9 + 0.42 * max(len(data[t]["methods"]) for t in tasks))
    for axis, task in zip(axes[0], tasks):
        panel = data[task]
        image = success_heatmap(axis, panel["success"], [FAMILY_LABELS.get(f, f) for f in panel["families"]],
                                [label(m) for m in panel["methods"]], column_fontsize=8)
        axis.set_title(task, fontsize=10)
    figure.colorbar(image, ax=axes[0].tolist(), label="event success %", shrink=0.9)
    return labelled(FigureResult("fig4_strict_replay_heatmap", "Fig. 4. Strict-replay success across methods and "
                                  "replay families (mean over seeds)", figure, data), study, budget)


# -- Fig. 5 ------------------------------------------------------------------------------------------------------
def true_dynamics_baselines(con: duckdb.DuckDBPyConnection, study: str | None = None,
                            budget: int | None = None) -> FigureResult:
    """Fig. 5: PG vs the best non-PG baseline (highest mean of vanilla, smooth, dr) under the true-dynamics
    families, per task; bars are means over seeds, error bars sd.

    data[task][family] = {"pg": (mean, sd, seeds), "baseline": method, "baseline_value": (mean, sd, seeds)}, %.
    """
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    rows = family_seed_success(con, TRUE_DYNAMICS_FAMILIES, study, budget)
    cells: dict[tuple[str, str, str], list[float]] = {}
    for row in rows:
        if row["method"] in ["pg", *ORIGINAL_NON_PG]:
            cells.setdefault((row["task"], row["family"], row["method"]), []).append(100 * row["success"])
    data: dict[str, dict[str, dict]] = {}
    for task in sorted({key[0] for key in cells}):
        for family in TRUE_DYNAMICS_FAMILIES:
            baselines = [(method, mean_sd(cells[task, family, method])) for method in ORIGINAL_NON_PG
                         if (task, family, method) in cells]
            if (task, family, "pg") not in cells or not baselines:
                continue
            best, value = max(baselines, key=lambda item: item[1][0])  # first in paper order on ties
            data.setdefault(task, {})[family] = {"pg": mean_sd(cells[task, family, "pg"]), "baseline": best,
                                                 "baseline_value": value}
    if not data:
        raise MissingEvidence(f"Fig. 5 needs true_friction, restitution or geometry episodes of pg and of at least "
                              f"one of vanilla, smooth, dr{of_study(study)}{at_budget(budget)}; the store has none")
    tasks = sorted(data)
    figure, axes = panel_grid(len(tasks))
    width = 0.38
    for axis, task in zip(axes[0], tasks):
        families = [f for f in TRUE_DYNAMICS_FAMILIES if f in data[task]]
        x = np.arange(len(families))
        pg = [data[task][f]["pg"] for f in families]
        base = [data[task][f]["baseline_value"] for f in families]
        axis.bar(x - width / 2, [v[0] for v in pg], width, yerr=[np.nan_to_num(v[1]) for v in pg], capsize=3,
                 color=method_color("pg"), label="PG")
        axis.bar(x + width / 2, [v[0] for v in base], width, yerr=[np.nan_to_num(v[1]) for v in base], capsize=3,
                 color=[method_color(data[task][f]["baseline"]) for f in families], hatch="//",
                 label="best non-PG (name above bar)")
        for xi, family, value in zip(x, families, base):
            axis.text(xi + width / 2, min(value[0] + 3, 98), label(data[task][family]["baseline"]), ha="center",
                      fontsize=7)
        axis.set_xticks(x, [FAMILY_LABELS[f] for f in families], fontsize=8)
        axis.set(title=task, ylabel="event success % (± sd)", ylim=(0, 105))
        axis.legend(fontsize=7, loc="upper right")
    return labelled(FigureResult("fig5_true_dynamics_baselines", "Fig. 5. PG vs the best non-PG baseline under "
                                  "true-dynamics stress tests", figure, data), study, budget)
