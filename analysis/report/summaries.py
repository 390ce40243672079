"""The bundle's own summaries, beside the registry's tables: source success, the replay grid, the paired
bootstrap of the key deltas, the stable-evaluator audit and the visual audit, each as a TableResult."""

from __future__ import annotations

import json
from collections.abc import Callable

import duckdb
import numpy as np

from pgsim.analysis.audit_data import audit_settings
from pgsim.analysis.figures import family_seed_success
from pgsim.analysis.formatting import pct, pm
from pgsim.analysis.report.verdict import (
    VERDICT_METHOD,  # noqa: F401  (report.VERDICT_METHOD, as before)
)
from pgsim.analysis.stats import mean_and_sd, pair_seeds, paired_bootstrap
from pgsim.analysis.tables import (
    MissingEvidence,
    TableResult,
    at_budget,
    largest_budget,
    of_study,
    query_rows,
)
from pgsim.analysis.vocabulary import FAMILY_LABELS, LEARNED_SAFETY_METHOD, encoder_label, method_order
from pgsim.analysis.vocabulary import short_label as label
from pgsim.schema.registry import COST_FORMS, FAMILIES

BOOTSTRAP_RESAMPLES = 10_000


def _pct(mean: float, sd: float) -> str:
    return pm(100 * mean, 100 * sd)  # fractions as '% ± sd', the mean alone where sd is undefined


SOURCE_SQL = """
WITH methods AS (SELECT DISTINCT study, train_cell_id, cost, "lambda", dr FROM episodes
                 WHERE family = 'nominal' AND ($study IS NULL OR study = $study))
SELECT s.task, s.method, s.budget, m.cost, m."lambda" AS "lambda", m.dr, s.seed, s.source
FROM seed_summary s JOIN methods m ON s.study = m.study AND s.train_cell_id = m.train_cell_id
WHERE s.source IS NOT NULL AND ($budget IS NULL OR s.budget = $budget)
ORDER BY s.task, s.budget, s.seed
"""


