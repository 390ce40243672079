"""The paper's tables from the store: SQL pulls per-seed arrays from the aggregate views (schema/views.py), the
pure statistics of `pgsim.analysis.stats` turn them into rows.

Definitions (paper Sec. III-IV and the table captions):
  source         a checkpoint's nominal-replay event success (`success_once`)
  shift avg.     the mean over the five `action_shift` variants; worst shift: the minimum over them
  strict target  event success per strict replay family (nominal, action_ood, friction_proxy, true_friction,
                 restitution, geometry), the mean over the family's variants; the all-zero stable-final-state
                 evaluator (`stable_success`) is left out of the strict targets and audited on its own (Table XV)
  ±              the sample sd across seeds of the per-seed values
  Δ [95% CI]     paired-seed bootstrap of the mean per-seed difference: 10,000 resamples from a fixed generator seed
Methods are the paper's names (vanilla, smooth, dr, pg, pg+dr, l1, energy), except where the paper varies lambda or
DR (Tables VIII, XXI): there the cost, lambda and dr columns identify them.

Every table is computed per study and training budget (a "grid"); when a store holds several, the rows say which.
A table given a `budget` shows that budget only (the report passes the one its figures are drawn at).
A task whose inputs are incomplete is named in a note under the table; a table with no complete task raises
MissingEvidence naming what is missing, never a row of zeros.

Table VI (constructed source-reward exploit), over the nominal replay of each method's checkpoints:
  Source     % of episodes with event-based source success (the goal entered at any step)
  Target     % of episodes that pass the stricter final-state evaluator (goal held over the final 5 steps)
  Exploit    % of episodes that score source success through the high-impulse shortcut: the goal was entered
             faster than the task's plausible speed and not held
  Plausible  % of episodes that pass the target evaluator without the high-impulse entry
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Iterable

import duckdb
import numpy as np

from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import mean_and_sd, paired_bootstrap, selector_regret, spearman, win_counts
from pgsim.analysis.vocabulary import (COST_FORM_LABELS, COST_FORMS_COMPARED, FAMILY_LABELS, FAMILY_SHORT_LABELS,
                                       NOMINAL_LAMBDA, ORIGINAL_NON_PG, PAPER_METHOD_LABELS,
                                       SHORT_METHOD_LABELS, STRICT_FAMILIES, TABLE_III_COST_FORMS,
                                       TRUE_DYNAMICS_FAMILIES, method_rank, paper_label, short_label, task_rank)
from pgsim.schema.views import AGGREGATE_SELECTS, materialized_aggregate_sql

BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
"""Each comparison draws its resamples from `numpy.random.default_rng(BOOTSTRAP_SEED)`, so every interval is
reproducible and does not depend on which other rows the store has."""
HIGH_VARIANCE_RATIO = 0.5
"""Table II says "high variance" when the best form's seed sd exceeds this share of its mean."""
TIE_TOLERANCE = 1e-9
EFFORT_COLUMNS = (("action_l1", "L1"), ("action_energy", "Energy"), ("action_delta", "Δa"), ("torque_abs", "|τ|"),
                  ("torque_power", "|τ·q̇|"))


class MissingEvidence(LookupError):
    """A table's inputs are not in the store; the message names what is missing."""


# -- formatting helpers -----------------------------------------------------------------------------------------
def _pm(mean: float, sd: float | None, digits: int = 1) -> str:
    if sd is None or np.isnan(sd):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _pct_pm(values: Iterable[float]) -> str:
    """% mean ± sample sd across seeds of fractions."""
    mean, sd = mean_and_sd(list(values))
    return _pm(100 * mean, 100 * sd)


def _signed(fraction: float) -> str:
    return f"{round(100 * fraction, 1) + 0.0:+.1f}"  # + 0.0 turns a rounded -0.0 into 0.0


def _delta_text(bootstrap) -> str:
    return f"{_signed(bootstrap.mean_delta)} [{_signed(bootstrap.low)}, {_signed(bootstrap.high)}]"


def _seed_list(seeds: Iterable[int]) -> str:
    return ",".join(str(s) for s in sorted(seeds))


def _seed_ranges(seeds: Iterable[int]) -> str:
    """0-4, or 0-2,5,7-9: the compact form messages and Table X use."""
    ordered, parts = sorted(seeds), []
    for seed in ordered:
        if parts and seed == parts[-1][1] + 1:
            parts[-1][1] = seed
        else:
            parts.append([seed, seed])
    return ",".join(f"{a}" if a == b else f"{a}-{b}" for a, b in parts)


def _join_and(items: list[str], word: str = "and") -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + f" {word} " + items[-1]


def _bootstrap(a: list[float], b: list[float]):
    return paired_bootstrap(a, b, BOOTSTRAP_RESAMPLES, rng=np.random.default_rng(BOOTSTRAP_SEED))


def _dr_label(dr: str) -> str:
    spec = json.loads(dr)
    low, high = spec.get("scale", [1.0, 1.0])
    return f"Domain rand.({low:g}-{high:g},n={spec.get('noise', 0.0):g})"


