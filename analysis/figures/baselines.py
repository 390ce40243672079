"""The cost-baseline figures: the energy-coefficient sweep (Fig. 3) and success vs effort with its Pareto
frontier (Fig. 8)."""

from __future__ import annotations

import duckdb
import matplotlib
import matplotlib.ticker
import numpy as np

from pgsim.analysis.aggregates import query_rows
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.figures.base import (
    EFFORT_METRICS,
    PALETTE,
    FigureResult,
    family_seed_success,
    figure_budget,
    labelled,
    mean_sd,
    method_color,
    panel_grid,
    shown_study,
)
from pgsim.analysis.formatting import at_budget, of_study
from pgsim.analysis.vocabulary import (
    method_order,
)
from pgsim.analysis.vocabulary import short_label as label

# -- Fig. 3 ------------------------------------------------------------------------------------------------------
ENERGY_METHODS_SQL = """
SELECT DISTINCT study, train_cell_id, "lambda" FROM episodes
WHERE cost = 'energy' AND dr IS NULL AND ($study IS NULL OR study = $study)
"""


def energy_sweep(con: duckdb.DuckDBPyConnection, study: str | None = None,
                 budget: int | None = None) -> FigureResult:
    """Fig. 3: shift average (the action_shift variants) vs lambda for the energy cost without DR, per task at the
    figure's budget; error bars are the sample sd over seeds.

    data[task][budget] = {"lambda", "shift", "sd", "seeds"}: arrays sorted by lambda, percentages.
    """
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    lambdas = {(row["study"], row["train_cell_id"]): row["lambda"]
               for row in query_rows(con, ENERGY_METHODS_SQL, {"study": study})}
    per_lambda: dict[tuple[str, int, float], list[float]] = {}
    for row in family_seed_success(con, ["action_shift"], study, budget):
        lam = lambdas.get((row["study"], row["train_cell_id"]))
        if lam is not None:
            per_lambda.setdefault((row["task"], row["budget"], lam), []).append(100 * row["success"])
    data: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    for task, budget in sorted({key[:2] for key in per_lambda}):
        points = sorted(lam for t, b, lam in per_lambda if (t, b) == (task, budget))
        if len(points) < 2:
            continue
        stats = [mean_sd(per_lambda[task, budget, lam]) for lam in points]
        data.setdefault(task, {})[budget] = {"lambda": np.array(points), "shift": np.array([m for m, _, _ in stats]),
                                             "sd": np.array([sd for _, sd, _ in stats]),
                                             "seeds": np.array([n for _, _, n in stats])}
    if not data:
        raise MissingEvidence(f"Fig. 3 needs nominal and action_shift episodes of energy-cost methods at two or "
                              f"more lambdas{of_study(study)}{at_budget(budget)}; the store has fewer — run "
                              "dags/energy-sweep.yaml")
    tasks = sorted(data)
    figure, axes = panel_grid(len(tasks))
    for axis, task in zip(axes[0], tasks):
        for index, (budget, series) in enumerate(sorted(data[task].items())):
            axis.errorbar(series["lambda"], series["shift"], yerr=np.nan_to_num(series["sd"]), marker="o",
                          capsize=4, color=PALETTE[(6 + index) % len(PALETTE)], label=f"budget {budget:,}")
        axis.set(title=task, xlabel="energy coefficient λ", ylabel="shift avg. success % (± sd over seeds)",
                 ylim=(-5, 105))
        axis.set_xscale("log")
        ticks = sorted({float(x) for series in data[task].values() for x in series["lambda"]})
        axis.set_xticks(ticks, [f"{x:g}" for x in ticks], minor=False)
        axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        axis.legend(fontsize=8)
    return labelled(FigureResult("fig3_energy_sweep", "Fig. 3. Energy coefficient sweep: action-shift average vs λ",
                                  figure, data), study, budget)


# -- Fig. 8 ------------------------------------------------------------------------------------------------------
EFFORT_SQL = """
SELECT task, budget, method, study, train_cell_id, seed, success_once, action_energy, torque_power
FROM episodes
WHERE family = 'nominal' AND ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
ORDER BY task, method, study, seed, train_cell_id, variant, episode
"""


