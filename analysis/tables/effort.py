"""The nominal replay's effort and failure audits (Tables VI, XII-XV): the constructed source-reward exploit, the
per-task effort diagnostics, and the stable-final-state audit.

Table VI (constructed source-reward exploit), over the nominal replay of each method's checkpoints:
  Source     % of episodes with event-based source success (the goal entered at any step)
  Target     % of episodes that pass the stricter final-state evaluator (goal held over the final 5 steps)
  Exploit    % of episodes that score source success through the high-impulse shortcut: the goal was entered
             faster than the task's plausible speed and not held
  Plausible  % of episodes that pass the target evaluator without the high-impulse entry
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import duckdb

from pgsim.analysis.aggregates import TIE_TOLERANCE, family_groups, fetch_aggregates, grid_scope, per_seed_groups
from pgsim.analysis.evidence import Evidence, GridTask, MissingEvidence
from pgsim.analysis.formatting import at_budget, join_and, of_study, pct, pct_pm, pm, seed_list
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import mean_and_sd
from pgsim.analysis.vocabulary import (
    COST_FORMS_COMPARED,
    FAMILY_SHORT_LABELS,
    PAPER_METHOD_LABELS,
    SHORT_METHOD_LABELS,
    STRICT_FAMILIES,
    method_rank,
    paper_label,
)

EFFORT_COLUMNS = (("action_l1", "L1"), ("action_energy", "Energy"), ("action_delta", "Δa"), ("torque_abs", "|τ|"),
                  ("torque_power", "|τ·q̇|"))

# -- Table VI ---------------------------------------------------------------------------------------------------
TABLE_VI_SQL = """
SELECT method,
       count(DISTINCT seed) AS seeds,
       sum(episodes) AS episodes,
       100 * sum(source * episodes) / sum(episodes) AS source,
       100 * sum(stable_successes) / sum(episodes) AS target,
       100 * sum(exploit * episodes) / sum(episodes) AS exploit,
       100 * sum(plausible * episodes) / sum(episodes) AS plausible
FROM {seed_effort}
WHERE exploit IS NOT NULL AND ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
GROUP BY method
"""


def table_vi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    rows = [tuple(row.values()) for row in fetch_aggregates(con, TABLE_VI_SQL, {"study": study, "budget": budget})]
    if not rows:
        where = of_study(study) + at_budget(budget)
        raise MissingEvidence(f"Table VI needs nominal-family episodes{where} of a task with an exploit criterion "
                              "(the toy PointMass1D-v0); the store has none — run dags/toy.yaml")
    rows.sort(key=lambda row: method_rank(row[0]))
    return TableResult(
        "Table VI. Constructed source-reward exploit (nominal replay; % of episodes over all seeds)",
        ["Method", "Seeds", "Episodes", "Source", "Target", "Exploit", "Plausible"],
        [[paper_label(m), seeds, n, src, tgt, exp, pla] for m, seeds, n, src, tgt, exp, pla in rows])


# -- nominal replay effort and the stable-final-state audit: Tables XII-XV --------------------------------------
EFFORT_SQL = """
SELECT study, budget, task, method, seed, episodes, source, stable_successes,
       action_l1, action_energy, action_delta, torque_abs, torque_power
