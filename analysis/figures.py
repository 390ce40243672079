"""The paper's figures from the store: SQL over the DuckDB views -> arrays -> one matplotlib figure each.

Every figure function takes a connection from `pgsim.store.duck.connect` (plus an optional study and budget) and
returns a `FigureResult`: the figure and the arrays it plots (`data`), so a test can recompute them independently. A
figure whose inputs are not in the store raises `MissingEvidence` naming what is missing, never an empty plot.

  2         toy rollout trajectories: position vs step per method, with the goal band      (trajectories)
  3         energy-coefficient sweep: shift average vs lambda, error bars = sd over seeds  (episodes)
  4         strict-replay heatmap: method x replay family source-success %                 (episodes)
  5         best baseline under true dynamics: PG vs the best of vanilla/smooth/dr         (episodes)
  6, 7, 12  the result figures beside the tables (analysis/figures_results.py): evidence dashboard, same-budget
            comparison, DR-tuning comparison                                   (seed_summary, family_success)
  8         success vs effort: source success vs mean effort, Pareto frontier              (episodes)
  9-13      the visual audit (analysis/audit_figures.py): selection score vs shift, bootstrap diagnostic,
            audit gap scatter, saved nominal frames                            (episodes, visual_costs, frames)
  learning  learning curves: success rate and episode return vs step, mean ± sd            (train_log)

Each figure shows one study at one training budget, and says which in its title: `budget` if given, else the
study's largest (`aggregates.largest_budget`, the budget the report draws every section at unless told otherwise),
so a figure shows the checkpoints of the tables beside it. Learning curves run up to that budget.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pgsim.analysis.aggregates import check_budget, largest_budget, query_rows
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.formatting import at_budget, of_study
from pgsim.analysis.vocabulary import (
    FAMILY_LABELS,
    ORIGINAL_NON_PG,
    PAPER_METHOD_ORDER,
    STRICT_FAMILIES,
    STRICT_SHIFT_FAMILIES,
    TRUE_DYNAMICS_FAMILIES,
    method_order,
)
from pgsim.analysis.vocabulary import short_label as label
from pgsim.errors import AnalysisError

# The toy's goal band (workers/envs/point_mass.py GOAL_LOW, GOAL_HIGH; a test checks they agree). Analysis may
# not import workers, and other tasks' progress coordinate has no band: their in-goal steps are marked instead.
GOAL_BANDS = {"PointMass1D-v0": (0.8, 1.4)}
TOY_TASK = "PointMass1D-v0"

_PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
            "#17becf"]
EFFORT_METRICS = {"action_energy": "mean action energy ‖a‖²", "torque_power": "mean torque power |τ·q̇|"}


@dataclass
class FigureResult:
    key: str
    """file stem, e.g. fig3_energy_sweep"""
    title: str
    figure: Figure
    data: dict[str, Any] = field(default_factory=dict)
    """the plotted arrays, by panel"""
    study: str | None = None
    budget: int | None = None
    """the study and training budget the figure shows (None: the store has none / every budget)"""

    def png(self, dpi: int = 100) -> bytes:
        buffer = io.BytesIO()
        self.figure.savefig(buffer, format="png", dpi=dpi, metadata={"Software": None})
        return buffer.getvalue()

    def svg(self) -> str:
        buffer = io.StringIO()
        with matplotlib.rc_context({"svg.hashsalt": self.key}):  # stable ids: same data, same file
            self.figure.savefig(buffer, format="svg", metadata={"Date": None, "Creator": None})
        return buffer.getvalue()

    def save(self, out_dir: str | Path) -> list[Path]:
        """Write `<key>.png` and `<key>.svg` into out_dir; returns both paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        png, svg = out / f"{self.key}.png", out / f"{self.key}.svg"
        png.write_bytes(self.png(dpi=150))
        svg.write_text(self.svg())
        return [png, svg]


def method_color(method: str) -> str:
    if method in PAPER_METHOD_ORDER:
        return _PALETTE[PAPER_METHOD_ORDER.index(method)]
    return _PALETTE[7 + sum(map(ord, method)) % 3]  # overrides: the three colours no built-in uses


def _panels(count: int, width: float = 4.6, height: float = 3.4, rows: int = 1) -> tuple[Figure, np.ndarray]:
    # A bare Figure on an Agg canvas: no pyplot, so no global figure registry to leak into and no GUI backend.
    figure = Figure(figsize=(width * count, height * rows), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, count, squeeze=False)
    return figure, axes


def view_names(con: duckdb.DuckDBPyConnection) -> set[str]:
    return {name for (name,) in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()}


# -- which study and budget a figure shows ----------------------------------------------------------------------
class SeveralStudies(AnalysisError, ValueError):
    """The connection shows several studies and no study was named: a figure pooling them would mix selections."""


SHOWN_STUDIES_SQL = """
SELECT study FROM episodes WHERE study IS NOT NULL UNION SELECT study FROM train_log WHERE study IS NOT NULL
ORDER BY study"""