def pareto_frontier(effort, success) -> np.ndarray:
    """Mask of the points no other point dominates (lower or equal effort and higher or equal success, one of them
    strictly). effort, success: shape (num_points,)."""
    effort, success = np.asarray(effort, dtype=np.float64), np.asarray(success, dtype=np.float64)
    no_worse = (effort[None, :] <= effort[:, None]) & (success[None, :] >= success[:, None])
    better = (effort[None, :] < effort[:, None]) | (success[None, :] > success[:, None])
    return ~(no_worse & better).any(axis=1)


def effort_pareto(con: duckdb.DuckDBPyConnection, study: str | None = None,
                  budget: int | None = None) -> FigureResult:
    """Fig. 8: each method's source success vs its mean effort (nominal replay, mean over seeds of per-seed means)
    with the Pareto frontier (high success at low effort), per task and effort metric.

    data[(task, metric)] = {"budget", "methods", "effort", "success" (%), "frontier" (bool mask)}.
    """
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    seeds: dict[tuple, list[dict]] = {}
    for row in query_rows(con, EFFORT_SQL, {"study": study, "budget": budget}):
        key = tuple(row[k] for k in ("task", "budget", "method", "study", "train_cell_id", "seed"))
        seeds.setdefault(key, []).append(row)
    rows = []  # per-seed means of the nominal episodes
    for (task, run_budget, method, *_), episodes in seeds.items():
        means = {metric: (float(np.mean([e[metric] for e in episodes]))
                          if all(e[metric] is not None for e in episodes) else None) for metric in EFFORT_METRICS}
        rows.append({"task": task, "budget": run_budget, "method": method,
                     "source": float(np.mean([e["success_once"] for e in episodes])), **means})
    data: dict[tuple[str, str], dict] = {}
    for task in sorted({row["task"] for row in rows}):
        mine = [row for row in rows if row["task"] == task]
        for metric in EFFORT_METRICS:
            per_method: dict[str, list[tuple[float, float]]] = {}
            for row in mine:
                if row[metric] is not None:
                    per_method.setdefault(row["method"], []).append((row[metric], row["source"]))
            # Fewer than two methods make no frontier; an all-zero metric is one the task does not measure (the
            # toy has no joints, so no torque).
            if len(per_method) < 2 or not any(p[0] for points in per_method.values() for p in points):
                continue
            methods = method_order(per_method)
            effort = np.array([np.mean([p[0] for p in per_method[m]]) for m in methods])
            success = np.array([100 * np.mean([p[1] for p in per_method[m]]) for m in methods])
            data[task, metric] = {"budget": mine[0]["budget"], "methods": methods, "effort": effort,
                                  "success": success, "frontier": pareto_frontier(effort, success)}
    if not data:
        raise MissingEvidence(f"Fig. 8 needs nominal episodes of two or more methods with effort diagnostics "
                              f"(action_energy, torque_power){of_study(study)}{at_budget(budget)}; the store has none")
    tasks = sorted({task for task, _ in data})
    metrics = [m for m in EFFORT_METRICS if any(key[1] == m for key in data)]
    figure, axes = panel_grid(len(tasks), rows=len(metrics), height=3.3)
    for column, task in enumerate(tasks):
        for row_index, metric in enumerate(metrics):
            axis = axes[row_index, column]
            panel = data.get((task, metric))
            if panel is None:
                axis.set_axis_off()
                axis.set_title(f"{task}: no {metric}", fontsize=8)
                continue
            for method, x, y in zip(panel["methods"], panel["effort"], panel["success"]):
                axis.scatter(x, y, color=method_color(method), s=36, zorder=3)
                axis.annotate(label(method), (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7)
            front_effort, front_success = panel["effort"][panel["frontier"]], panel["success"][panel["frontier"]]
            order = np.argsort(front_effort)
            axis.step(front_effort[order], front_success[order], where="post", color="#444444", linewidth=1,
                      linestyle="--", marker="o", markersize=10, markerfacecolor="none", label="Pareto frontier")
            axis.set(title=task, xlabel=EFFORT_METRICS[metric],
                     ylabel="source success %", ylim=(-5, 105))
            axis.legend(fontsize=7, loc="lower right")
    return labelled(FigureResult("fig8_effort_pareto", "Fig. 8. Success vs effort: Pareto frontier over methods",
                                  figure, data), study, budget)
