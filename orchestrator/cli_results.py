"""`pgsim query / tables / report / figures / verdict`: what a store shows, read-only."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer
from rich.table import Table

from pgsim.errors import PgsimError, StoreError
from pgsim.orchestrator.cli_common import (
    LEDGER_HELP,
    STORE_HELP,
    STUDY_HELP,
    app,
    console,
    errors,
    existing_ledger_rows,
    fail,
    open_store,
    select_study,
    store_views,
)
from pgsim.schema.tables import TABLES
from pgsim.schema.views import AGGREGATE_VIEWS

if TYPE_CHECKING:  # for annotations only: DuckDB loads when a command first reads the store
    import duckdb
    import pyarrow as pa

    from pgsim.store.files import Store


# The views named from the schema, so a new worker table is listed here when it is stored.
QUERY_HELP = (f"One read-only SQL statement over the views {', '.join(TABLES)}, cells, study_cells and the "
              f"per-seed {', '.join(AGGREGATE_VIEWS)}.")


@app.command()
def query(sql: str = typer.Argument(..., help=QUERY_HELP),
          store: str = typer.Option(..., "--store", help=STORE_HELP),
          ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
          study: str | None = typer.Option(None, "--study", help=STUDY_HELP),
          output_format: str = typer.Option("table", "--format", help="table, csv, json or md (a pipe table to "
                                            "paste into notes or docs).")) -> None:
    """Run read-only SQL over one study of the store (DuckDB); study_cells lists every study's cells."""
    from pgsim.store.duck import run_query

    if output_format not in {"table", "csv", "json", "md"}:
        fail(f"--format {output_format!r}: expected table, csv, json or md")
    the_store = open_store(store, must_exist=True)
    selected = select_study(the_store, study)
    con = store_views(the_store, existing_ledger_rows(the_store, ledger), study=selected)
    try:
        result = run_query(con, sql)
    except PgsimError:  # QueryRefused: the Commands group prints it
        raise
    except Exception as exc:  # DuckDB's own errors: bad column, syntax, ...
        fail(f"query failed: {str(exc).splitlines()[0]}")
    print_arrow(result, output_format)


def print_arrow(result: pa.Table, output_format: str) -> None:
    rows = result.to_pylist()
    if output_format == "json":
        sys.stdout.write(json.dumps(rows, default=str) + "\n")
    elif output_format == "csv":
        import csv

        writer = csv.writer(sys.stdout, lineterminator="\n")  # not csv's \r\n: tail, grep and [[ ]] read lines
        writer.writerow(result.column_names)
        for row in rows:
            writer.writerow([row[name] for name in result.column_names])
    elif output_format == "md":
        from pgsim.analysis.render import pipe_table

        lines = pipe_table(result.column_names, ([row[name] for name in result.column_names] for row in rows),
                           lambda value: "" if value is None else str(value))  # unrounded, unlike the tables
        sys.stdout.write("\n".join(lines) + "\n")
    else:
        table = Table()
        for name in result.column_names:
            table.add_column(name)
        for row in rows:
            table.add_row(*("" if row[name] is None else str(row[name]) for name in result.column_names))
        console.print(table)


def analysis_views(store: Store, study: str | None, aggregate_views: bool = True) -> duckdb.DuckDBPyConnection:
    """store_views for the tables, figures and verdict: with the study's audit settings (the encoder, candidate
    pool and alpha of its stored spec) beside the views, where the audit's tables and figures read them."""
    from pgsim.analysis.audit_data import attach_audit_settings

    con = store_views(store, study=study, aggregate_views=aggregate_views)
    try:
        attach_audit_settings(con, store, study)
    except (StoreError, OSError) as exc:
        fail(f"store {store.paths.root}: cannot read its study specs ({str(exc).splitlines()[0]})")
    return con


def build_each(registry: Mapping[str, Callable[..., Any]], wanted: list[str], con: duckdb.DuckDBPyConnection,
               study: str | None, budget: int | None = None) -> tuple[list[tuple[str, Any]], list[str]]:
    """Each wanted table or figure that the store has the inputs for, and the missing-evidence messages of the rest."""
    from pgsim.analysis.tables import MissingEvidence

    built, missing = [], []
    for name in wanted:
        try:
            built.append((name, registry[name](con, study, budget)))
        except MissingEvidence as exc:
            missing.append(str(exc))
    return built, missing


