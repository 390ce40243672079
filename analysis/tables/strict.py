"""Strict replay (Tables III, IX, XI): event success per strict family of the cost forms, and PG against the best
original baseline on the true-dynamics families. Definitions: `pgsim.analysis.tables`."""

from __future__ import annotations

import duckdb
import numpy as np

from pgsim.analysis.aggregates import TIE_TOLERANCE, family_groups, grid_scope, mean_of, method_of, seed_bootstrap
from pgsim.analysis.evidence import Evidence
from pgsim.analysis.formatting import delta_text, join_and, pct
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import win_counts
from pgsim.analysis.vocabulary import (
    COST_FORM_LABELS,
    COST_FORMS_COMPARED,
    FAMILY_LABELS,
    FAMILY_SHORT_LABELS,
    ORIGINAL_NON_PG,
    SHORT_METHOD_LABELS,
    STRICT_FAMILIES,
    TABLE_III_COST_FORMS,
    TRUE_DYNAMICS_FAMILIES,
)


def table_iii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table III: per task, the strict families each cost form wins (highest mean event success over seeds)."""
    methods = list(TABLE_III_COST_FORMS)
    groups = family_groups(con, study, budget, methods, STRICT_FAMILIES)
    evidence = Evidence("III", f"pg, energy and l1 on all six strict replay families ({', '.join(STRICT_FAMILIES)})",
                        grid_scope(con, study, budget), study, budget)
    required = [(m, f) for m in methods for f in STRICT_FAMILIES]
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, required, by_family=True):
            continue
        values = np.array([[mean_of(found[(m, f)].values()) for f in STRICT_FAMILIES] for m in methods])
        counts = win_counts(values, TIE_TOLERANCE, target_names=list(STRICT_FAMILIES))
        n = len(STRICT_FAMILIES)
        top = counts.wins.max()
        leaders = [COST_FORM_LABELS[m] for m, w in zip(methods, counts.wins) if w == top]
        if top == 0:
            takeaway = "no form wins a family"
        elif len(leaders) == 1 and 2 * top > n:  # a majority of the families, not just the most wins
            takeaway = f"{leaders[0]} strongest over strict replay"
        elif len(leaders) == 1:
            takeaway = f"{leaders[0]} wins {top}/{n}, {counts.ties}/{n} tie: no form dominates"
        else:
            takeaway = f"{join_and(leaders)} tie, no form dominates"
        body_rows.append((slot, [slot.task, *[f"{w}/{n}" for w in counts.wins], f"{counts.ties}/{n}", takeaway]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table III. Strict-target summary: families won (highest mean event success over seeds) across six strict "
        "replay families; the all-zero stable-final-state evaluator excluded",
        ["Task", "PG norm wins", "Energy wins", "L1 wins", "Ties", "Main strict-replay takeaway"], body_rows)


def table_ix(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table IX: per task and strict family, the mean event success over seeds of pg, l1 and energy."""
    methods = list(COST_FORMS_COMPARED)
    groups = family_groups(con, study, budget, methods, STRICT_FAMILIES)
    evidence = Evidence("IX", "pg, l1 and energy on the strict replay families", grid_scope(con, study, budget),
                        study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        families = [f for f in STRICT_FAMILIES if any(found.get((m, f)) for m in methods)]
        if not families:
            evidence.note(slot, f"no pg, l1 or energy strict-replay episodes for {evidence.where(slot)}", touch=False)
            continue
        for family in families:
            subject = f"{evidence.where(slot)} / {family}"
            if evidence.check(slot, found, [(m, family) for m in methods], method_of, subject):
                body_rows.append((slot, [slot.task, FAMILY_LABELS[family],
                                         *[pct(mean_of(found[(m, family)].values())) for m in methods]]))
        absent = [f for f in STRICT_FAMILIES if f not in families]
        if absent:
            evidence.note(slot, f"no {join_and(absent, 'or')} episodes of pg, l1 or energy for "
                                f"{evidence.where(slot)}")
    evidence.complete_where_shown(body_rows)
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table IX. Per-family strict-target event success %, mean over seeds (the all-zero stable-final-state "
        "evaluator excluded)",
        ["Task", "Target", "PG norm", "Action L1", "Energy"], body_rows)


def table_xi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XI: PG vs the best of vanilla / smooth / dr on the true-dynamics families (paired-seed bootstrap)."""
    methods = ["pg", *ORIGINAL_NON_PG]
    groups = family_groups(con, study, budget, methods, TRUE_DYNAMICS_FAMILIES)
    evidence = Evidence("XI", f"{join_and(methods)} on {join_and(list(TRUE_DYNAMICS_FAMILIES))}",
                        grid_scope(con, study, budget), study, budget)
    body_rows = []
    for family in TRUE_DYNAMICS_FAMILIES:
        for slot in evidence.scope:
            found = groups.get(slot, {})
            subject = f"{evidence.where(slot)} / {family}"
            if not evidence.check(slot, found, [(m, family) for m in methods], method_of, subject):
                continue
            means = {m: mean_of(found[(m, family)].values()) for m in methods}
            best = max(ORIGINAL_NON_PG, key=lambda m: means[m])
            pairs = evidence.pair_seeds(slot, found, ("pg", family), (best, family), method_of, subject)
            if pairs is None:
                continue
            body_rows.append((slot, [FAMILY_SHORT_LABELS[family], slot.task, SHORT_METHOD_LABELS[best],
                                     pct(means['pg']), pct(means[best]),
                                     delta_text(seed_bootstrap(pairs))]))
    evidence.complete_where_shown(body_rows)
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table XI. True-dynamics best-baseline table: PG vs the best of vanilla, smooth, dr; event success %, "
        "Δ pp by paired-seed bootstrap [95% CI]; simulation stress tests, not real-transfer evidence",
        ["Target", "Task", "Best non-PG", "PG %", "Base %", "Δ pp [95% CI]"], body_rows, leading=2)