def source_summary(con: duckdb.DuckDBPyConnection, study: str | None = None,
                   budget: int | None = None) -> TableResult:
    """Per task x method x budget (`budget` only, when given): the reward's cost term, lambda, train-time DR,
    seeds and nominal (source) success, % mean ± sd over seeds."""
    rows = query_rows(con, SOURCE_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence(f"source summary needs nominal-family episodes{of_study(study)}{at_budget(budget)}; "
                              "the store has none — add `nominal` to `replay.families`")
    groups: dict[tuple, list] = {}
    for row in rows:
        key = (row["task"], row["method"], row["budget"], row["cost"], row["lambda"], row["dr"])
        groups.setdefault(key, []).append(row)
    rank = {name: index for index, name in enumerate(method_order(row["method"] for row in rows))}
    body = []
    for (task, method, budget, cost, lam, dr), mine in sorted(groups.items(),
                                                              key=lambda kv: (kv[0][0], kv[0][2], rank[kv[0][1]])):
        seeds = sorted({row["seed"] for row in mine})
        cost_term = "none" if cost == "none" else f"λ·{COST_FORMS.get(cost, cost).split(' (')[0]}"
        body.append([task, label(method), budget, cost_term, f"{lam:g}", _dr_text(dr), ",".join(map(str, seeds)),
                     _pct(*mean_and_sd([row["source"] for row in mine]))])
    return TableResult("Source task: training reward r_t − λ·c(a_t), budget and nominal success (% mean ± sd over "
                       "seeds)", ["Task", "Method", "Budget", "Cost term c", "λ", "Train-time DR", "Seeds",
                                  "Nominal success"], body)


def _dr_text(dr: str | None) -> str:
    if dr is None:
        return "off"
    spec = json.loads(dr)
    scale = spec.get("scale", [1, 1])
    return f"scale {scale[0]:g}–{scale[1]:g}, noise {spec.get('noise', 0):g}"


def replay_summary(con: duckdb.DuckDBPyConnection, study: str | None = None,
                   budget: int | None = None) -> TableResult:
    """Per task x method at `budget` (default: the study's largest), per replay family: mean over seeds of the
    family success (variants weighted equally) and, in brackets, of the worst variant."""
    budget = budget if budget is not None else largest_budget(con, study)
    rows = family_seed_success(con, list(FAMILIES), study, budget)
    if not any(row["family"] != "nominal" for row in rows):
        raise MissingEvidence(f"held-out replay summary needs episodes of a shifted family{of_study(study)}"
                              f"{at_budget(budget)}; the store has only nominal replay (or none) — add shift "
                              "families to `replay.families`")
    families = [f for f in FAMILIES if any(row["family"] == f for row in rows)]
    cells: dict[tuple, dict[str, list]] = {}
    budgets: dict[str, int] = {}
    for row in rows:
        cell = cells.setdefault((row["task"], row["method"]), {}).setdefault(row["family"], [])
        cell.append((row["success"], row["worst"]))
        budgets[row["task"]] = row["budget"]
    body = []
    for task in sorted(budgets):
        for method in method_order(m for t, m in cells if t == task):
            line = [task, label(method), budgets[task]]
            for family in families:
                values = cells[task, method].get(family)
                if not values:
                    line.append("—")
                elif family == "nominal":
                    line.append(pct(np.mean([v[0] for v in values])))
                else:
                    line.append(f"{pct(np.mean([v[0] for v in values]))} "
                                f"({pct(np.mean([v[1] for v in values]))})")
            body.append(line)
    return TableResult("Held-out replay: event success per family, % mean over seeds (worst variant in brackets), "
                       f"at {budget:,} steps", ["Task", "Method", "Budget",
                                                         *(FAMILY_LABELS.get(f, f) for f in families)],
                       body)


def bootstrap_summary(con: duckdb.DuckDBPyConnection, study: str | None = None,
                      budget: int | None = None) -> TableResult:
    """Per task x budget (`budget` only, when given): every method against PG-SimRL (vanilla when there is no pg)
    on the action-shift average, paired by seed: mean delta (pp), 95% paired-seed bootstrap interval, P(delta > 0)."""
    per: dict[tuple, dict[tuple, float]] = {}
    for row in family_seed_success(con, ["action_shift"], study, budget):
        per.setdefault((row["task"], row["budget"], row["method"]), {})[row["study"], row["seed"]] = row["success"]
    body = []
    for task, budget in sorted({(t, b) for t, b, _ in per}):
        methods = method_order(m for t, b, m in per if (t, b) == (task, budget))
        baseline = next((m for m in (LEARNED_SAFETY_METHOD, "vanilla") if m in methods), None)
        if baseline is None:
            continue
        base = per[task, budget, baseline]
        for method in methods:
            mine = per[task, budget, method]
            paired = pair_seeds(mine, base)
            if method == baseline or len(paired.seeds) < 2:
                continue
            a, b = np.array(paired.a), np.array(paired.b)
            # A fresh generator per row: each interval is reproducible on its own, whatever else the store holds.
            result = paired_bootstrap(100 * a, 100 * b, BOOTSTRAP_RESAMPLES, rng=np.random.default_rng(0))
            body.append([task, budget, label(method), label(baseline), len(paired.seeds), pct(a.mean()),
                         pct(b.mean()), f"{result.mean_delta:+.1f} [{result.low:+.1f}, {result.high:+.1f}]",
                         pct(result.prob_positive)])
    if not body:
        raise MissingEvidence(f"paired-seed bootstrap needs action_shift episodes of pg (or vanilla) and another "
                              f"method on two or more shared seeds{of_study(study)}{at_budget(budget)}; the store has "
                              "none")
    return TableResult(f"Paired-seed bootstrap on the action-shift average ({BOOTSTRAP_RESAMPLES:,} resamples of "
                       "the seeds; pp)", ["Task", "Budget", "Method", "Baseline", "Seeds", "Method shift",
                                          "Base shift", "Δ [95% CI]", "P(Δ > 0) %"], body)


STABLE_SQL = """
SELECT task, method, count(*) AS episodes, count(DISTINCT family) AS families,
       100 * avg(success_once::DOUBLE) AS event, 100 * avg(stable_success::DOUBLE) AS stable,
       100 * avg((success_once AND NOT stable_success)::DOUBLE) AS transient
FROM episodes WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
GROUP BY task, method
"""


def stable_audit(con: duckdb.DuckDBPyConnection, study: str | None = None,
                 budget: int | None = None) -> TableResult:
    """Per task x method over every replayed episode (at `budget`, when given): event (source-style) success,
    stable-final-state success (goal held over the final 5 steps) and transient success (event success that did
    not hold), %."""
    rows = query_rows(con, STABLE_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence(f"stable-state audit needs episodes{of_study(study)}{at_budget(budget)}; the store "
                              "has none")
    rank = {name: index for index, name in enumerate(method_order(row["method"] for row in rows))}
    rows.sort(key=lambda row: (row["task"], rank[row["method"]]))
    return TableResult("Stable-final-state audit over all replay families (% of episodes)",
                       ["Task", "Method", "Episodes", "Families", "Event success", "Stable success",
                        "Transient (event, not held)"],
                       [[r["task"], label(r["method"]), r["episodes"], r["families"], r["event"], r["stable"],
                         r["transient"]] for r in rows])


VISUAL_SQL = """
SELECT task, method, family, count(visual_cost) AS scored, avg(visual_cost) AS cost,
       100 * avg(success_once::DOUBLE) FILTER (WHERE visual_cost IS NOT NULL) AS event
FROM episodes WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
GROUP BY task, method, family HAVING count(visual_cost) > 0
"""


def visual_audit(con: duckdb.DuckDBPyConnection, study: str | None = None,
                 budget: int | None = None) -> TableResult:
    """Per task x method x family (at `budget`, when given): mean visual cost (kNN distance to the
    successful-nominal manifold) of the scored episodes, beside their event success."""
    rows = query_rows(con, VISUAL_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence(f"visual audit needs episodes with a visual_cost{of_study(study)}{at_budget(budget)}; "
                              "none has one — no audit: section has scored this store's replays")
    rank = {name: index for index, name in enumerate(method_order(row["method"] for row in rows))}
    order = {name: index for index, name in enumerate(FAMILIES)}
    rows.sort(key=lambda r: (r["task"], rank[r["method"]], order.get(r["family"], len(order))))
    encoders = sorted({encoder_label(s.encoder) for s in audit_settings(con, study).values()})
    return TableResult(f"Visual audit ({', '.join(encoders) or 'encoder unknown'}): mean visual cost (higher = less "
                       "like successful nominal rollouts)",
                       ["Task", "Method", "Family", "Scored episodes", "Mean visual cost", "Event success %"],
                       [[r["task"], label(r["method"]), r["family"], r["scored"], f"{r['cost']:.3f}", r["event"]]
                        for r in rows])


SUMMARIES: dict[str, tuple[str, Callable[..., TableResult]]] = {
    "source summary": ("source", source_summary),
    "held-out replay summary": ("replay", replay_summary),
    "paired-seed bootstrap": ("uncertainty", bootstrap_summary),
    "stable-state audit": ("failures", stable_audit),
    "visual audit": ("failures", visual_audit),
}
