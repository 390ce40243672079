"""Does source success pick the methods that survive the shift (Tables XVI, XVII)? Rank agreement across methods
and the source selector's regret, at one budget: the study's largest unless given. Definitions:
`pgsim.analysis.tables`."""

from __future__ import annotations

import duckdb
import numpy as np

from pgsim.analysis.aggregates import (
    SHIFT_NEEDS,
    TIE_TOLERANCE,
    grid_scope,
    largest_budget,
    per_seed_groups,
    shift_rows,
    shift_values,
    which_budget,
)
from pgsim.analysis.evidence import Evidence
from pgsim.analysis.formatting import join_and, pct
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import selector_regret, spearman
from pgsim.analysis.vocabulary import method_rank, short_label


def _method_means(con, study: str | None, budget: int | None, table: str,
                  needs: str) -> tuple[Evidence, dict, int | None]:
    """Per (study, task) at `budget` (default: the largest): {method: (source, shift, worst) means over seeds},
    with at least three methods (a rank correlation over fewer says nothing)."""
    budget = budget if budget is not None else largest_budget(con, study)
    groups = per_seed_groups(shift_rows(con, study, budget), lambda r: r["method"], shift_values)
    evidence = Evidence(table, needs, grid_scope(con, study, budget), study, budget)
    means = {}
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if len(found) < 3:
            have = f" (only {join_and(sorted(found, key=method_rank))})" if found else ""
            evidence.note(slot, f"fewer than 3 methods with nominal and action_shift episodes for "
                                f"{evidence.where(slot)}{have}", touch=bool(found))
            continue
        evidence.accept(slot)
        ordered = sorted(found, key=method_rank)
        means[slot] = {m: tuple(np.mean(np.array(list(found[m].values())), axis=0)) for m in ordered}
    return evidence, means, budget


def table_xvi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XVI: Spearman rank agreement across methods among source, shift average and worst shift at one
    budget (the largest unless given), and each metric's top method."""
    evidence, means, budget = _method_means(con, study, budget, "XVI", f"at least 3 methods {SHIFT_NEEDS}")
    evidence.raise_if_empty("run dags/budget-262k.yaml")
    assert budget is not None  # a complete task: the study has episodes, so a largest budget
    columns, cells = evidence.grid_columns(evidence.complete)
    body, undefined = [], False
    for slot in evidence.complete:
        methods = list(means[slot])
        metric = np.array([means[slot][m] for m in methods])  # (num_methods, 3): source, shift, worst
        row = [slot.task, *cells(slot)]
        for i, j in ((0, 1), (0, 2), (1, 2)):
            rho = spearman(metric[:, i], metric[:, j])
            undefined |= bool(np.isnan(rho))
            row.append("n/a" if np.isnan(rho) else f"{rho + 0.0:.2f}")
        for k in range(3):
            top = metric[:, k].max()
            row.append("/".join(short_label(m) for m, v in zip(methods, metric[:, k]) if v >= top - TIE_TOLERANCE))
        body.append(row)
    notes = evidence.notes() + (["n/a: a metric is the same for every method, so its rank correlation is undefined"]
                                if undefined else [])
    return TableResult(
        f"Table XVI. Rank agreement (Spearman ρ across methods) among source, shifted average and worst-shift "
        f"success at {which_budget(con, study, budget)}",
        ["Task", *columns, "Source-shift ρ", "Source-worst ρ", "Shift-worst ρ", "Source top", "Shift top",
         "Worst top"], body, notes)


def table_xvii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XVII: pick the method with the best source success; its shift average and worst shift against the
    oracle's, and the regret, at one budget (the largest unless given)."""
    evidence, means, budget = _method_means(con, study, budget, "XVII", f"at least 3 methods {SHIFT_NEEDS}")
    evidence.raise_if_empty("run dags/budget-262k.yaml")
    assert budget is not None  # a complete task: the study has episodes, so a largest budget
    columns, cells = evidence.grid_columns(evidence.complete)
    body, tied = [], False
    for slot in evidence.complete:
        methods = list(means[slot])
        metric = np.array([means[slot][m] for m in methods])
        for k, name in ((1, "Shifted avg."), (2, "Worst shift")):
            result = selector_regret(metric[:, 0], metric[:, k], TIE_TOLERANCE)
            tied |= result.selector_tied
            body.append([slot.task, *cells(slot), name,
                         short_label(methods[result.pick]) + (" (tie)" if result.selector_tied else ""),
                         short_label(methods[result.oracle]), pct(metric[result.pick, 0]),
                         pct(result.picked_value), pct(result.regret + 0.0)])
    notes = evidence.notes() + (["(tie): several methods share the top source success; the pick is the tied one "
                                 "with the lowest target (no credit for a lucky order)"] if tied else [])
    return TableResult(
        f"Table XVII. Source-selector alignment at {which_budget(con, study, budget)}: the source pick, the "
        "oracle, and the regret (oracle − selected, pp)",
        ["Task", *columns, "Metric", "Source pick", "Oracle", "Source %", "Selected %", "Regret pp"], body, notes)