def checked_budget(con: duckdb.DuckDBPyConnection, study: str | None, budget: int | None) -> int | None:
    """`--budget` as given, when the study has it; one line and exit 2 when it does not."""
    from pgsim.analysis.tables import check_budget

    if budget is None:
        return None
    return check_budget(con, study, budget)  # UnknownBudget: one line, exit 2 (the Commands group)


BUDGET_HELP = "Training budget (env steps) to show; default: every budget for tables, the study's largest otherwise."
METRIC_HELP = ("Success metric the gate judges on: success_once (event success, the goal entered at any step; the "
               "paper's tables) or stable_success (the goal held over the final 5 steps).")


def report_missing(missing: list[str], produced: int) -> None:
    """Missing evidence on stderr; exit 1 when nothing at all could be produced."""
    for message in missing:
        errors.print(f"missing evidence: {message}", highlight=False, markup=False)
    if not produced:
        raise typer.Exit(1)


@app.command()
def tables(store: str = typer.Option(..., "--store", help=STORE_HELP),
           ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
           study: str | None = typer.Option(None, "--study", help=STUDY_HELP),
           only: str | None = typer.Option(None, "--only", help="Comma-separated table numbers, e.g. VII,X."),
           output_format: str = typer.Option("md", "--format", help="md, csv or tex (a booktabs tabular)."),
           budget: int | None = typer.Option(None, "--budget", help=BUDGET_HELP),
           out: Path | None = typer.Option(None, "--out", help="Write one file per table here (table-VII.md, "
                                              "...) and print the paths, instead of printing the tables.")) -> None:
    """Print the paper's tables that the store has the rows for; a table whose inputs are missing says so."""
    from pgsim.analysis.tables import TABLES

    if output_format not in ("md", "csv", "tex"):
        fail(f"--format {output_format!r}: expected md, csv or tex")
    wanted = [name.strip().upper() for name in only.split(",") if name.strip()] if only else list(TABLES)
    unknown = [name for name in wanted if name not in TABLES]
    if unknown or not wanted:
        fail(f"--only {only!r}: no table {', '.join(unknown) or '(none named)'}; known tables: {', '.join(TABLES)}")
    if out is not None and out.exists() and not out.is_dir():
        fail(f"--out {str(out)!r} is a file; give a folder for the table files")
    the_store = open_store(store, must_exist=True)
    selected = select_study(the_store, study)
    # the tables materialize the aggregates once themselves
    con = analysis_views(the_store, selected, aggregate_views=False)
    built, missing = build_each(TABLES, wanted, con, selected, checked_budget(con, selected, budget))
    for name, table in built:
        text = table.render(output_format)
        if out is None:
            sys.stdout.write(text + "\n\n")
        else:
            out.mkdir(parents=True, exist_ok=True)
            path = out / f"table-{name}.{output_format}"
            path.write_text(text + "\n")
            sys.stdout.write(f"{path}\n")
        if output_format == "csv":  # csv holds the rows only; its notes go beside it
            for note in table.notes:
                errors.print(f"note: Table {name}: {note}", highlight=False, markup=False)
    sys.stdout.flush()
    report_missing(missing, len(built))


