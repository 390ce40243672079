"""The result figures that sit beside the paper's tables (Figs. 6, 7, 12), drawn as the other figures
are: one study at one budget, a `FigureResult` with the plotted arrays in `data`, the study and budget in the
title, and `MissingEvidence` (never an empty plot) when the store lacks the inputs. Each reads the same per-seed
aggregate views as the tables (analysis/aggregates.py: `seed_summary` for source / shift avg. / worst shift,
`family_success` for the strict families), so a figure and its table cannot disagree.

  6   evidence dashboard: per task, a method x surface heatmap (source, shift avg., worst shift, each strict
      shift family the store has) over the Spearman rank agreement of every surface with source
                                                                            (seed_summary, family_success)
  7   same-budget comparison (the paper's is at 262k, beside Tables XVI-XVII): source, shift avg. and worst
      shift per method, mean ± sd over seeds                                                     (seed_summary)
  12  DR-tuning comparison (beside Table XXI): every train-time DR setting without an action cost, told apart
      by its dr column as the table does, next to vanilla and the best action-cost form for reference
                                                                                                 (seed_summary)

The paper prints only these captions; the panels are pgsim's reading of them (docs/spec.md, "Choices the paper leaves
open").
"""

from __future__ import annotations

from typing import Any

import duckdb
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pgsim.analysis.aggregates import SHIFT_NEEDS, family_groups, grid_scope, per_seed_groups, shift_rows
from pgsim.analysis.evidence import Evidence, MissingEvidence
from pgsim.analysis.figures.base import FigureResult, figure_budget, labelled, panel_grid, shown_study, success_heatmap
from pgsim.analysis.formatting import at_budget, dr_label, of_study
from pgsim.analysis.stats import spearman
from pgsim.analysis.tables.variants import dr_key, one_method_per_key
from pgsim.analysis.vocabulary import (
    COST_FORMS_COMPARED,
    FAMILY_LABELS,
    STRICT_SHIFT_FAMILIES,
    method_order,
    short_label,
    task_rank,
)

SHIFT_SURFACES = ("Source", "Shift avg.", "Worst shift")
"""The three columns of seed_summary every figure here shows, in the tables' order (Tables VII, XXI)."""
_SURFACE_SHADES = ("#4c72b0", "#dd8452", "#c44e52")


def _selection(con, study, budget) -> tuple[str | None, int | None]:
    study = shown_study(con, study)
    return study, figure_budget(con, study, budget)


def _seed_triples(rows: list[dict], key=lambda row: row["method"]) -> dict[str, dict]:
    """{task: {key: {seed: (source, shift avg., worst shift)}}} of seed_summary rows of one study and budget."""
    groups = per_seed_groups(rows, key,
                             lambda r: (r["source"], r["shift_avg"], r["worst_shift"]))
    return dict(sorted(((slot.task, found) for slot, found in groups.items()), key=lambda item: task_rank(item[0])))