def shown_study(con: duckdb.DuckDBPyConnection, study: str | None) -> str | None:
    """The study a figure is of: `study`, else the only one the connection's views show (None: no rows at all)."""
    if study is not None:
        return study
    studies = [name for (name,) in con.execute(SHOWN_STUDIES_SQL).fetchall()]
    if len(studies) > 1:
        raise SeveralStudies(f"the store's views show several studies ({', '.join(studies)}); a figure is of one: "
                             "pass its study (pgsim figures --study NAME)")
    return studies[0] if studies else None


def figure_budget(con: duckdb.DuckDBPyConnection, study: str | None, budget: int | None) -> int | None:
    """The budget a figure is drawn at: `budget`, which must be one the study has replay episodes at (else
    aggregates.UnknownBudget, one line), or the study's largest (None when it has no episodes)."""
    return check_budget(con, study, budget) if budget is not None else largest_budget(con, study)


def selection_label(study: str | None, budget: int | None) -> str:
    """'study paper-131k, 131,072 env steps': what every figure's title says it shows."""
    parts = ([f"study {study}"] if study else []) + ([f"{budget:,} env steps"] if budget is not None else [])
    return ", ".join(parts)


def success_heatmap(axis, success: np.ndarray, columns: list[str], rows: list[str], column_fontsize: int):
    """A methods x columns heatmap of success % (0-100), each cell written in it; returns the image (colorbar)."""
    image = axis.imshow(success, vmin=0, vmax=100, cmap="viridis", aspect="auto")
    axis.set_xticks(range(len(columns)), columns, rotation=30, ha="right", fontsize=column_fontsize)
    axis.set_yticks(range(len(rows)), rows, fontsize=8)
    for (i, j), value in np.ndenumerate(success):
        if not np.isnan(value):
            axis.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=7,
                      color="white" if value < 60 else "black")
    return image


def _labelled(result: FigureResult, study: str | None, budget: int | None) -> FigureResult:
    """The figure with its study and budget in its title (the HTML caption) and above its panels (PNG/SVG)."""
    text = selection_label(study, budget)
    if text:
        result.title = f"{result.title} ({text})"
        result.figure.suptitle(text, fontsize=9)
    result.study, result.budget = study, budget
    return result


# -- per-seed family success -----------------------------------------------------------------------------------
# Float sums happen in numpy over rows in a fixed ORDER BY, never in DuckDB aggregates: a parallel aggregate adds
# partial sums in whatever order its threads finish, and a last-bit difference changes a rendered figure.
VARIANT_SQL = """
SELECT task, budget, method, study, train_cell_id, seed, family, variant, success
FROM variant_success
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
      AND list_contains($families, family)
ORDER BY task, budget, method, study, seed, train_cell_id, family, variant
"""


def family_seed_success(con: duckdb.DuckDBPyConnection, families: list[str], study: str | None = None,
                        budget: int | None = None) -> list[dict[str, Any]]:
    """One row per (task, budget, method, study, seed, family): success = mean over the family's variants of the
    variant's success rate, worst = its worst variant (fractions). At `budget`, or at every budget with None."""
    groups: dict[tuple, list[float]] = {}
    params = {"study": study, "budget": budget, "families": list(families)}
    for row in query_rows(con, VARIANT_SQL, params):
        key = tuple(row[k] for k in ("task", "budget", "method", "study", "train_cell_id", "seed", "family"))
        groups.setdefault(key, []).append(row["success"])
    names = ("task", "budget", "method", "study", "train_cell_id", "seed", "family")
    return [{**dict(zip(names, key)), "success": float(np.mean(values)), "worst": float(np.min(values))}
            for key, values in groups.items()]