@app.command()
def report(store: str = typer.Option(..., "--store", help=STORE_HELP),
           out: Path = typer.Option(Path("report.html"), "--out", help="HTML file to write."),
           study: str | None = typer.Option(None, "--study", help=STUDY_HELP),
           budget: int | None = typer.Option(None, "--budget", help=BUDGET_HELP),
           ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
           method: str | None = typer.Option(
               None, "--method", help="The one method the checklist verdict judges (default: pg and every method "
               "outside the cheap-control baselines; on a store of those only, each but vanilla)."),
           metric: str = typer.Option("success_once", "--metric", help=METRIC_HELP),
           claims_file: Path | None = typer.Option(
               None, "--claims", help="The claims file of the bundle's claims section (default: the seed paper's, "
               "claims/paper.yaml).")) -> None:
    """Write the evidence bundle (paper Table IV) as one self-contained HTML file: tables, figures, missing evidence."""
    from pgsim.analysis.report import write_report

    if out.exists() and out.is_dir():
        fail(f"--out {str(out)!r} is a directory; give the HTML file to write, e.g. --out {out / 'report.html'}")
    the_store = open_store(store, must_exist=True)
    selected = select_study(the_store, study)
    try:
        path, bundle = write_report(the_store, out, selected, existing_ledger_rows(the_store, ledger), budget=budget,
                                    method=method, metric=metric, claims=claims_file)
    except (StoreError, OSError) as exc:  # the store went away mid-read (S3 errors carry no secrets)
        fail(f"store {the_store.paths.root}: {str(exc).splitlines()[0]}")
    for item, message in bundle.missing:
        errors.print(f"missing evidence: {item}: {message}", highlight=False, markup=False)
    for item, message in bundle.errors:
        errors.print(f"[red]error:[/red] {item} failed: {message}", highlight=False)
    console.print(f"verdict on {bundle.metric}: {', '.join(bundle.judged) or 'no method'} ({bundle.judged_because})",
                  highlight=False, markup=False)
    console.print(f"{len(bundle.tables)} tables, {len(bundle.figures)} figures, {len(bundle.missing)} missing, "
                  f"{len(bundle.errors)} errors", highlight=False)
    console.print(str(path), highlight=False, markup=False)


@app.command()
def figures(store: str = typer.Option(..., "--store", help=STORE_HELP),
            out: Path = typer.Option(..., "--out", help="Folder for the PNG and SVG files (created if missing)."),
            study: str | None = typer.Option(None, "--study", help=STUDY_HELP),
            only: str | None = typer.Option(None, "--only", help="Comma-separated figures, e.g. 3,4,learning."),
            budget: int | None = typer.Option(None, "--budget", help=BUDGET_HELP)) -> None:
    """Write the paper's figures that the store has the rows for, as PNG and SVG; a figure whose inputs are
    missing says so."""
    from pgsim.analysis.figures import FIGURES

    wanted = [name.strip() for name in only.split(",")] if only else list(FIGURES)
    unknown = [name for name in wanted if name not in FIGURES]
    if unknown:
        fail(f"--only {only!r}: no figure {', '.join(unknown)}; available: {', '.join(FIGURES)}")
    if out.exists() and not out.is_dir():
        fail(f"--out {str(out)!r} is a file; give a folder for the figures")
    the_store = open_store(store, must_exist=True)
    selected = select_study(the_store, study)
    con = analysis_views(the_store, selected)
    built, missing = build_each(FIGURES, wanted, con, selected, checked_budget(con, selected, budget))
    for _, result in built:
        for path in result.save(out):
            console.print(str(path), highlight=False, markup=False)
    report_missing(missing, len(built))


@app.command()
def verdict(store: str = typer.Option(..., "--store", help=STORE_HELP),
            method: str = typer.Option(..., "--method", help="The method to judge, as the store names it (e.g. pg)."),
            baselines: str | None = typer.Option(
                None, "--baselines", help="Comma-separated cheap-control baselines (default: vanilla, smooth, dr, "
                "pg, l1, energy, minus the method)."),
            study: list[str] | None = typer.Option(
                None, "--study", help=STUDY_HELP + " Repeat it (--study A --study B) to put the studies' verdicts "
                "side by side, one row per task and study, marking where the credit flips."),
            budget: int | None = typer.Option(
                None, "--budget", help="Training budget to judge (default: per task, the method's largest with "
                "action_shift episodes)."),
            metric: str = typer.Option("success_once", "--metric", help=METRIC_HELP),
            seed: int = typer.Option(0, "--seed", help="Seed of the bootstrap resampling."),
            output_format: str = typer.Option("text", "--format", help="text or json")) -> None:
    """The falsification checklist as a gate: exit 0 if the method beats every cheap-control baseline on every
    task (paired-seed bootstrap CIs of shifted and worst-shift success above zero), 1 if not; each task says how
    stable its answer is under seed resampling."""
    from pgsim.analysis.verdict import METRICS, judge, render_text

    if output_format not in {"text", "json"}:
        fail(f"--format {output_format!r}: expected text or json")
    if metric not in METRICS:
        fail(f"--metric {metric!r}: expected {' or '.join(METRICS)}")
    the_store = open_store(store, must_exist=True)
    names = baselines.split(",") if baselines is not None else None
    requested = list(dict.fromkeys(study or []))
    if len(requested) > 1:
        compare_verdicts(the_store, method, names, requested, budget, metric, seed, output_format)
    selected = select_study(the_store, requested[0] if requested else None)
    con = analysis_views(the_store, selected)
    result = judge(con, method, names, study=selected, budget=budget, seed=seed, metric=metric)
    if output_format == "json":
        sys.stdout.write(json.dumps(result.to_dict()) + "\n")
    else:
        console.print(render_text(result), highlight=False, markup=False)
    raise typer.Exit(result.exit_code)