def mean_sd(per_seed: dict) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample sd over seeds (percent) of each of the three surfaces; sd nan with one seed."""
    values = 100 * np.asarray([per_seed[seed] for seed in sorted(per_seed)], dtype=np.float64)
    sd = values.std(axis=0, ddof=1) if len(values) > 1 else np.full(values.shape[1], np.nan)
    return values.mean(axis=0), sd


def _surface_bars(axis, names: list[str], mean: np.ndarray, sd: np.ndarray, hatched: list[bool]) -> None:
    """Three bars per name (source, shift avg., worst shift) with sd error bars; hatched groups are references."""
    x, width = np.arange(len(names)), 0.26
    for index, (surface, shade) in enumerate(zip(SHIFT_SURFACES, _SURFACE_SHADES)):
        axis.bar(x + (index - 1) * width, mean[:, index], width, yerr=np.nan_to_num(sd[:, index]), capsize=2,
                 color=shade, label=surface, hatch=["//" if h else "" for h in hatched])
    axis.set_xticks(x, names, rotation=25, ha="right", fontsize=8)
    axis.set(ylabel="event success % (± sd)", ylim=(0, 105))
    axis.legend(fontsize=7, loc="upper right")


# -- Fig. 7 ------------------------------------------------------------------------------------------------------
def same_budget_comparison(con: duckdb.DuckDBPyConnection, study: str | None = None,
                           budget: int | None = None) -> FigureResult:
    """Fig. 7: every method's source, shift average and worst shift at one budget (Table VII's numbers as bars),
    and, where the study has the same methods at a smaller budget too (the paper's 131k beside its 262k), a second
    row: each method's shift average at every budget the study has, side by side.

    data[task] = {"methods", "seeds" (count per method), "mean", "sd"}: arrays (methods, 3), percent; with
    "budgets" ({budget: {"methods", "mean", "sd"}} of shift avg., percent) when there is a second budget.
    """
    study, budget = _selection(con, study, budget)
    data: dict[str, dict[str, Any]] = {}
    for task, found in _seed_triples(shift_rows(con, study, budget)).items():
        methods = method_order(found)
        stats = [mean_sd(found[m]) for m in methods]
        data[task] = {"methods": methods, "seeds": [len(found[m]) for m in methods],
                      "mean": np.array([s[0] for s in stats]), "sd": np.array([s[1] for s in stats])}
    if not data:
        raise MissingEvidence(f"Fig. 7 needs nominal and action_shift episodes of the same checkpoints"
                              f"{of_study(study)}{at_budget(budget)}; the store has none — run dags/budget-262k.yaml")
    earlier = [b for b in _study_budgets(con, study) if budget is not None and b < budget]
    for other in earlier:
        for task, found in _seed_triples(shift_rows(con, study, other)).items():
            if task in data:
                shared = [m for m in data[task]["methods"] if found.get(m)]
                if shared:
                    budgets = data[task].setdefault("budgets", {})
                    budgets[other] = {"methods": shared, **_shift_stats([found[m] for m in shared])}
    for panel in data.values():
        if "budgets" in panel:  # the shown budget last, beside the earlier ones
            panel["budgets"][budget] = {"methods": panel["methods"],
                                        "mean": panel["mean"][:, 1], "sd": panel["sd"][:, 1]}
    rows = 2 if any("budgets" in panel for panel in data.values()) else 1
    figure, axes = panel_grid(len(data), width=max(4.6, 0.75 * max(len(p["methods"]) for p in data.values())),
                           rows=rows)
    for index, (task, panel) in enumerate(data.items()):
        _surface_bars(axes[0][index], [short_label(m) for m in panel["methods"]], panel["mean"], panel["sd"],
                      [False] * len(panel["methods"]))
        axes[0][index].set_title(task, fontsize=10)
        if rows == 2:
            _budget_bars(axes[1][index], task, panel)
    title = "Fig. 7. Same-budget comparison: source, shift avg. and worst shift per method (mean ± sd over seeds)"
    if rows == 2:
        title += "; below, each method's shift avg. at every budget of the study"
    return labelled(FigureResult("fig7_same_budget", title, figure, data), study, budget)


def _study_budgets(con: duckdb.DuckDBPyConnection, study: str | None) -> list[int]:
    """The budgets the study has action_shift episodes at, ascending."""
    rows = con.execute("SELECT DISTINCT budget FROM variant_success WHERE ($study IS NULL OR study = $study) "
                       "AND family = 'action_shift' ORDER BY budget", {"study": study}).fetchall()
    return [budget for (budget,) in rows]


def _shift_stats(per_method: list[dict]) -> dict[str, np.ndarray]:
    stats = [mean_sd(seeds) for seeds in per_method]
    return {"mean": np.array([s[0][1] for s in stats]), "sd": np.array([s[1][1] for s in stats])}


def _budget_bars(axis, task: str, panel: dict) -> None:
    """Shift avg. per method, one bar per budget (the earliest lightest), over the methods of the shown budget."""
    budgets = panel.get("budgets")
    if not budgets:
        axis.set_axis_off()
        axis.set_title(f"{task}: one budget only", fontsize=9)
        return
    methods = panel["methods"]
    x, width = np.arange(len(methods)), 0.8 / len(budgets)
    shades = np.linspace(0.75, 0.25, len(budgets))
    for index, (budget, values) in enumerate(sorted(budgets.items())):
        position = {m: i for i, m in enumerate(values["methods"])}
        mean = np.array([values["mean"][position[m]] if m in position else np.nan for m in methods])
        sd = np.array([values["sd"][position[m]] if m in position else np.nan for m in methods])
        axis.bar(x + (index - (len(budgets) - 1) / 2) * width, mean, width, yerr=np.nan_to_num(sd), capsize=2,
                 color=str(shades[index]), label=f"{budget:,}")
    axis.set_xticks(x, [short_label(m) for m in methods], rotation=25, ha="right", fontsize=8)
    axis.set(ylabel="shift avg. % (± sd)", ylim=(0, 105))
    axis.legend(fontsize=7, loc="upper right", title="budget", title_fontsize=7)


# -- Fig. 12 -----------------------------------------------------------------------------------------------------
def _references(found: dict) -> list[str]:
    """Vanilla and the action-cost form with the highest mean shift avg. (first in paper order on ties)."""
    forms = [m for m in COST_FORMS_COMPARED if found.get(m)]
    best = max(forms, key=lambda m: mean_sd(found[m])[0][1]) if forms else None
    return [m for m in ("vanilla", best) if m is not None and found.get(m)]


def dr_tuning_comparison(con: duckdb.DuckDBPyConnection, study: str | None = None,
                         budget: int | None = None) -> FigureResult:
    """Fig. 12: Table XXI's DR settings (train-time DR, no action cost; by their dr column, one method per
    setting as the table picks it) as bars of source, shift avg. and worst shift, next to vanilla and the best
    action-cost form of the same study and budget (hatched) where the store has them.

    data[task] = {"settings" (labels), "dr" (the dr JSON, None for a reference), "methods", "seeds", "mean",
    "sd"}: arrays (groups, 3), percent; the DR settings first, sorted by label, then the references.
    """
    study, budget = _selection(con, study, budget)
    evidence = Evidence("Fig. 12", f"action-noise DR methods without an action cost {SHIFT_NEEDS}",
                        grid_scope(con, study, budget), study, budget)
    rows = shift_rows(con, study, budget)
    chosen = one_method_per_key(rows, dr_key, evidence, "the same train-time DR")
    by_dr, everyone = _seed_triples(chosen, key=lambda r: r["dr"]), _seed_triples(rows)
    data: dict[str, dict[str, Any]] = {}
    for task, settings in by_dr.items():
        drs = sorted(settings, key=dr_label)
        methods = [next(r["method"] for r in chosen if r["task"] == task and r["dr"] == dr) for dr in drs]
        references = _references(everyone.get(task, {}))
        stats = [mean_sd(settings[dr]) for dr in drs] + [mean_sd(everyone[task][m]) for m in references]
        data[task] = {"settings": [dr_label(dr) for dr in drs] + [short_label(m) for m in references],
                      "dr": [*drs, *[None] * len(references)], "methods": methods + references,
                      "seeds": [len(settings[dr]) for dr in drs] + [len(everyone[task][m]) for m in references],
                      "mean": np.array([s[0] for s in stats]), "sd": np.array([s[1] for s in stats])}
    if not data:
        raise MissingEvidence(f"Fig. 12 needs DR-only methods, train-time dr without an action cost {SHIFT_NEEDS}"
                              f"{of_study(study)}{at_budget(budget)}; the store has none — run dags/dr-tuning.yaml")
    figure, axes = panel_grid(len(data), width=max(5.0, 1.1 * max(len(p["settings"]) for p in data.values())))
    for axis, (task, panel) in zip(axes[0], data.items()):
        _surface_bars(axis, panel["settings"], panel["mean"], panel["sd"], [dr is None for dr in panel["dr"]])
        axis.set_title(f"{task} (hatched: references)", fontsize=10)
    return labelled(FigureResult("fig12_dr_tuning", "Fig. 12. Action-channel domain-randomization tuning: each DR "
                                  "setting vs vanilla and the best action cost (mean ± sd over seeds)", figure, data),
                     study, budget)


# -- Fig. 6 ------------------------------------------------------------------------------------------------------
def _dashboard_panel(found: dict, families: dict) -> dict:
    """One task's surfaces: method means of seed_summary's three and of each strict shift family it has."""
    methods = method_order(found)
    present = [f for f in STRICT_SHIFT_FAMILIES if any(families.get((m, f)) for m in methods)]
    surfaces = [*SHIFT_SURFACES, *[FAMILY_LABELS[f] for f in present]]
    success = np.full((len(methods), len(surfaces)), np.nan)
    for i, method in enumerate(methods):
        success[i, :3] = mean_sd(found[method])[0]
        for j, family in enumerate(present, start=3):
            per_seed = families.get((method, family))
            if per_seed:
                success[i, j] = 100 * np.mean([per_seed[s] for s in sorted(per_seed)])
    rho = np.array([spearman(success[:, 0], success[:, j]) for j in range(1, len(surfaces))])
    return {"methods": methods, "surfaces": surfaces, "families": present, "success": success, "rho": rho}


def evidence_dashboard(con: duckdb.DuckDBPyConnection, study: str | None = None,
                       budget: int | None = None) -> FigureResult:
    """Fig. 6: per task, method x surface success (source, shift avg., worst shift and every strict shift family
    the store has, means over seeds) and, below it, the Spearman ρ of each surface's method ranking with source's
    (nan, drawn empty, when a surface is constant or lacks a method).

    data[task] = {"methods", "surfaces" (labels), "families", "success" (methods x surfaces, %), "rho"
    (surfaces[1:])}.
    """
    study, budget = _selection(con, study, budget)
    triples = _seed_triples(shift_rows(con, study, budget))
    methods = sorted({m for found in triples.values() for m in found})
    strict = {slot.task: found for slot, found in
              family_groups(con, study, budget, methods, STRICT_SHIFT_FAMILIES).items()}
    data = {task: _dashboard_panel(found, strict.get(task, {})) for task, found in triples.items()}
    if not data:
        raise MissingEvidence(f"Fig. 6 needs nominal and action_shift episodes of the same checkpoints"
                              f"{of_study(study)}{at_budget(budget)}; the store has none — run dags/paper-131k.yaml")
    rows = max(len(p["methods"]) for p in data.values())
    figure = Figure(figsize=(5.4 * len(data), 3.7 + 0.4 * rows), layout="constrained")
    FigureCanvasAgg(figure)  # a bare Figure, as figures.panels makes: no pyplot registry, no GUI backend
    grid = figure.add_gridspec(2, len(data), height_ratios=[0.6 + 0.4 * rows, 2.2])
    heatmaps = []
    for column, (task, panel) in enumerate(data.items()):
        heat = figure.add_subplot(grid[0, column])
        heatmaps.append(heat)
        image = success_heatmap(heat, panel["success"], panel["surfaces"], [short_label(m) for m in panel["methods"]],
                                column_fontsize=7)
        heat.set_title(task, fontsize=10)
        agreement = figure.add_subplot(grid[1, column])
        names = panel["surfaces"][1:]
        rho = np.nan_to_num(panel["rho"])
        agreement.bar(np.arange(len(names)), rho, color=["#2ca02c" if r >= 0 else "#d62728" for r in rho])
        for x, r in enumerate(panel["rho"]):
            agreement.text(x, 0.05 if np.isnan(r) or r < 0 else r + 0.03, "n/a" if np.isnan(r) else f"{r:.2f}",
                           ha="center", fontsize=7)
        agreement.axhline(0, color="#444444", linewidth=0.8)
        agreement.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=7)
        agreement.set(ylim=(-1.05, 1.15), ylabel="Spearman ρ with source")
    figure.colorbar(image, ax=heatmaps, label="event success %", shrink=0.6)
    return labelled(FigureResult("fig6_dashboard", "Fig. 6. Evidence dashboard: same-budget, strict-replay and "
                                  "cross-surface diagnostics (means over seeds)", figure, data), study, budget)


RESULT_FIGURES = {"6": evidence_dashboard, "7": same_budget_comparison, "12": dr_tuning_comparison}
"""Registered in analysis/figures/__init__.py FIGURES (imported when drawn: this module builds on that one)."""