def _mean_sd(values: list[float]) -> tuple[float, float, int]:
    array = np.asarray(values, dtype=np.float64)
    sd = float(array.std(ddof=1)) if array.size > 1 else float("nan")
    return float(array.mean()), sd, int(array.size)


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
    figure, axes = _panels(len(tasks), width=6.0, height=3.8)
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
    return _labelled(FigureResult("fig2_trajectories", "Fig. 2. Rollout trajectories: a high-impulse shortcut "
                                  "crosses the success line but does not hold the goal", figure, data), study, budget)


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
        stats = [_mean_sd(per_lambda[task, budget, lam]) for lam in points]
        data.setdefault(task, {})[budget] = {"lambda": np.array(points), "shift": np.array([m for m, _, _ in stats]),
                                             "sd": np.array([sd for _, sd, _ in stats]),
                                             "seeds": np.array([n for _, _, n in stats])}
    if not data:
        raise MissingEvidence(f"Fig. 3 needs nominal and action_shift episodes of energy-cost methods at two or "
                              f"more lambdas{of_study(study)}{at_budget(budget)}; the store has fewer — run "
                              "dags/energy-sweep.yaml")
    tasks = sorted(data)
    figure, axes = _panels(len(tasks))
    for axis, task in zip(axes[0], tasks):
        for index, (budget, series) in enumerate(sorted(data[task].items())):
            axis.errorbar(series["lambda"], series["shift"], yerr=np.nan_to_num(series["sd"]), marker="o",
                          capsize=4, color=_PALETTE[(6 + index) % len(_PALETTE)], label=f"budget {budget:,}")
        axis.set(title=task, xlabel="energy coefficient λ", ylabel="shift avg. success % (± sd over seeds)",
                 ylim=(-5, 105))
        axis.set_xscale("log")
        lambdas = sorted({float(x) for series in data[task].values() for x in series["lambda"]})
        axis.set_xticks(lambdas, [f"{x:g}" for x in lambdas], minor=False)
        axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        axis.legend(fontsize=8)
    return _labelled(FigureResult("fig3_energy_sweep", "Fig. 3. Energy coefficient sweep: action-shift average vs λ",
                                  figure, data), study, budget)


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
        task = by_task.setdefault(row["task"], {"budget": row["budget"], "cells": {}})
        task["cells"].setdefault((row["method"], row["family"]), []).append(row["success"])
    data = {}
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
    figure, axes = _panels(len(tasks), width=5.2, height=0.9 + 0.42 * max(len(data[t]["methods"]) for t in tasks))
    for axis, task in zip(axes[0], tasks):
        panel = data[task]
        image = success_heatmap(axis, panel["success"], [FAMILY_LABELS.get(f, f) for f in panel["families"]],
                                [label(m) for m in panel["methods"]], column_fontsize=8)
        axis.set_title(task, fontsize=10)
    figure.colorbar(image, ax=axes[0].tolist(), label="event success %", shrink=0.9)
    return _labelled(FigureResult("fig4_strict_replay_heatmap", "Fig. 4. Strict-replay success across methods and "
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
            baselines = [(method, _mean_sd(cells[task, family, method])) for method in ORIGINAL_NON_PG
                         if (task, family, method) in cells]
            if (task, family, "pg") not in cells or not baselines:
                continue
            best, value = max(baselines, key=lambda item: item[1][0])  # first in paper order on ties
            data.setdefault(task, {})[family] = {"pg": _mean_sd(cells[task, family, "pg"]), "baseline": best,
                                                 "baseline_value": value}
    if not data:
        raise MissingEvidence(f"Fig. 5 needs true_friction, restitution or geometry episodes of pg and of at least "
                              f"one of vanilla, smooth, dr{of_study(study)}{at_budget(budget)}; the store has none")
    tasks = sorted(data)
    figure, axes = _panels(len(tasks))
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
    return _labelled(FigureResult("fig5_true_dynamics_baselines", "Fig. 5. PG vs the best non-PG baseline under "
                                  "true-dynamics stress tests", figure, data), study, budget)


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
    figure, axes = _panels(len(tasks), rows=len(metrics), height=3.3)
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
    return _labelled(FigureResult("fig8_effort_pareto", "Fig. 8. Success vs effort: Pareto frontier over methods",
                                  figure, data), study, budget)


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
    data: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for (task, method, step), seeds in per_step.items():  # rows came sorted by step
        series = data.setdefault(task, {}).setdefault(method, {})
        series.setdefault("step", []).append(step)
        series.setdefault("seeds", []).append(len(seeds))
        for key, column in (("success", "success_rate"), ("episode_return", "episode_return")):
            mean, sd, _ = _mean_sd([np.nan if s[column] is None else s[column] for s in seeds])
            series.setdefault(key, []).append(mean)
            series.setdefault(f"{key}_sd", []).append(sd)
    data = {task: {method: {key: np.asarray(values) for key, values in series.items()}
                   for method, series in methods.items()} for task, methods in data.items()}
    tasks = sorted(data)
    figure, axes = _panels(len(tasks), rows=2, height=3.0)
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
    return _labelled(FigureResult("learning_curves", "Learning curves (mean ± sd over seeds)", figure, data), study,
                     budget)


def _audit_figure(number: str) -> Callable[..., FigureResult]:
    """Fig. `number` of analysis/audit_figures, imported when it is drawn: that module builds on this one."""
    def make(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> FigureResult:
        from pgsim.analysis.audit_figures import AUDIT_FIGURES

        return AUDIT_FIGURES[number](con, study, budget)

    make.__name__ = f"audit_figure_{number}"
    return make


def _result_figure(number: str) -> Callable[..., FigureResult]:
    """Fig. `number` of analysis/figures_results (6, 7, 12), imported when drawn, as the audit's figures are."""
    def make(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> FigureResult:
        from pgsim.analysis.figures_results import RESULT_FIGURES

        return RESULT_FIGURES[number](con, study, budget)

    make.__name__ = f"result_figure_{number}"
    return make


FIGURES: dict[str, Callable[..., FigureResult]] = {
    "2": toy_trajectories, "3": energy_sweep, "4": strict_replay_heatmap, "5": true_dynamics_baselines,
    "6": _result_figure("6"), "7": _result_figure("7"), "8": effort_pareto, "9": _audit_figure("9"),
    "10": _audit_figure("10"), "11": _audit_figure("11"), "12": _result_figure("12"), "13": _audit_figure("13"),
    "learning": learning_curves,
}