def _lambda_label(lam: float) -> str:
    return f"{lam:.2f}" if round(lam, 2) == lam else f"{lam:g}"


# -- the per-seed aggregates, materialized once per connection --------------------------------------------------
MATERIALIZED_PREFIX = "pgsim_tables_"
"""The aggregate views are read into temp tables `pgsim_tables_<view>` on a connection's first table, with the
same SQL as the views: one scan of the store per connection instead of one per table."""


def _relation(name: str) -> str:
    return MATERIALIZED_PREFIX + name


def materialize_aggregates(con: duckdb.DuckDBPyConnection) -> None:
    """Create the temp tables of every aggregate view unless this connection has them already."""
    (present,) = con.execute("SELECT count(*) FROM duckdb_tables() WHERE temporary AND table_name = ?",
                             [_relation("seed_effort")]).fetchone()
    if present:
        return
    for name in AGGREGATE_SELECTS:
        con.execute(materialized_aggregate_sql(name, MATERIALIZED_PREFIX))


def query_rows(con: duckdb.DuckDBPyConnection, sql: str, params: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of one query as dicts by column name."""
    cursor = con.execute(sql, params)
    names = [column[0] for column in cursor.description]
    return [dict(zip(names, values)) for values in cursor.fetchall()]


def of_study(study: str | None) -> str:
    """' of study 'x'' for a message, or nothing when all studies are in scope."""
    return f" of study {study!r}" if study else ""


def at_budget(budget: int | None) -> str:
    """' at 131,072 steps' for a message, or nothing when every budget is in scope."""
    return f" at {budget:,} steps" if budget is not None else ""


def _fetch(con: duckdb.DuckDBPyConnection, sql: str, params: dict[str, Any]) -> list[dict[str, Any]]:
    materialize_aggregates(con)
    return query_rows(con, sql.format(**{name: _relation(name) for name in AGGREGATE_SELECTS}), params)


@dataclass(frozen=True)
class GridTask:
    """Where a table row's evidence comes from: one task of one study at one training budget."""

    study: str
    budget: int
    task: str


def _sorted_scope(scope: Iterable[GridTask]) -> list[GridTask]:
    return sorted(scope, key=lambda g: (task_rank(g.task), g.study, g.budget))


SCOPE_SQL = """
SELECT DISTINCT study, budget, task FROM {variant_success}
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)"""


def _scope(con, study: str | None, budget: int | None) -> list[GridTask]:
    rows = _fetch(con, SCOPE_SQL, {"study": study, "budget": budget})
    return _sorted_scope(GridTask(r["study"], r["budget"], r["task"]) for r in rows)


def _group(rows: list[dict], key: Callable[[dict], Hashable | None], value: Callable[[dict], Any],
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


class Evidence:
    """What a table found for each (study, budget, task) in scope: complete ones, and a message for each other.

    A grid (study, budget) holding none of a table's inputs is left out of its notes: a store with several studies
    would otherwise list every study that never meant to feed the table. When no task is complete, the error
    names them all.
    """

    def __init__(self, table: str, needs: str, scope: list[GridTask], study: str | None,
                 budget: int | None = None):
        self.table, self.needs, self.scope, self.study, self.budget = table, needs, scope, study, budget
        self.many_grids = len({(g.study, g.budget) for g in scope}) > 1
        self.complete: list[GridTask] = []
        self.missing: list[tuple[GridTask, str]] = []
        self.touched: set[tuple[str, int]] = set()

    def where(self, slot: GridTask) -> str:
        return f"{slot.task} ({slot.study}, {slot.budget:,} steps)" if self.many_grids else slot.task

    def check(self, slot: GridTask, found: dict, required: list, label: Callable[[Any], str] = str,
              subject: str | None = None, by_family: bool = False) -> bool:
        """Whether `found` ({key: {seed: ...}}) has seeds of every `required` key; if not, remember why.

        Keys are methods (named by `label`), or with `by_family` (method, family) pairs, described per method.
        """
        if any(found.get(key) for key in required):
            self.touched.add((slot.study, slot.budget))
        absent = [key for key in required if not found.get(key)]
        if not absent:
            self.complete.append(slot)
            return True
        subject = subject or self.where(slot)
        if by_family:
            methods = list(dict.fromkeys(key[0] for key in required))
            gaps = {m: [key[1] for key in absent if key[0] == m] for m in methods}
            whole = [m for m in methods if len(gaps[m]) == len([k for k in required if k[0] == m])]
            parts = ([f"no {_join_and(whole, 'or')} episodes for {subject}"] if whole else [])
            same_gap: dict[tuple, list[str]] = {}
            for m in methods:
                if gaps[m] and m not in whole:
                    same_gap.setdefault(tuple(gaps[m]), []).append(m)
            parts += [f"no {_join_and(list(gap), 'or')} episodes of {_join_and(names)} for {subject}"
                      for gap, names in same_gap.items()]
            present = [m for m in methods if not gaps[m]]
            seeds = {m: set().union(*(found[k] for k in required if k[0] == m)) for m in present}
            message = ", ".join(parts)
        else:
            present = [key for key in required if found.get(key)]
            seeds = {key: found[key] for key in present}
            message = f"no {_join_and([label(key) for key in absent], 'or')} episodes for {subject}"
        there = ", ".join(f"seeds {_seed_ranges(seeds[key])} of {label(key) if not by_family else key}"
                          for key in present)
        self.missing.append((slot, message + (f" ({there} are there)" if there else "")))
        return False

    def note(self, slot: GridTask, message: str, touch: bool = True) -> None:
        """Remember why `slot` is not shown; `touch`: the slot has some of the table's inputs."""
        if touch:
            self.touched.add((slot.study, slot.budget))
        self.missing.append((slot, message))

    def notes(self) -> list[str]:
        return [f"not shown: {message}" for slot, message in self.missing
                if (slot.study, slot.budget) in self.touched]

    def raise_if_empty(self, hint: str = "") -> None:
        """MissingEvidence unless some task is complete; `hint` (the study to run) is added when the store has no
        episodes in scope at all."""
        if self.complete:
            return
        if not self.scope:
            raise MissingEvidence(f"Table {self.table} needs {self.needs}; the store has no episodes"
                                  f"{of_study(self.study)}{at_budget(self.budget)}"
                                  + (f" ({hint})" if hint else ""))
        tasks = list(dict.fromkeys(self.where(slot) for slot, _ in self.missing))
        raise MissingEvidence(f"Table {self.table} needs {self.needs} on {_join_and(tasks)}: the store has "
                              + "; ".join(message for _, message in self.missing))

    def grid_columns(self, slots: list[GridTask]) -> tuple[list[str], Callable[[GridTask], list]]:
        """Study / Budget columns when the shown rows span several; the title says them otherwise."""
        studies, budgets = {s.study for s in slots}, {s.budget for s in slots}
        columns = (["Study"] if len(studies) > 1 else []) + (["Budget"] if len(budgets) > 1 else [])

        def cells(slot: GridTask) -> list:
            return ([slot.study] if len(studies) > 1 else []) + ([slot.budget] if len(budgets) > 1 else [])

        return columns, cells

    def result(self, title: str, columns: list[str], body_rows: list[tuple[GridTask, list]],
               extra_notes: Iterable[str] = (), leading: int = 1) -> TableResult:
        """The table of the complete tasks' rows: Study / Budget columns after the first `leading` columns when
        the rows span several (the title names them otherwise), and the notes on what was left out."""
        slots = [slot for slot, _ in body_rows]
        grid, cells = self.grid_columns(slots)
        return TableResult(title + self.title_suffix(slots), [*columns[:leading], *grid, *columns[leading:]],
                           [[*row[:leading], *cells(slot), *row[leading:]] for slot, row in body_rows],
                           self.notes() + list(extra_notes))

    def title_suffix(self, slots: list[GridTask]) -> str:
        studies, budgets = sorted({s.study for s in slots}), sorted({s.budget for s in slots})
        parts = [studies[0]] if len(studies) == 1 else []
        parts += [f"{budgets[0]:,} steps"] if len(budgets) == 1 else []
        return f" ({', '.join(parts)})" if parts else ""


def _mean(values: Iterable[float]) -> float:
    return float(np.mean(list(values)))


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
    rows = [tuple(row.values()) for row in _fetch(con, TABLE_VI_SQL, {"study": study, "budget": budget})]
    if not rows:
        where = of_study(study) + at_budget(budget)
        raise MissingEvidence(f"Table VI needs nominal-family episodes{where} of a task with an exploit criterion "
                              "(the toy PointMass1D-v0); the store has none — run dags/toy.yaml")
    rows.sort(key=lambda row: method_rank(row[0]))
    return TableResult(
        "Table VI. Constructed source-reward exploit (nominal replay; % of episodes over all seeds)",
        ["Method", "Seeds", "Episodes", "Source", "Target", "Exploit", "Plausible"],
        [[paper_label(m), seeds, n, src, tgt, exp, pla] for m, seeds, n, src, tgt, exp, pla in rows])


# -- the action-shift grid: Tables I, II, VII, VIII, X, XVI, XVII, XXI ------------------------------------------
SHIFT_SQL = """
SELECT study, budget, task, method, cost, "lambda", dr, seed, source, shift_avg, worst_shift
FROM {seed_summary}
WHERE source IS NOT NULL AND shift_avg IS NOT NULL AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, seed"""
SHIFT_NEEDS = "(nominal and action_shift replays)"


def _shift_rows(con, study: str | None, budget: int | None) -> list[dict]:
    return _fetch(con, SHIFT_SQL, {"study": study, "budget": budget})


def _shift_values(row: dict) -> tuple[float, float, float]:
    return row["source"], row["shift_avg"], row["worst_shift"]


def _by_name(methods: Iterable[str]) -> Callable[[dict], str | None]:
    wanted = set(methods)
    return lambda row: row["method"] if row["method"] in wanted else None


def table_i(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table I: best of vanilla / smooth / dr, pg and energy shifted success; energy − pg by paired bootstrap."""
    methods = [*ORIGINAL_NON_PG, "pg", "energy"]
    groups = _group(_shift_rows(con, study, budget), _by_name(methods), lambda r: r["shift_avg"])
    evidence = Evidence("I", f"{_join_and(methods)} {SHIFT_NEEDS}", _scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, methods, str):
            continue
        means = {m: _mean(found[m].values()) for m in methods}
        best = max(ORIGINAL_NON_PG, key=lambda m: means[m])  # the first in paper order on ties
        pairs = sorted(set(found["energy"]) & set(found["pg"]))
        if not pairs:
            evidence.complete.remove(slot)
            evidence.note(slot, f"no seed of energy pairs with pg for {evidence.where(slot)} (energy seeds "
                                f"{_seed_ranges(found['energy'])}, pg seeds {_seed_ranges(found['pg'])})")
            continue
        delta = _bootstrap([found["energy"][s] for s in pairs], [found["pg"][s] for s in pairs])
        body_rows.append((slot, [slot.task, f"{100 * means[best]:.1f} ({SHORT_METHOD_LABELS[best]})",
                                 f"{100 * means['pg']:.1f}", f"{100 * means['energy']:.1f}", _delta_text(delta)]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table I. Main action-shift result: shifted success % (mean over seeds); best original non-PG = strongest "
        "of vanilla, smooth, dr; energy − PG by paired-seed bootstrap [95% CI]",
        ["Task", "Best original non-PG", "PG action norm", "Action energy", "Energy − PG"], body_rows)


def table_ii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table II: shifted success of the three cost forms at the shared lambda, mean ± sd over seeds."""
    methods = list(COST_FORMS_COMPARED)
    groups = _group(_shift_rows(con, study, budget), _by_name(methods), lambda r: r["shift_avg"])
    evidence = Evidence("II", f"{_join_and(methods)} {SHIFT_NEEDS}", _scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, methods, str):
            continue
        stats = {m: mean_and_sd(list(found[m].values())) for m in methods}
        top = max(stats[m][0] for m in methods)
        leaders = [m for m in methods if stats[m][0] >= top - TIE_TOLERANCE]
        if len(leaders) > 1:
            takeaway = f"{_join_and([COST_FORM_LABELS[m] for m in leaders])} tie"
        else:
            mean, sd = stats[leaders[0]]
            noisy = not np.isnan(sd) and sd > HIGH_VARIANCE_RATIO * mean
            takeaway = f"{COST_FORM_LABELS[leaders[0]]} best" + (", high variance" if noisy else "")
        body_rows.append((slot, [slot.task] + [_pm(100 * stats[m][0], 100 * stats[m][1]) for m in methods]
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
    rows = _fetch(con, TABLE_VII_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence("Table VII needs nominal and action_shift episodes of the same checkpoints; the store "
                              f"has none{at_budget(budget)} (run a study whose replay families include both)")
    rows.sort(key=lambda r: (r["task"], r["budget"], r["study"], method_rank(r["method"])))
    many_studies = len({r["study"] for r in rows}) > 1
    body = [[r["task"], *([r["study"]] if many_studies else []), paper_label(r["method"]),
             r["budget"], ",".join(map(str, r["seeds"])), _pm(r["source"], r["source_sd"]),
             _pm(r["shift"], r["shift_sd"]), _pm(r["worst"], r["worst_sd"])] for r in rows]
    return TableResult("Table VII. Action-shift grid: source, shift average (5 variants, nominal excluded), worst "
                       "shift; % mean ± sd over seeds",
                       ["Task", *(["Study"] if many_studies else []), "Method", "Budget", "Seeds", "Source",
                        "Shift avg.", "Worst shift"], body)


def _one_method_per_key(rows: list[dict], key: Callable[[dict], Hashable | None], evidence: Evidence,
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
            evidence.note(slot, f"{evidence.where(slot)}: {_join_and(sorted(methods - {shown}))} train with {same} "
                                f"as {shown}; {shown} is shown")
    return [row for row in rows if key(row) is not None
            and chosen[(GridTask(row["study"], row["budget"], row["task"]), key(row))] == row["method"]]


def _cost_key(row: dict) -> tuple[str, float] | None:
    """(cost form, lambda) of a method without train-time DR: how Table VIII tells the coefficient sweep apart."""
    if row["dr"] is not None or row["cost"] not in ("norm", "l1", "energy"):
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
                        _scope(con, study, budget), study, budget)
    rows = _one_method_per_key(_shift_rows(con, study, budget), _cost_key, evidence, "the same cost form and λ")
    groups = _group(rows, _cost_key, lambda r: r["shift_avg"])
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
                row.append(_pct_pm(found[key].values()))
            else:
                row.append(None)
                notes.append(f"— : no energy (λ={key[1]:g}) episodes for {evidence.where(slot)}")
        body.append(row)
    if lambdas == [NOMINAL_LAMBDA]:
        notes.append("the store has energy at λ = 0.05 only; run dags/energy-sweep.yaml for the coefficient sweep")
    return TableResult(
        "Table VIII. Action-cost coefficient and family check: shifted success % (mean ± sd over seeds); methods by "
        "cost form and λ" + evidence.title_suffix(complete),
        ["Task", *columns, "PG norm", "Action L1", *[f"Energy {_lambda_label(lam)}" for lam in lambdas]], body,
        notes)


def table_x(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table X: paired-seed bootstrap of energy vs PG (action norm) on the shift average."""
    groups = _group(_shift_rows(con, study, budget), _by_name(["energy", "pg"]), lambda r: r["shift_avg"])
    evidence = Evidence("X", f"energy and pg {SHIFT_NEEDS}", _scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, ["energy", "pg"], str):
            continue
        pairs = sorted(set(found["energy"]) & set(found["pg"]))
        if not pairs:
            evidence.complete.remove(slot)
            evidence.note(slot, f"no seed of energy pairs with pg for {evidence.where(slot)} (energy seeds "
                                f"{_seed_ranges(found['energy'])}, pg seeds {_seed_ranges(found['pg'])})")
            continue
        unpaired = (set(found["energy"]) | set(found["pg"])) - set(pairs)
        if unpaired:
            evidence.note(slot, f"{evidence.where(slot)}: seeds {_seed_ranges(unpaired)} have no pair and are "
                                "left out")
        energy, pg = [found["energy"][s] for s in pairs], [found["pg"][s] for s in pairs]
        delta = _bootstrap(energy, pg)
        body_rows.append((slot, [slot.task, "PG-SimRL", _seed_ranges(pairs), f"{100 * _mean(energy):.1f}",
                                 f"{100 * _mean(pg):.1f}", _delta_text(delta), f"{100 * delta.prob_positive:.1f}"]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        f"Table X. Paired-seed bootstrap ({BOOTSTRAP_RESAMPLES:,} resamples) of squared action energy vs action "
        "norm on the action-shift average, %",
        ["Task", "Baseline", "Seeds", "Action energy shift", "Base shift", "Δ [95% CI]", "P(Δ > 0)"], body_rows)


def table_xxi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XXI: every action-channel DR setting without an action cost (told apart by its dr column): source,
    shift average and worst shift, mean ± sd over seeds."""
    def dr_key(row):
        return row["dr"] if row["cost"] == "none" and row["dr"] is not None else None

    evidence = Evidence("XXI", f"action-noise DR methods without an action cost {SHIFT_NEEDS}",
                        _scope(con, study, budget), study, budget)
    groups = _group(_one_method_per_key(_shift_rows(con, study, budget), dr_key, evidence, "the same train-time DR"),
                    dr_key, _shift_values)
    for slot in evidence.scope:
        if not groups.get(slot):
            evidence.note(slot, f"no DR-only episodes for {evidence.where(slot)}", touch=False)
        else:
            evidence.touched.add((slot.study, slot.budget))
            evidence.complete.append(slot)
    evidence.raise_if_empty("run dags/dr-tuning.yaml")
    columns, cells = evidence.grid_columns(evidence.complete)
    body = []
    for slot in evidence.complete:
        for dr in sorted(groups[slot], key=_dr_label):
            per_seed = groups[slot][dr]
            values = list(zip(*per_seed.values()))
            body.append([slot.task, *cells(slot), _dr_label(dr), _seed_list(per_seed), *map(_pct_pm, values)])
    return TableResult(
        "Table XXI. Action-channel domain-randomization checks: source, shift avg., worst shift; % mean ± sd over "
        "seeds" + evidence.title_suffix(evidence.complete),
        ["Task", *columns, "Method", "Seeds", "Source", "Shift avg.", "Worst shift"], body,
        evidence.notes())


def study_budgets(con: duckdb.DuckDBPyConnection, study: str | None = None) -> list[int]:
    """The training budgets the study (every study with None) has replay episodes at, ascending."""
    return sorted({slot.budget for slot in _scope(con, study, None)})


class UnknownBudget(ValueError):
    """A budget the study has no replay episodes at; the message (one line) lists those it has."""


def check_budget(con: duckdb.DuckDBPyConnection, study: str | None, budget: int) -> int:
    """`budget`, if the study has replay episodes at it; else UnknownBudget naming the budgets it has."""
    budgets = study_budgets(con, study)
    if budget not in budgets:
        held = (f"it has {_join_and([f'{b:,}' for b in budgets])} steps" if budgets
                else "it has no replay episodes at all")
        raise UnknownBudget(f"budget {budget:,} steps: study{f' {study!r}' if study else ''} has no replay episodes "
                            f"there; {held} (pass one of them to --budget)")
    return budget


def largest_budget(con: duckdb.DuckDBPyConnection, study: str | None = None) -> int | None:
    """The budget a single-budget view of the study shows unless told otherwise: its largest (the completed run).
    Tables XVI and XVII, the figures and the report all default to it; None when there are no episodes."""
    budgets = study_budgets(con, study)
    return budgets[-1] if budgets else None


def _method_means(con, study: str | None, budget: int | None, table: str,
                  needs: str) -> tuple[Evidence, dict, int | None]:
    """Per (study, task) at `budget` (default: the largest): {method: (source, shift, worst) means over seeds},
    with at least three methods (a rank correlation over fewer says nothing)."""
    budget = budget if budget is not None else largest_budget(con, study)
    groups = _group(_shift_rows(con, study, budget), lambda r: r["method"], _shift_values)
    evidence = Evidence(table, needs, _scope(con, study, budget), study, budget)
    means = {}
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if len(found) < 3:
            have = f" (only {_join_and(sorted(found, key=method_rank))})" if found else ""
            evidence.note(slot, f"fewer than 3 methods with nominal and action_shift episodes for "
                                f"{evidence.where(slot)}{have}", touch=bool(found))
            continue
        evidence.complete.append(slot)
        ordered = sorted(found, key=method_rank)
        means[slot] = {m: tuple(np.mean(np.array(list(found[m].values())), axis=0)) for m in ordered}
    return evidence, means, budget


def _which_budget(con, study: str | None, budget: int) -> str:
    """'the largest budget, 262,144 steps', or 'budget 131,072 steps' when another was asked for."""
    largest = "the largest budget, " if budget == largest_budget(con, study) else "budget "
    return f"{largest}{budget:,} steps"


def table_xvi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XVI: Spearman rank agreement across methods among source, shift average and worst shift at one
    budget (the largest unless given), and each metric's top method."""
    evidence, means, budget = _method_means(con, study, budget, "XVI", f"at least 3 methods {SHIFT_NEEDS}")
    evidence.raise_if_empty("run dags/budget-262k.yaml")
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
        f"success at {_which_budget(con, study, budget)}",
        ["Task", *columns, "Source-shift ρ", "Source-worst ρ", "Shift-worst ρ", "Source top", "Shift top",
         "Worst top"], body, notes)


def table_xvii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XVII: pick the method with the best source success; its shift average and worst shift against the
    oracle's, and the regret, at one budget (the largest unless given)."""
    evidence, means, budget = _method_means(con, study, budget, "XVII", f"at least 3 methods {SHIFT_NEEDS}")
    evidence.raise_if_empty("run dags/budget-262k.yaml")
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
                         short_label(methods[result.oracle]), f"{100 * metric[result.pick, 0]:.1f}",
                         f"{100 * result.picked_value:.1f}", f"{100 * result.regret + 0.0:.1f}"])
    notes = evidence.notes() + (["(tie): several methods share the top source success; the pick is the tied one "
                                 "with the lowest target (no credit for a lucky order)"] if tied else [])
    return TableResult(
        f"Table XVII. Source-selector alignment at {_which_budget(con, study, budget)}: the source pick, the "
        "oracle, and the regret (oracle − selected, pp)",
        ["Task", *columns, "Metric", "Source pick", "Oracle", "Source %", "Selected %", "Regret pp"], body, notes)


# -- strict replay: Tables III, IX, XI ---------------------------------------------------------------------------
FAMILY_SQL = """
SELECT study, budget, task, method, family, seed, success
FROM {family_success}
WHERE list_contains($families, family) AND list_contains($methods, method) AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, family, seed"""


def _family_groups(con, study: str | None, budget: int | None, methods: Iterable[str],
                   families: Iterable[str]) -> dict:
    """{GridTask: {(method, family): {seed: success}}}, success = the mean over the family's variants."""
    rows = _fetch(con, FAMILY_SQL, {"study": study, "budget": budget, "methods": list(methods),
                                    "families": list(families)})
    return _group(rows, lambda r: r["method"], lambda r: r["success"], extra=lambda r: r["family"])


def _method_of(key: tuple[str, str]) -> str:
    return key[0]


def table_iii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table III: per task, the strict families each cost form wins (highest mean event success over seeds)."""
    methods = list(TABLE_III_COST_FORMS)
    groups = _family_groups(con, study, budget, methods, STRICT_FAMILIES)
    evidence = Evidence("III", f"pg, energy and l1 on all six strict replay families ({', '.join(STRICT_FAMILIES)})",
                        _scope(con, study, budget), study, budget)
    required = [(m, f) for m in methods for f in STRICT_FAMILIES]
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        if not evidence.check(slot, found, required, by_family=True):
            continue
        values = np.array([[_mean(found[(m, f)].values()) for f in STRICT_FAMILIES] for m in methods])
        counts = win_counts(values, TIE_TOLERANCE, target_names=list(STRICT_FAMILIES))
        n = len(STRICT_FAMILIES)
        top = counts.wins.max()
        leaders = [COST_FORM_LABELS[m] for m, w in zip(methods, counts.wins) if w == top]
        if top == 0:
            takeaway = "no form wins a family"
        elif len(leaders) == 1:
            takeaway = f"{leaders[0]} strongest over strict replay"
        else:
            takeaway = f"{_join_and(leaders)} tie, no form dominates"
        body_rows.append((slot, [slot.task, *[f"{w}/{n}" for w in counts.wins], f"{counts.ties}/{n}", takeaway]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table III. Strict-target summary: families won (highest mean event success over seeds) across six strict "
        "replay families; the all-zero stable-final-state evaluator excluded",
        ["Task", "PG norm wins", "Energy wins", "L1 wins", "Ties", "Main strict-replay takeaway"], body_rows)


def table_ix(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table IX: per task and strict family, the mean event success over seeds of pg, l1 and energy."""
    methods = list(COST_FORMS_COMPARED)
    groups = _family_groups(con, study, budget, methods, STRICT_FAMILIES)
    evidence = Evidence("IX", "pg, l1 and energy on the strict replay families", _scope(con, study, budget), study,
                        budget)
    body_rows = []
    for slot in evidence.scope:
        found = groups.get(slot, {})
        families = [f for f in STRICT_FAMILIES if any(found.get((m, f)) for m in methods)]
        if not families:
            evidence.note(slot, f"no pg, l1 or energy strict-replay episodes for {evidence.where(slot)}", touch=False)
            continue
        for family in families:
            subject = f"{evidence.where(slot)} / {family}"
            if evidence.check(slot, found, [(m, family) for m in methods], _method_of, subject):
                body_rows.append((slot, [slot.task, FAMILY_LABELS[family],
                                         *[f"{100 * _mean(found[(m, family)].values()):.1f}" for m in methods]]))
        absent = [f for f in STRICT_FAMILIES if f not in families]
        if absent:
            evidence.note(slot, f"no {_join_and(absent, 'or')} episodes of pg, l1 or energy for "
                                f"{evidence.where(slot)}")
    evidence.complete = [slot for slot, _ in body_rows]
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table IX. Per-family strict-target event success %, mean over seeds (the all-zero stable-final-state "
        "evaluator excluded)",
        ["Task", "Target", "PG norm", "Action L1", "Energy"], body_rows)


def table_xi(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XI: PG vs the best of vanilla / smooth / dr on the true-dynamics families (paired-seed bootstrap)."""
    methods = ["pg", *ORIGINAL_NON_PG]
    groups = _family_groups(con, study, budget, methods, TRUE_DYNAMICS_FAMILIES)
    evidence = Evidence("XI", f"{_join_and(methods)} on {_join_and(list(TRUE_DYNAMICS_FAMILIES))}",
                        _scope(con, study, budget), study, budget)
    body_rows = []
    for family in TRUE_DYNAMICS_FAMILIES:
        for slot in evidence.scope:
            found = groups.get(slot, {})
            subject = f"{evidence.where(slot)} / {family}"
            if not evidence.check(slot, found, [(m, family) for m in methods], _method_of, subject):
                continue
            means = {m: _mean(found[(m, family)].values()) for m in methods}
            best = max(ORIGINAL_NON_PG, key=lambda m: means[m])
            pg, base = found[("pg", family)], found[(best, family)]
            pairs = sorted(set(pg) & set(base))
            if not pairs:
                evidence.complete.remove(slot)
                evidence.note(slot, f"no seed of pg pairs with {best} for {subject}")
                continue
            delta = _bootstrap([pg[s] for s in pairs], [base[s] for s in pairs])
            body_rows.append((slot, [FAMILY_SHORT_LABELS[family], slot.task, SHORT_METHOD_LABELS[best],
                                     f"{100 * means['pg']:.1f}", f"{100 * means[best]:.1f}", _delta_text(delta)]))
    evidence.complete = [slot for slot, _ in body_rows]
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table XI. True-dynamics best-baseline table: PG vs the best of vanilla, smooth, dr; event success %, "
        "Δ pp by paired-seed bootstrap [95% CI]; simulation stress tests, not real-transfer evidence",
        ["Target", "Task", "Best non-PG", "PG %", "Base %", "Δ pp [95% CI]"], body_rows, leading=2)


# -- nominal replay effort and the stable-final-state audit: Tables XII-XV --------------------------------------
EFFORT_SQL = """
SELECT study, budget, task, method, seed, episodes, source, stable_successes,
       action_l1, action_energy, action_delta, torque_abs, torque_power
FROM {seed_effort}
WHERE list_contains($methods, method) AND ($study IS NULL OR study = $study)
      AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, seed"""


def _effort_table(number: str, task: str) -> Callable[..., TableResult]:
    def table(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
        methods = list(COST_FORMS_COMPARED)
        rows = _fetch(con, EFFORT_SQL, {"study": study, "budget": budget, "methods": methods})
        groups = _group([r for r in rows if r["task"] == task], lambda r: r["method"], lambda r: r)
        scope = [slot for slot in _scope(con, study, budget) if slot.task == task]
        evidence = Evidence(number, f"pg, l1 and energy nominal episodes of {task}", scope, study, budget)
        if not scope:
            raise MissingEvidence(f"Table {number} needs pg, l1 and energy nominal episodes of {task}; the store has "
                                  f"no {task} episodes{of_study(study)}{at_budget(budget)}")
        body_rows, unmeasured = [], set()
        for slot in scope:
            found = groups.get(slot, {})
            present = [m for m in methods if found.get(m)]
            if not present:
                evidence.check(slot, found, methods, str)
                continue
            evidence.complete.append(slot)
            if len(present) < len(methods):
                evidence.note(slot, f"no {_join_and([m for m in methods if m not in present], 'or')} nominal "
                                    f"episodes for {evidence.where(slot)}")
            for method in present:
                per_seed = found[method]
                row = [slot.task, PAPER_METHOD_LABELS[method], _seed_list(per_seed),
                       _pct_pm(r["source"] for r in per_seed.values())]
                for column, label in EFFORT_COLUMNS:
                    values = [r[column] for r in per_seed.values()]
                    if any(v is None for v in values):
                        unmeasured.add(label)
                        row.append(None)
                    else:
                        row.append(_pm(*mean_and_sd(values), digits=2))
                body_rows.append((slot, row))
        evidence.raise_if_empty("run dags/paper-131k.yaml")
        extra_notes = [f"— : {_join_and(sorted(unmeasured))} not measured for {task}"] if unmeasured else []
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


def table_xv(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XV: the stable-final-state audit of pg, l1 and energy (goal held over the final five steps, nominal
    replay), beside the best strict event-success row (method / family / seed) of the same checkpoints."""
    methods = list(COST_FORMS_COMPARED)
    effort = _group(_fetch(con, EFFORT_SQL, {"study": study, "budget": budget, "methods": methods}),
                    lambda r: r["method"], lambda r: (r["episodes"], r["stable_successes"]))
    strict = _family_groups(con, study, budget, methods, STRICT_FAMILIES)
    evidence = Evidence("XV", "pg, l1 and energy nominal episodes", _scope(con, study, budget), study, budget)
    body_rows = []
    for slot in evidence.scope:
        found = effort.get(slot, {})
        present = [m for m in methods if found.get(m)]
        if not present:
            evidence.check(slot, found, methods, str)
            continue
        evidence.complete.append(slot)
        checkpoints = [(m, seed) for m in present for seed in sorted(found[m])]
        episodes = sum(found[m][seed][0] for m, seed in checkpoints)
        successes = sum(found[m][seed][1] for m, seed in checkpoints)
        candidates = [(value, m, f, seed) for m in methods for f in STRICT_FAMILIES
                      for seed, value in sorted(strict.get(slot, {}).get((m, f), {}).items())]
        best = "—"
        if candidates:
            top = max(c[0] for c in candidates)
            _, m, f, seed = next(c for c in candidates if c[0] >= top - TIE_TOLERANCE)
            best = f"{SHORT_METHOD_LABELS[m]} / {FAMILY_SHORT_LABELS[f]}, seed {seed} ({100 * top:.1f}%)"
        body_rows.append((slot, [slot.task, len(checkpoints), episodes, successes,
                                 f"{100 * successes / episodes:.1f}", best]))
    evidence.raise_if_empty("run dags/paper-131k.yaml")
    return evidence.result(
        "Table XV. Stable-final-state audit of pg, l1 and energy: success that requires holding the goal over the "
        "final five steps (nominal replay), beside the best strict event-success row",
        ["Task", "Stable rows", "Stable episodes", "Stable successes", "Stable %", "Best strict event row"], body_rows,
        extra_notes=["stable rows: checkpoints (method × seed); best strict event row: the highest per-seed event "
                     "success over the six strict families"])


TABLES: dict[str, Callable[..., TableResult]] = {
    "I": table_i, "II": table_ii, "III": table_iii, "VI": table_vi, "VII": table_vii, "VIII": table_viii,
    "IX": table_ix, "X": table_x, "XI": table_xi, "XII": table_xii, "XIII": table_xiii, "XIV": table_xiv,
    "XV": table_xv, "XVI": table_xvi, "XVII": table_xvii, "XXI": table_xxi,
}
"""Every table by its paper number, in paper order; each takes (connection, study=None, budget=None): budget None
shows every budget the study has (Study / Budget columns when there are several), except Tables XVI and XVII,
which are at one budget, the largest unless given."""

TABLE_SOURCES = {
    "I": "seed_summary", "II": "seed_summary", "III": "family_success", "VI": "episodes", "VII": "seed_summary",
    "VIII": "seed_summary", "IX": "family_success", "X": "seed_summary", "XI": "family_success",
    "XII": "seed_effort", "XIII": "seed_effort", "XIV": "seed_effort", "XV": "seed_effort, family_success",
    "XVI": "seed_summary", "XVII": "seed_summary", "XXI": "seed_summary",
}
"""The view(s) each table reads (README "Tables")."""


def store_studies(con: duckdb.DuckDBPyConnection) -> list[str]:
    """The studies the store has episodes of."""
    return [row["study"] for row in _fetch(con, "SELECT DISTINCT study FROM {variant_success} ORDER BY study", {})]
