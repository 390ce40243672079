"""pgsim from Python, for notebooks: validate, plan, run and resume a study as the CLI does, and read a store as
data. Every function is the CLI command's own use case (orchestrator/service.py), with its progress bar and its
one-line errors (raised, PgsimError and its kinds, instead of printed).

    import pgsim
    study = pgsim.validate("dags/toy.yaml")       # Study: .spec (the validated StudySpec), .cells, .name
    pgsim.plan(["dags/toy.yaml"], store="runs/toy").as_dict()   # `pgsim plan` as data: cells, shared, core-hours
    pgsim.run("dags/toy.yaml", store="runs/toy")  # RunSummary: .done, .skipped, .failed, .ok; a progress bar
    pgsim.resume("runs/toy")                      # the failed and missing cells of the spec the store recorded
    store = pgsim.open_store("runs/toy")          # a folder or s3://bucket/prefix; study="NAME" when it holds several
    store.studies                                 # every study the store records; store.study: the one shown
    store.sql("SELECT method, avg(stable_success::INT) AS held FROM episodes GROUP BY ALL")   # a pyarrow.Table
    store.relation("SELECT * FROM seed_summary").filter("method = 'pg'").aggregate("avg(shift_avg)")  # DuckDB
    store.table("VII")                            # TableResult: .title, .columns, .rows, .notes; .to_arrow()
    store.verdict("pg", metric="stable_success")  # Verdict: .credited, .tasks[i].comparisons, .stability, .to_dict()
    store.claims()                                # ClaimsReport of claims/paper.yaml (or a file): .results, .to_dict()

The guarantees are `pgsim query`'s: SQL runs over the store's views on a DuckDB connection whose file access is
locked to the store, and only SELECT / EXPLAIN statements run (store.duck.check_read_only; anything else raises
QueryRefused). A relation is built over the query's result on a private connection with no file access at all,
so nothing done to it (write_parquet, COPY, ...) can touch the store. Errors are one line, as the CLI's:
StoreError (the store, the study), QueryRefused, VerdictError, MissingEvidence (a table without its inputs),
LookupError (a table the registry lacks).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

from pgsim.analysis.render import TableResult
from pgsim.orchestrator.driver import RunSummary
from pgsim.orchestrator.ledger import Ledger
from pgsim.orchestrator.progress import maybe_progress
from pgsim.orchestrator.service import (
    Pruned,
    Study,
    StudyPlan,
    checked_store,
    ledger_rows,
    load_study,
    open_ledger,
    plan_studies,
    prune_store,
    recorded_spec,
    recorded_study,
    resolve_study,
    run_study,
)
from pgsim.store.files import Store

__all__ = ["PgsimStore", "open_store", "plan", "prune", "resume", "run", "validate"]


def validate(spec: str | Path, *, resources: Sequence[str] = ()) -> Study:
    """`pgsim validate SPEC`: the spec validated (SpecError with one line per problem), with `--resource` style
    overrides (`"train.num_cpus=2"`)."""
    return load_study(spec, resources)


def plan(specs: str | Path | Sequence[str | Path], *, store: str | None = None) -> StudyPlan:
    """`pgsim plan SPEC... [--store S]` as data: .estimate (cells, shared, env steps, core-hours per study and
    together), .store (what the store holds), .conflicts (studies `run` would refuse); .as_dict() is its JSON."""
    paths = [specs] if isinstance(specs, (str, Path)) else list(specs)
    return plan_studies(paths, str(store) if store is not None else None)


def run(spec: str | Path | Study, *, store: str, ledger: str | None = None, address: str | None = None,
        num_cpus: int = 2, executor: str = "ray", resources: Sequence[str] = (), progress: bool = True) -> RunSummary:
    """`pgsim run SPEC --store S`: every cell the store does not have yet, on a private local Ray cluster (or the
    one at `address`), with the CLI's progress bar. Returns the RunSummary (check `.ok`; `.failed` lists failed
    cells with their errors); refusals (a store or ledger that cannot be used, a cluster that cannot hold a cell)
    raise before any cell runs."""
    study = spec if isinstance(spec, Study) else load_study(spec, resources)
    the_store = checked_store(str(store))
    return _run(study, the_store, open_ledger(the_store, ledger), executor, address, num_cpus, progress)


def resume(store: str, *, study: str | None = None, ledger: str | None = None, address: str | None = None,
           num_cpus: int = 2, executor: str = "ray", resources: Sequence[str] = (),
           progress: bool = True) -> RunSummary:
    """`pgsim resume --store S`: rerun the failed and missing cells of the spec the store recorded for `study`
    (default: its only one)."""
    the_store = checked_store(str(store), must_exist=True, writable=True)
    the_ledger = open_ledger(the_store, ledger, must_exist=True)
    recorded = recorded_spec(the_store, the_ledger, recorded_study(the_store, study), resources)
    return _run(recorded, the_store, the_ledger, executor, address, num_cpus, progress)


def prune(store: str, *, ledger: str | None = None, dry_run: bool = False, checkpoints: bool = False,
          studies: tuple[str, ...] = ()) -> Pruned:
    """`pgsim prune --store S [--checkpoints] [--study NAME ...]`: remove the resume states of the store's committed
    train cells (only the named studies' with `studies`), and with `checkpoints` the checkpoints no committed
    replay loaded (service.Pruned says how many and their bytes), keeping what the store's recorded studies that
    are not whole still continue from or load (Pruned.kept_states, kept_checkpoints); refused while a run holds
    live leases on the store."""
    return prune_store(str(store), ledger, dry_run=dry_run, checkpoints=checkpoints, studies=tuple(studies))


def _run(study: Study, store: Store, ledger: Ledger, executor: str, address: str | None, num_cpus: int,
         progress: bool) -> RunSummary:
    with maybe_progress(study.name, len(study.cells), progress) as on_progress:
        return run_study(study, store, ledger, executor=executor, address=address, num_cpus=num_cpus,
                         on_progress=on_progress)


def open_store(uri: str, study: str | None = None, *, ledger: str | None = None) -> PgsimStore:
    """The store at a folder or s3://bucket/prefix (AWS credentials from the environment, as the CLI reads them),
    showing `study` (default: its only one). `ledger`: a SQLAlchemy URL whose rows fill the `cells` view (default:
    the store's own SQLite ledger, when a local store has one)."""
    store = checked_store(str(uri), must_exist=True)
    return PgsimStore(store, resolve_study(store, study, flag="study="), ledger_rows(store, ledger))


@dataclass(frozen=True)
class Table:
    """A paper table as data: TableResult's title, columns, rows and notes, and the rows as Arrow."""

    title: str
    columns: list[str]
    rows: list[list[Any]]
    notes: list[str]

    def to_arrow(self) -> pa.Table:
        """One column per table column (a repeated header gets a suffix): numbers where every cell is one, else the
        cells as the table prints them ("12.0 ± 3.1", "+4.0 [+1.0, +7.0]"); an empty cell is null."""
        columns = {}
        for index, name in enumerate(_unique(self.columns)):
            values = [row[index] for row in self.rows]
            kind = _column_type(values)
            columns[name] = pa.array(values if kind != pa.string() else
                                     [None if v is None else str(v) for v in values], type=kind)
        return pa.table(columns) if columns else pa.table({})

    def render(self, output_format: str = "md") -> str:
        return TableResult(self.title, self.columns, self.rows, self.notes).render(output_format)


def _unique(columns: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    names = []
    for column in columns:
        seen[column] = seen.get(column, 0) + 1
        names.append(column if seen[column] == 1 else f"{column} ({seen[column]})")
    return names


def _column_type(values: list[Any]) -> pa.DataType:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.int64()
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


class PgsimStore:
    """One study of a store, read-only: SQL, the paper's tables and the checklist verdict, as data."""

    def __init__(self, store: Store, study: str | None, ledger_rows: list[dict[str, Any]]):
        from pgsim.analysis.audit_data import attach_audit_settings
        from pgsim.store.duck import connect

        self.store, self.study = store, study
        self.studies: tuple[str, ...] = tuple(store.studies())
        self._con = connect(store, ledger_rows, study=study)
        attach_audit_settings(self._con, store, study)  # the audit tables read the study's encoder and pool here
        self._results = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                                           "autoload_known_extensions": False})
        self._results.execute("SET enable_external_access = false")
        self._results.execute("SET lock_configuration = true")
        self._names = itertools.count()

    def __repr__(self) -> str:
        return f"<pgsim store {self.store.paths.root} study={self.study!r}>"

    def sql(self, query: str) -> pa.Table:
        """The rows of one read-only statement over the study's views (`pgsim query`'s gate)."""
        from pgsim.store.duck import run_query

        return run_query(self._con, query)

    def relation(self, query: str) -> duckdb.DuckDBPyRelation:
        """`sql(query)` as a DuckDB relation to filter, aggregate or join further (on a connection without file
        access: the store's views are not in it, only this result)."""
        name = f"result_{next(self._names)}"
        self._results.register(name, self.sql(query))
        return self._results.sql(f"SELECT * FROM {name}")

    def table(self, number: str, budget: int | None = None) -> Table:
        """Paper table `number` (e.g. "VII") of the study, at `budget` (default: as `pgsim tables` shows it)."""
        from pgsim.analysis.tables import TABLES, check_budget

        key = str(number).strip().upper()
        if key not in TABLES:
            raise LookupError(f"no table {number!r}; known tables: {', '.join(TABLES)}")
        if budget is not None:
            check_budget(self._con, self.study, budget)
        result = TABLES[key](self._con, self.study, budget)
        return Table(result.title, list(result.columns), [list(row) for row in result.rows], list(result.notes))

    @property
    def tables(self) -> tuple[str, ...]:
        """The paper's table numbers, in paper order (whether the study has their inputs or not)."""
        from pgsim.analysis.tables import TABLES

        return tuple(TABLES)

    def verdict(self, method: str, *, metric: str = "success_once", baselines: list[str] | None = None,
                budget: int | None = None, seed: int = 0) -> Any:
        """`pgsim verdict --method METHOD` of the study as data (analysis.verdict.Verdict)."""
        from pgsim.analysis.verdict import judge

        return judge(self._con, method, baselines, study=self.study, budget=budget, seed=seed, metric=metric)

    def claims(self, path: str | None = None, *, seed: int = 0) -> Any:
        """`pgsim claims [FILE]` of the study as data (analysis.claims.ClaimsReport): the seed paper's claims when
        no file is given. A bad file raises SpecError with one line per problem, before any query."""
        from pgsim.analysis.claims import evaluate_claims
        from pgsim.analysis.settings import run_settings
        from pgsim.schema.claims import load_claims, packaged_claims

        parsed = load_claims(path or packaged_claims())
        return evaluate_claims(self._con, parsed, [self.study] if self.study else None, seed=seed,
                               runs=run_settings(self.store))

    def close(self) -> None:
        self._con.close()
        self._results.close()

    def __enter__(self) -> PgsimStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
