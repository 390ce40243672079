"""What every table reads: the per-seed aggregate views (schema/views.py), materialized once per connection, the
scope of (study, budget, task) grids, per-seed groups of their rows, the study's budgets, and the settings the
tables share (the paired-seed bootstrap, the tie tolerance)."""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable
from typing import Any

import duckdb
import numpy as np

from pgsim.analysis.evidence import GridTask
from pgsim.analysis.formatting import join_and
from pgsim.analysis.stats import PairedBootstrap, SeedPairs, paired_bootstrap
from pgsim.analysis.vocabulary import task_rank
from pgsim.errors import AnalysisError
from pgsim.schema.views import AGGREGATE_SELECTS, materialized_aggregate_sql

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
"""Each comparison draws its resamples from `numpy.random.default_rng(BOOTSTRAP_SEED)`, so every interval is
reproducible and does not depend on which other rows the store has."""
TIE_TOLERANCE = 1e-9


def seed_bootstrap(pairs: SeedPairs) -> PairedBootstrap:
    """The tables' paired-seed bootstrap of pairs.a - pairs.b: BOOTSTRAP_RESAMPLES from a fresh fixed generator."""
    return paired_bootstrap(list(pairs.a), list(pairs.b), BOOTSTRAP_RESAMPLES,
                            rng=np.random.default_rng(BOOTSTRAP_SEED))


def mean_of(values: Iterable[float]) -> float:
    return float(np.mean(list(values)))


# -- the per-seed aggregates, materialized once per connection --------------------------------------------------
MATERIALIZED_PREFIX = "pgsim_tables_"
"""The aggregate views are read into temp tables `pgsim_tables_<view>` on a connection's first table, with the
same SQL as the views: one scan of the store per connection instead of one per table."""


def _relation(name: str) -> str:
    return MATERIALIZED_PREFIX + name


def materialize_aggregates(con: duckdb.DuckDBPyConnection) -> None:
    """Create the temp tables of every aggregate view unless this connection has them already."""
    count_row = con.execute("SELECT count(*) FROM duckdb_tables() WHERE temporary AND table_name = ?",
                            [_relation("seed_effort")]).fetchone()
    assert count_row is not None  # count(*) gives one row
    (present,) = count_row
    if present:
        return
    for name in AGGREGATE_SELECTS:
        con.execute(materialized_aggregate_sql(name, MATERIALIZED_PREFIX))