@app.command()
def claims(claims_file: Path = typer.Argument(None, help="A claims file (YAML); the seed paper's claims "
                                               "(claims/paper.yaml, packaged) if omitted."),
           store: str = typer.Option(..., "--store", help=STORE_HELP),
           study: list[str] | None = typer.Option(
               None, "--study", help="Judge only this study's cells (default: the whole store, whichever study ran "
               "them). Repeat it (--study A --study B) for answers per study, marked FLIPS where they differ."),
           seed: int = typer.Option(0, "--seed", help="Seed of the bootstrap resampling."),
           output_format: str = typer.Option("text", "--format", help="text, md or json")) -> None:
    """Check a paper's claims against the whole store: each claim is answered on the cells that meet its
    conditions, whichever study ran them, under each setting the store's runs differ in (the controller, a PPO
    preset): holds, fails, undecided (the paired-seed CI straddles the boundary, or fewer than 2 shared seeds),
    untestable (every compared method below the claim's floor: the task did not learn there) or missing (the
    evidence is not in the store), and across settings robust, flips or single setting, with the paper's figure
    beside pgsim's. Exit 0 if every claim holds, 1 if one fails, flips or is undecided, 3 if none does but some
    are untestable or missing."""
    from pgsim.analysis.claims import evaluate_claims, render_markdown, render_text
    from pgsim.analysis.settings import run_settings
    from pgsim.schema.claims import load_claims, packaged_claims

    if output_format not in {"text", "md", "json"}:
        fail(f"--format {output_format!r}: expected text, md or json")
    parsed = load_claims(claims_file or packaged_claims())  # a bad file: its one-line errors, exit 2, no query
    the_store = open_store(store, must_exist=True)
    requested = list(dict.fromkeys(study or []))
    scopes = [select_study(the_store, name) for name in requested]
    report = evaluate_claims(lambda name: analysis_views(the_store, name), parsed, scopes or None, seed=seed,
                             runs=run_settings(the_store))
    if output_format == "json":
        sys.stdout.write(json.dumps(report.to_dict()) + "\n")
    elif output_format == "md":
        sys.stdout.write(render_markdown(report) + "\n")
    else:
        console.print(render_text(report), highlight=False, markup=False)
    raise typer.Exit(report.exit_code)


def compare_verdicts(the_store: Store, method: str, names: list[str] | None, studies: list[str], budget: int | None,
                     metric: str, seed: int, output_format: str) -> None:
    """`--study A --study B`: each study judged on its own, side by side; exits (0 only if credited everywhere).
    A study without the method is a row saying so; a bad --baselines or --budget is an error as for one study."""
    from pgsim.analysis.verdict import Verdict, VerdictError, judge
    from pgsim.analysis.verdict.studies import compare_studies, render_comparison

    verdicts: dict[str, Verdict | str] = {}
    for name in studies:
        selected = select_study(the_store, name)  # a study the store lacks: one line listing those it has
        try:
            verdicts[name] = judge(analysis_views(the_store, selected), method, names, study=selected, budget=budget,
                                   seed=seed, metric=metric)
        except VerdictError as exc:
            if "no episodes" not in str(exc):  # of the method, or at --budget: a row saying so
                fail(f"study {name!r}: {exc}")
            verdicts[name] = str(exc)
    if all(isinstance(v, str) for v in verdicts.values()):
        fail(f"no study judged {method!r}: " + "; ".join(f"{name}: {why}" for name, why in verdicts.items()))
    comparison = compare_studies(method, metric, verdicts)
    if output_format == "json":
        sys.stdout.write(json.dumps(comparison.to_dict()) + "\n")
    else:
        console.print(render_comparison(comparison), highlight=False, markup=False)
    raise typer.Exit(comparison.exit_code)
