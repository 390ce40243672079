"""The main action-shift results (Tables I, II, VII, X): shifted success of the cheap controls and the cost forms,
and energy against PG by paired-seed bootstrap. Definitions: `pgsim.analysis.tables`."""

from __future__ import annotations

import duckdb
import numpy as np

from pgsim.analysis.aggregates import (
    BOOTSTRAP_RESAMPLES,
    SHIFT_NEEDS,
    TIE_TOLERANCE,
    by_name,
    fetch_aggregates,
    grid_scope,
    mean_of,
    per_seed_groups,
    seed_bootstrap,
    shift_rows,
)
from pgsim.analysis.evidence import Evidence, MissingEvidence
from pgsim.analysis.formatting import at_budget, delta_text, join_and, pct, pm, seed_ranges
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import mean_and_sd
from pgsim.analysis.vocabulary import (
    COST_FORM_LABELS,
    COST_FORMS_COMPARED,
    NOMINAL_LAMBDA,
    ORIGINAL_NON_PG,
    SHORT_METHOD_LABELS,
    method_rank,
    paper_label,
)

HIGH_VARIANCE_RATIO = 0.5
"""Table II says "high variance" when the best form's seed sd exceeds this share of its mean."""


def table_i(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table I: best of vanilla / smooth / dr, pg and energy shifted success; energy − pg by paired bootstrap."""
    methods = [*ORIGINAL_NON_PG, "pg", "energy"]
    groups = per_seed_groups(shift_rows(con, study, budget), by_name(methods), lambda r: r["shift_avg"])
    evidence = Evidence("I", f"{join_and(methods)} {SHIFT_NEEDS}", grid_scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, methods, str):
            continue
        means = {m: mean_of(found[m].values()) for m in methods}
        best = max(ORIGINAL_NON_PG, key=lambda m: means[m])  # the first in paper order on ties
        pairs = evidence.pair_seeds(slot, found, "energy", "pg")
        if pairs is None:
            continue
        body_rows.append((slot, [slot.task, f"{pct(means[best])} ({SHORT_METHOD_LABELS[best]})",
                                 pct(means['pg']), pct(means['energy']),
                                 delta_text(seed_bootstrap(pairs))]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table I. Main action-shift result: shifted success % (mean over seeds); best original non-PG = strongest "
        "of vanilla, smooth, dr; energy − PG by paired-seed bootstrap [95% CI]",
        ["Task", "Best original non-PG", "PG action norm", "Action energy", "Energy − PG"], body_rows)


def table_ii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table II: shifted success of the three cost forms at the shared lambda, mean ± sd over seeds."""
    methods = list(COST_FORMS_COMPARED)
    groups = per_seed_groups(shift_rows(con, study, budget), by_name(methods), lambda r: r["shift_avg"])
    evidence = Evidence("II", f"{join_and(methods)} {SHIFT_NEEDS}", grid_scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, methods, str):
            continue
        stats = {m: mean_and_sd(list(found[m].values())) for m in methods}
        top = max(stats[m][0] for m in methods)
        leaders = [m for m in methods if stats[m][0] >= top - TIE_TOLERANCE]
        if len(leaders) > 1:
            takeaway = f"{join_and([COST_FORM_LABELS[m] for m in leaders])} tie"
        else:
            mean, sd = stats[leaders[0]]
            noisy = not np.isnan(sd) and sd > HIGH_VARIANCE_RATIO * mean
            takeaway = f"{COST_FORM_LABELS[leaders[0]]} best" + (", high variance" if noisy else "")
        body_rows.append((slot, [slot.task] + [pm(100 * stats[m][0], 100 * stats[m][1]) for m in methods]
                          + [takeaway]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    flagged = any(row[-1].endswith("high variance") for _, row in body_rows)
    extra_notes = ([f"high variance: the best form's seed sd exceeds {HIGH_VARIANCE_RATIO:.0%} of its mean"]
                   if flagged else [])
    return evidence.result(
        f"Table II. Action-cost family comparison at λ = {NOMINAL_LAMBDA:g}: shifted success % (mean ± sd over "
        "seeds)",
        ["Task", "PG norm", "Action L1", "Squared energy", "Main takeaway"], body_rows, extra_notes=extra_notes)


TABLE_VII_SQL = """
SELECT task, method, budget, study,
       list(seed ORDER BY seed) AS seeds,
       100 * avg(source) AS source, 100 * stddev_samp(source) AS source_sd,
       100 * avg(shift_avg) AS shift, 100 * stddev_samp(shift_avg) AS shift_sd,
       100 * avg(worst_shift) AS worst, 100 * stddev_samp(worst_shift) AS worst_sd
FROM {seed_summary}
WHERE source IS NOT NULL AND shift_avg IS NOT NULL AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
GROUP BY task, method, budget, study
"""


def table_vii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table VII: source, shift average (the five action_shift variants) and worst shift, mean ± sd over seeds."""
    rows = fetch_aggregates(con, TABLE_VII_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence("Table VII needs nominal and action_shift episodes of the same checkpoints; the store "
                              f"has none{at_budget(budget)} (run a study whose replay families include both)")
    rows.sort(key=lambda r: (r["task"], r["budget"], r["study"], method_rank(r["method"])))
    many_studies = len({r["study"] for r in rows}) > 1
    body = [[r["task"], *([r["study"]] if many_studies else []), paper_label(r["method"]),
             r["budget"], ",".join(map(str, r["seeds"])), pm(r["source"], r["source_sd"]),
             pm(r["shift"], r["shift_sd"]), pm(r["worst"], r["worst_sd"])] for r in rows]
    return TableResult("Table VII. Action-shift grid: source, shift average (5 variants, nominal excluded), worst "
                       "shift; % mean ± sd over seeds",
                       ["Task", *(["Study"] if many_studies else []), "Method", "Budget", "Seeds", "Source",
                        "Shift avg.", "Worst shift"], body)


def table_x(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table X: paired-seed bootstrap of energy vs PG (action norm) on the shift average."""
    groups = per_seed_groups(shift_rows(con, study, budget), by_name(["energy", "pg"]), lambda r: r["shift_avg"])
    evidence = Evidence("X", f"energy and pg {SHIFT_NEEDS}", grid_scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, ["energy", "pg"], str):
            continue
        pairs = evidence.pair_seeds(slot, found, "energy", "pg")
        if pairs is None:
            continue
        if pairs.unpaired:
            evidence.note(slot, f"{evidence.where(slot)}: seeds {seed_ranges(pairs.unpaired)} have no pair and are "
                                "left out")
        delta = seed_bootstrap(pairs)
        body_rows.append((slot, [slot.task, "PG-SimRL", seed_ranges(pairs.seeds), pct(mean_of(pairs.a)),
                                 pct(mean_of(pairs.b)), delta_text(delta),
                                 pct(delta.prob_positive)]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        f"Table X. Paired-seed bootstrap ({BOOTSTRAP_RESAMPLES:,} resamples) of squared action energy vs action "
        "norm on the action-shift average, %",
        ["Task", "Baseline", "Seeds", "Action energy shift", "Base shift", "Δ [95% CI]", "P(Δ > 0)"], body_rows)