def query_rows(con: duckdb.DuckDBPyConnection, sql: str, params: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of one query as dicts by column name."""
    cursor = con.execute(sql, params)
    names = [column[0] for column in cursor.description]
    return [dict(zip(names, values)) for values in cursor.fetchall()]


def fetch_aggregates(con: duckdb.DuckDBPyConnection, sql: str, params: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of `sql`, whose {view} names (e.g. {seed_summary}) read the materialized aggregates."""
    materialize_aggregates(con)
    return query_rows(con, sql.format(**{name: _relation(name) for name in AGGREGATE_SELECTS}), params)


# -- scope and per-seed groups ------------------------------------------------------------------------------------
SCOPE_SQL = """
SELECT DISTINCT study, budget, task FROM {variant_success}
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)"""


def sorted_scope(scope: Iterable[GridTask]) -> list[GridTask]:
    return sorted(scope, key=lambda g: (task_rank(g.task), g.study, g.budget))


def grid_scope(con, study: str | None, budget: int | None) -> list[GridTask]:
    """Every (study, budget, task) with replay episodes, in the tables' row order."""
    rows = fetch_aggregates(con, SCOPE_SQL, {"study": study, "budget": budget})
    return sorted_scope(GridTask(r["study"], r["budget"], r["task"]) for r in rows)


def per_seed_groups(rows: list[dict], key: Callable[[dict], Hashable | None], value: Callable[[dict], Any],
                    extra: Callable[[dict], Hashable] | None = None) -> dict:
    """{GridTask: {key: {seed: value}}} (or {GridTask: {(key, extra): {seed: value}}}); rows whose key is None
    are skipped."""
    groups: dict = {}
    for row in rows:
        method = key(row)
        if method is None:
            continue
        slot = GridTask(row["study"], row["budget"], row["task"])
        name = method if extra is None else (method, extra(row))
        groups.setdefault(slot, {}).setdefault(name, {})[row["seed"]] = value(row)
    return groups


def by_name(methods: Iterable[str]) -> Callable[[dict], str | None]:
    """A group key: the row's method when it is one of `methods`, else None (skipped)."""
    wanted = set(methods)
    return lambda row: row["method"] if row["method"] in wanted else None


def method_of(key: tuple[str, str]) -> str:
    """The method of a (method, family) key."""
    return key[0]


# -- the action-shift rows: source, shift average, worst shift per seed -------------------------------------------
SHIFT_SQL = """
SELECT study, budget, task, method, cost, "lambda", dr, cost_scale, seed, source, shift_avg, worst_shift
FROM {seed_summary}
WHERE source IS NOT NULL AND shift_avg IS NOT NULL AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, seed"""
SHIFT_NEEDS = "(nominal and action_shift replays)"


def shift_rows(con, study: str | None, budget: int | None) -> list[dict]:
    return fetch_aggregates(con, SHIFT_SQL, {"study": study, "budget": budget})


def shift_values(row: dict) -> tuple[float, float, float]:
    return row["source"], row["shift_avg"], row["worst_shift"]


# -- strict replay: event success per family ------------------------------------------------------------------
FAMILY_SQL = """
SELECT study, budget, task, method, family, seed, success
FROM {family_success}
WHERE list_contains($families, family) AND list_contains($methods, method) AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, family, seed"""


def family_groups(con, study: str | None, budget: int | None, methods: Iterable[str],
                  families: Iterable[str]) -> dict:
    """{GridTask: {(method, family): {seed: success}}}, success = the mean over the family's variants."""
    rows = fetch_aggregates(con, FAMILY_SQL, {"study": study, "budget": budget, "methods": list(methods),
                                              "families": list(families)})
    return per_seed_groups(rows, lambda r: r["method"], lambda r: r["success"], extra=lambda r: r["family"])


# -- studies and budgets ------------------------------------------------------------------------------------------
def store_studies(con: duckdb.DuckDBPyConnection) -> list[str]:
    """The studies the store has episodes of."""
    return [row["study"] for row in
            fetch_aggregates(con, "SELECT DISTINCT study FROM {variant_success} ORDER BY study", {})]


def study_budgets(con: duckdb.DuckDBPyConnection, study: str | None = None) -> list[int]:
    """The training budgets the study (every study with None) has replay episodes at, ascending."""
    return sorted({slot.budget for slot in grid_scope(con, study, None)})


class UnknownBudget(AnalysisError, ValueError):
    """A budget the study has no replay episodes at; the message (one line) lists those it has."""


def check_budget(con: duckdb.DuckDBPyConnection, study: str | None, budget: int) -> int:
    """`budget`, if the study has replay episodes at it; else UnknownBudget naming the budgets it has."""
    budgets = study_budgets(con, study)
    if budget not in budgets:
        held = (f"it has {join_and([f'{b:,}' for b in budgets])} steps" if budgets
                else "it has no replay episodes at all")
        raise UnknownBudget(f"budget {budget:,} steps: study{f' {study!r}' if study else ''} has no replay episodes "
                            f"there; {held} (pass one of them to --budget)")
    return budget


def largest_budget(con: duckdb.DuckDBPyConnection, study: str | None = None) -> int | None:
    """The budget a single-budget view of the study shows unless told otherwise: its largest (the completed run).
    Tables XVI and XVII, the figures and the report all default to it; None when there are no episodes."""
    budgets = study_budgets(con, study)
    return budgets[-1] if budgets else None


def which_budget(con, study: str | None, budget: int) -> str:
    """'the largest budget, 262,144 steps', or 'budget 131,072 steps' when another was asked for."""
    largest = "the largest budget, " if budget == largest_budget(con, study) else "budget "
    return f"{largest}{budget:,} steps"
