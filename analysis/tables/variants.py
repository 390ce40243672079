"""Methods told apart by what they train with, not by name (Tables VIII, XXI): the action-cost coefficient sweep
(cost form and lambda) and the action-channel domain-randomization checks (train-time DR without an action cost).
Definitions: `pgsim.analysis.tables`."""

from __future__ import annotations

from collections.abc import Callable, Hashable

import duckdb

from pgsim.analysis.aggregates import SHIFT_NEEDS, grid_scope, per_seed_groups, shift_rows, shift_values
from pgsim.analysis.evidence import Evidence, GridTask
from pgsim.analysis.formatting import dr_label, join_and, lambda_label, pct_pm, seed_list
from pgsim.analysis.render import TableResult
from pgsim.analysis.vocabulary import NOMINAL_LAMBDA, method_rank


def one_method_per_key(rows: list[dict], key: Callable[[dict], Hashable | None], evidence: Evidence,
                       same: str) -> list[dict]:
    """Rows of one method per (study, budget, task, key): where several method names train the same thing (a
    custom name beside a built-in), the paper's name (else the first) is shown and the others are named in a note."""
    names: dict[tuple, set[str]] = {}
    for row in rows:
        if key(row) is not None:
            names.setdefault((GridTask(row["study"], row["budget"], row["task"]), key(row)), set()).add(row["method"])
    chosen = {slot_key: min(methods, key=method_rank) for slot_key, methods in names.items()}
    for (slot, _), methods in names.items():
        if len(methods) > 1:
            shown = chosen[(slot, _)]
            evidence.note(slot, f"{evidence.where(slot)}: {join_and(sorted(methods - {shown}))} train with {same} "
                                f"as {shown}; {shown} is shown")
    return [row for row in rows if key(row) is not None
            and chosen[(GridTask(row["study"], row["budget"], row["task"]), key(row))] == row["method"]]


def cost_key(row: dict) -> tuple[str, float] | None:
    """(cost form, lambda) of a method without train-time DR at the step cost scale: how Table VIII tells the
    coefficient sweep apart (a lambda at another cost scale is another coefficient: the episodes' cost_scale)."""
    if row["dr"] is not None or row["cost"] not in ("norm", "l1", "energy") or row["cost_scale"] != "step":
        return None
    return row["cost"], round(float(row["lambda"]), 6)


def table_viii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table VIII: shifted success of norm and L1 at the shared lambda and of energy at every lambda in the store;
    methods are told apart by their cost form and lambda (no train-time DR), not by name."""
    required = [("norm", NOMINAL_LAMBDA), ("l1", NOMINAL_LAMBDA), ("energy", NOMINAL_LAMBDA)]
    labels = {"norm": "norm", "l1": "l1", "energy": "energy"}

    def label(key):
        return f"{labels[key[0]]} (λ={key[1]:g})"

    evidence = Evidence("VIII", "action norm, L1 and energy at λ = 0.05 without DR " + SHIFT_NEEDS,
                        grid_scope(con, study, budget), study, budget)
    rows = one_method_per_key(shift_rows(con, study, budget), cost_key, evidence, "the same cost form and λ")
    groups = per_seed_groups(rows, cost_key, lambda r: r["shift_avg"])
    complete = [slot for slot in evidence.scope if evidence.check(slot, groups.get(slot, {}), required, label)]
    evidence.raise_if_empty("run dags/energy-sweep.yaml")
    lambdas = sorted({key[1] for slot in complete for key in groups[slot] if key[0] == "energy"})
    columns, cells = evidence.grid_columns(complete)
    body, notes = [], evidence.notes()
    for slot in complete:
        found = groups[slot]
        row = [slot.task, *cells(slot)]
        for key in [required[0], required[1], *[("energy", lam) for lam in lambdas]]:
            if found.get(key):
                row.append(pct_pm(found[key].values()))
            else:
                row.append(None)
                notes.append(f"— : no energy (λ={key[1]:g}) episodes for {evidence.where(slot)}")
        body.append(row)
    if lambdas == [NOMINAL_LAMBDA]:
        notes.append("the store has energy at λ = 0.05 only; run dags/energy-sweep.yaml for the coefficient sweep")
    return TableResult(
        "Table VIII. Action-cost coefficient and family check: shifted success % (mean ± sd over seeds); methods by "
        "cost form and λ" + evidence.title_suffix(complete),
        ["Task", *columns, "PG norm", "Action L1", *[f"Energy {lambda_label(lam)}" for lam in lambdas]], body,
        notes)


def dr_key(row: dict) -> str | None:
    """The train-time DR of a method without an action cost: how Table XXI tells the DR settings apart."""
    return row["dr"] if row["cost"] == "none" and row["dr"] is not None else None


def table_xxi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XXI: every action-channel DR setting without an action cost (told apart by its dr column): source,
    shift average and worst shift, mean ± sd over seeds."""
    evidence = Evidence("XXI", f"action-noise DR methods without an action cost {SHIFT_NEEDS}",
                        grid_scope(con, study, budget), study, budget)
    groups = per_seed_groups(one_method_per_key(shift_rows(con, study, budget), dr_key, evidence,
                                                "the same train-time DR"), dr_key, shift_values)
    for slot in evidence.scope:
        if not groups.get(slot):
            evidence.note(slot, f"no DR-only episodes for {evidence.where(slot)}", touch=False)
        else:
            evidence.accept(slot, touch=True)
    evidence.raise_if_empty("run dags/dr-tuning.yaml")
    columns, cells = evidence.grid_columns(evidence.complete)
    body = []
    for slot in evidence.complete:
        for dr in sorted(groups[slot], key=dr_label):
            per_seed = groups[slot][dr]
            values = list(zip(*per_seed.values()))
            body.append([slot.task, *cells(slot), dr_label(dr), seed_list(per_seed), *map(pct_pm, values)])
    return TableResult(
        "Table XXI. Action-channel domain-randomization checks: source, shift avg., worst shift; % mean ± sd over "
        "seeds" + evidence.title_suffix(evidence.complete),
        ["Task", *columns, "Method", "Seeds", "Source", "Shift avg.", "Worst shift"], body,
        evidence.notes())