FROM {seed_effort}
WHERE list_contains($methods, method) AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, seed"""


def _effort_row(slot, method: str, per_seed: dict, unmeasured: set[str]) -> list:
    """One method's row: its seeds, source success and each effort column (None, and named in `unmeasured`, where a
    seed has no value)."""
    row = [slot.task, PAPER_METHOD_LABELS[method], seed_list(per_seed), pct_pm(r["source"] for r in per_seed.values())]
    for column, label in EFFORT_COLUMNS:
        values = [r[column] for r in per_seed.values()]
        if any(v is None for v in values):
            unmeasured.add(label)
            row.append(None)
        else:
            row.append(pm(*mean_and_sd(values), digits=2))
    return row


def _effort_table(number: str, task: str) -> Callable[..., TableResult]:
    def table(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
        methods = list(COST_FORMS_COMPARED)
        rows = fetch_aggregates(con, EFFORT_SQL, {"study": study, "budget": budget, "methods": methods})
        groups = per_seed_groups([r for r in rows if r["task"] == task], lambda r: r["method"], lambda r: r)
        scope = [slot for slot in grid_scope(con, study, budget) if slot.task == task]
        evidence = Evidence(number, f"pg, l1 and energy nominal episodes of {task}", scope, study, budget)
        if not scope:
            raise MissingEvidence(f"Table {number} needs pg, l1 and energy nominal episodes of {task}; the store has "
                                  f"no {task} episodes{of_study(study)}{at_budget(budget)}")
        body_rows: list[tuple[GridTask, list[Any]]] = []
        unmeasured: set[str] = set()
        for slot in scope:
            found = groups.get(slot, {})
            present = [m for m in methods if found.get(m)]
            if not present:
                evidence.check(slot, found, methods, str)
                continue
            evidence.accept(slot)
            if len(present) < len(methods):
                evidence.note(slot, f"no {join_and([m for m in methods if m not in present], 'or')} nominal "
                                    f"episodes for {evidence.where(slot)}")
            body_rows += [(slot, _effort_row(slot, method, found[method], unmeasured)) for method in present]
        evidence.raise_if_empty("run dags/paper-131k.yaml")
        extra_notes = [f"— : {join_and(sorted(unmeasured))} not measured for {task}"] if unmeasured else []
        return evidence.result(
            f"Table {number}. {task} per-task effort diagnostics on the nominal replay: source success % and "
            "per-episode effort (action L1, energy, delta; torque proxies), mean ± sd over seeds",
            ["Task", "Method", "Seeds", "Source", *[label for _, label in EFFORT_COLUMNS]], body_rows,
            extra_notes=extra_notes)

    table.__name__ = f"table_{number.lower()}"
    table.__doc__ = f"Table {number}: effort diagnostics of pg, l1 and energy on {task}'s nominal replay."
    return table


table_xii = _effort_table("XII", "PushCube-v1")
table_xiii = _effort_table("XIII", "PullCube-v1")
table_xiv = _effort_table("XIV", "PokeCube-v1")


def _best_strict_row(strict: dict) -> str:
    """The highest per-seed event success over the strict families ({(method, family): {seed: success}}), as
    'PG / True fric., seed 2 (45.0%)'; the first in method, family, seed order on ties; '—' when there is none."""
    candidates = [(value, m, f, seed) for m in COST_FORMS_COMPARED for f in STRICT_FAMILIES
                  for seed, value in sorted(strict.get((m, f), {}).items())]
    if not candidates:
        return "—"
    top = max(c[0] for c in candidates)
    _, m, f, seed = next(c for c in candidates if c[0] >= top - TIE_TOLERANCE)
    return f"{SHORT_METHOD_LABELS[m]} / {FAMILY_SHORT_LABELS[f]}, seed {seed} ({pct(top)}%)"


def table_xv(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XV: the stable-final-state audit of pg, l1 and energy (goal held over the final five steps, nominal
    replay), beside the best strict event-success row (method / family / seed) of the same checkpoints."""
    methods = list(COST_FORMS_COMPARED)
    effort = per_seed_groups(fetch_aggregates(con, EFFORT_SQL, {"study": study, "budget": budget, "methods": methods}),
                             lambda r: r["method"], lambda r: (r["episodes"], r["stable_successes"]))
    strict = family_groups(con, study, budget, methods, STRICT_FAMILIES)
    evidence = Evidence("XV", "pg, l1 and energy nominal episodes", grid_scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = effort.get(slot, {})
        present = [m for m in methods if found.get(m)]
        if not present:
            evidence.check(slot, found, methods, str)
            continue
        evidence.accept(slot)
        checkpoints = [(m, seed) for m in present for seed in sorted(found[m])]
        episodes = sum(found[m][seed][0] for m, seed in checkpoints)
        successes = sum(found[m][seed][1] for m, seed in checkpoints)
        body_rows.append((slot, [slot.task, len(checkpoints), episodes, successes,
                                 pct(successes / episodes), _best_strict_row(strict.get(slot, {}))]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table XV. Stable-final-state audit of pg, l1 and energy: success that requires holding the goal over the "
        "final five steps (nominal replay), beside the best strict event-success row",
        ["Task", "Stable rows", "Stable episodes", "Stable successes", "Stable %", "Best strict event row"], body_rows,
        extra_notes=["stable rows: checkpoints (method × seed); best strict event row: the highest per-seed event "
                     "success over the six strict families"])
