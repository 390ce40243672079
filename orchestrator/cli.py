"""`pgsim` command line: validate, run, submit, jobs, logs, status, resume, query, tables, report, figures."""

from __future__ import annotations

import contextlib
import json
import sys
from importlib import resources
from pathlib import Path
from typing import Any, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from pgsim.orchestrator.driver import MAX_IN_FLIGHT, run_cells
from pgsim.orchestrator.executors import ExecutorError, make_executor
from pgsim.orchestrator.ledger import Ledger, LedgerError, sqlite_url
from pgsim.schema.cells import count_by_kind, expand_cells
from pgsim.schema.spec import SpecError, StudySpec, load_spec, parse_spec_text, with_resource_overrides
from pgsim.store.files import Store
from pgsim.store.paths import StoreError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Run the falsification checklist for simulator-RL safety claims.")
console = Console(soft_wrap=True)
errors = Console(stderr=True, soft_wrap=True)

STORE_HELP = "Store directory (created if missing)."
LEDGER_HELP = "Ledger database URL (default: SQLite file inside the store)."
ADDRESS_HELP = ("Join this Ray cluster: auto, HOST:PORT (the head's GCS) or ray://HOST:10001. Without it a private "
                "local cluster is started, bound to 127.0.0.1.")
RESOURCE_HELP = ("Resource per cell over the spec's resources:, as FIELD=VALUE or KIND.FIELD=VALUE (kinds train, "
                 "replay; fields num_cpus, num_gpus, memory_gb, max_retries); repeatable.")
DASHBOARD_HELP = "The Ray dashboard serving the Jobs API, e.g. http://HEAD:8265."


def fail(message: str, code: int = 2) -> None:
    errors.print(f"[red]error:[/red] {message}", highlight=False, markup=True, soft_wrap=True)
    raise typer.Exit(code)


def default_spec_path() -> Path:
    return Path(str(resources.files("pgsim.dags") / "toy.yaml"))


def open_store(store_dir: str, must_exist: bool = False, writable: bool | None = None) -> Store:
    """The store at a directory or s3://bucket/prefix, checked before anything runs (one line and exit 2 if not):
    reading commands need it to exist (`must_exist`); `writable` (default: when it need not exist yet, as for
    `run`) also checks that cells can write to it (Store.check_access(write=True): one probe object on S3)."""
    writable = not must_exist if writable is None else writable
    try:
        the_store = Store(store_dir)
        root = the_store.paths.root
        if the_store.paths.is_local and must_exist and not Path(root).is_dir():
            fail(f"store {store_dir!r} does not exist; run `pgsim run SPEC --store {store_dir}` first")
        the_store.check_access(write=writable)
        if must_exist and not the_store.paths.is_local and the_store.is_empty():
            fail(f"store {root} holds nothing yet; run `pgsim run SPEC --store {root} --ledger URL` first")
    except StoreError as exc:
        fail(str(exc))
    return the_store


def open_ledger(store: Store, ledger_url: str | None, must_exist: bool = False) -> Ledger:
    """The ledger at --ledger URL, else the store's own SQLite file (StorePaths.ledger_path); an S3 store has
    none (SQLite needs a local file with working locks), so there --ledger is required, with a one-line error."""
    try:
        if ledger_url:
            return Ledger(ledger_url)
        path = store.paths.ledger_path
        if must_exist and not path.exists():
            fail(f"no ledger in {store.paths.root} (pass --ledger URL if the run used another database)")
        return Ledger(sqlite_url(path))
    except (LedgerError, StoreError) as exc:
        fail(str(exc))


def load(spec_path: Path, resource_overrides: list[str] | None = None) -> StudySpec:
    try:
        return with_resource_overrides(load_spec(spec_path), resource_overrides or [])
    except SpecError as exc:
        for line in exc.lines:
            errors.print(line, highlight=False, markup=False, soft_wrap=True)
        raise typer.Exit(2)


@contextlib.contextmanager
def progress_bar(description: str, total: int):
    """A progress bar for the duration of a run; yields the callback the driver reports its counts to."""
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("failed {task.fields[failed]}  in flight {task.fields[running]}"),
                  TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=console,
                  transient=False) as bar:
        task = bar.add_task(description, total=total, failed=0, running=0)

        def on_progress(counts: dict) -> None:
            bar.update(task, completed=counts["done"] + counts["failed"], failed=counts["failed"],
                       running=counts["running"])

        yield on_progress


def execute(spec: StudySpec, spec_text: str, source: str, store: Store, ledger: Ledger, executor_kind: str,
            address: str | None, num_cpus: int, show_progress: bool) -> None:
    """Run a study's cells; the store was checked writable by open_store before this."""
    cells = expand_cells(spec)
    try:
        ledger.record_study(spec.study, spec_text, source)
    except LedgerError as exc:
        fail(str(exc))
    store.write_bytes(store.paths.study_spec(spec.study), spec_text.encode())
    resources_ = spec.resources.by_kind()
    executor = None
    try:
        executor = make_executor(executor_kind, store.paths.root, address=address, num_cpus=num_cpus)
        executor.check_resources({kind: resources_[kind] for kind in count_by_kind(cells)})
    except ExecutorError as exc:
        if executor is not None:
            executor.close()
        fail(str(exc))
    # The in-process executor runs one cell at a time, so it claims one at a time: drivers sharing a ledger then
    # share the work instead of the first claiming every ready cell.
    max_in_flight = 1 if executor.name == "inprocess" else MAX_IN_FLIGHT
    try:
        with progress_bar(spec.study, len(cells)) if show_progress else contextlib.nullcontext() as on_progress:
            summary = run_cells(cells, store, ledger, executor, resources_, on_progress, max_in_flight=max_in_flight)
    except LedgerError as exc:  # the ledger's server went away mid-run; what was committed stays committed
        fail(f"{exc}; `pgsim resume` picks up where this run stopped")
    finally:
        executor.close()
    others = f", {summary.by_others} finished by another driver" if summary.by_others else ""
    console.print(f"{spec.study}: {summary.total} cells — {summary.skipped} already done, {summary.adopted} "
                  f"recovered from the store, {summary.done} ran{others}, {len(summary.failed)} failed, "
                  f"{summary.blocked} blocked by a failure ({summary.wall_s:.1f} s)", highlight=False)
    for failure in summary.failed[:10]:
        last = (failure["error"] or "").strip().splitlines()[-1:] or [""]
        console.print(f"  failed {failure['kind']} {failure['cell_id']}: {last[0]}", highlight=False, markup=False)
    console.print(f"store: {store.paths.root}", highlight=False)
    if not summary.ok:
        console.print("run `pgsim status --store ...` for the errors and `pgsim resume --store ...` to retry them")
        raise typer.Exit(1)


def existing_ledger_rows(store: Store, ledger_url: str | None) -> list[dict]:
    """The ledger's rows when there is a ledger; a reading command (query, report) never creates one. Without
    --ledger an S3 store reads as having no ledger (its `cells` view is empty), as a local store without one does."""
    if ledger_url:
        return open_ledger(store, ledger_url).rows()
    if store.paths.is_local and store.paths.ledger_path.exists():
        return open_ledger(store, None).rows()
    return []


def store_views(store: Store, ledger_rows: list[dict] | None = None, *, aggregate_views: bool = True):
    """DuckDB over the store's views (store.duck.connect), or a one-line error when the store cannot be listed."""
    from pgsim.store.duck import connect

    try:
        return connect(store, ledger_rows, aggregate_views=aggregate_views)
    except (StoreError, OSError) as exc:
        fail(f"store {store.paths.root}: cannot read its parts ({str(exc).splitlines()[0]})")


def build_each(registry: dict, wanted: list[str], con, study: str | None) -> tuple[list[tuple[str, Any]], list[str]]:
    """Each wanted table or figure that the store has the inputs for, and the missing-evidence messages of the rest."""
    from pgsim.analysis.tables import MissingEvidence

    built, missing = [], []
    for name in wanted:
        try:
            built.append((name, registry[name](con, study)))
        except MissingEvidence as exc:
            missing.append(str(exc))
    return built, missing


def report_missing(missing: list[str], produced: int) -> None:
    """Missing evidence on stderr; exit 1 when nothing at all could be produced."""
    for message in missing:
        errors.print(f"missing evidence: {message}", highlight=False, markup=False)
    if not produced:
        raise typer.Exit(1)


@app.command()
def validate(spec: Path = typer.Argument(None, help="Study spec (YAML); the packaged toy study if omitted.")):
    """Check a spec and print its cell counts by kind; nothing runs."""
    spec_path = spec or default_spec_path()
    study = load(spec_path)
    cells = expand_cells(study)
    counts = count_by_kind(cells)
    detail = ", ".join(f"{count} {kind}" for kind, count in counts.items())
    console.print(f"{spec_path}: study {study.study!r} is valid: {len(cells)} cells ({detail})", highlight=False)


@app.command()
def run(spec: Path = typer.Argument(None, help="Study spec (YAML); the packaged toy study if omitted."),
        store: str = typer.Option(..., "--store", help=STORE_HELP),
        ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP),
        address: Optional[str] = typer.Option(None, "--address", help=ADDRESS_HELP),
        num_cpus: int = typer.Option(2, "--num-cpus", help="CPUs of the local Ray cluster."),
        executor: str = typer.Option("ray", "--executor", help="ray, or inprocess to debug cells one by one."),
        resource: list[str] = typer.Option([], "--resource", help=RESOURCE_HELP),
        progress: bool = typer.Option(True, "--progress/--no-progress")):
    """Run every cell of SPEC that the store does not have yet."""
    spec_path = spec or default_spec_path()
    study = load(spec_path, resource)
    the_store = open_store(store)
    execute(study, spec_path.read_text(), str(spec_path), the_store, open_ledger(the_store, ledger), executor,
            address, num_cpus, progress)


@app.command()
def resume(store: str = typer.Option(..., "--store", help=STORE_HELP),
           ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP),
           study: Optional[str] = typer.Option(None, "--study", help="Study to resume (default: the latest run)."),
           address: Optional[str] = typer.Option(None, "--address", help=ADDRESS_HELP),
           num_cpus: int = typer.Option(2, "--num-cpus"),
           executor: str = typer.Option("ray", "--executor"),
           resource: list[str] = typer.Option([], "--resource", help=RESOURCE_HELP),
           progress: bool = typer.Option(True, "--progress/--no-progress")):
    """Rerun the failed and missing cells of the spec this store recorded."""
    the_store = open_store(store, must_exist=True, writable=True)
    the_ledger = open_ledger(the_store, ledger, must_exist=True)
    try:
        record = the_ledger.study(study)
    except LedgerError as exc:
        fail(str(exc))
    try:
        spec = parse_spec_text(record.spec_text, record.spec_source)
    except SpecError as exc:
        fail(f"the spec recorded for study {record.name!r} no longer validates: {exc.lines[0]}")
    try:
        spec = with_resource_overrides(spec, resource)
    except SpecError as exc:
        fail(exc.lines[0])
    execute(spec, record.spec_text, record.spec_source, the_store, the_ledger, executor, address, num_cpus, progress)


@app.command()
def status(store: str = typer.Option(..., "--store", help=STORE_HELP),
           ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP),
           study: Optional[str] = typer.Option(None, "--study")):
    """Counts by state, and each failed cell with its error."""
    the_store = open_store(store, must_exist=True)
    the_ledger = open_ledger(the_store, ledger, must_exist=True)
    try:
        record = the_ledger.study(study)
    except LedgerError as exc:
        fail(str(exc))
    spec = parse_spec_text(record.spec_text, record.spec_source)
    cell_ids = {cell.cell_id for cell in expand_cells(spec)}
    rows = [row for row in the_ledger.rows(record.name) if row["cell_id"] in cell_ids]
    counts = {state: 0 for state in ("done", "failed", "running", "pending")}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    counts["missing"] = len(cell_ids) - len(rows)
    table = Table(title=f"study {record.name} ({len(cell_ids)} cells)")
    for state in counts:
        table.add_column(state, justify="right")
    table.add_row(*(str(count) for count in counts.values()))
    console.print(table)
    for row in rows:
        if row["status"] == "failed":
            console.print(f"[red]failed[/red] {row['kind']} {row['cell_id']} (attempts {row['attempts']}, "
                          f"worker {row['worker']}):", highlight=False)
            console.print("    " + (row["error"] or "").strip().replace("\n", "\n    "), highlight=False, markup=False)


@app.command()
def query(sql: str = typer.Argument(..., help="One read-only SQL statement over episodes, train_log, cells."),
          store: str = typer.Option(..., "--store", help=STORE_HELP),
          ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP),
          output_format: str = typer.Option("table", "--format", help="table, csv or json")):
    """Run read-only SQL over the store (DuckDB)."""
    from pgsim.store.duck import QueryRefused, run_query

    if output_format not in {"table", "csv", "json"}:
        fail(f"--format {output_format!r}: expected table, csv or json")
    the_store = open_store(store, must_exist=True)
    con = store_views(the_store, existing_ledger_rows(the_store, ledger))
    try:
        result = run_query(con, sql)
    except QueryRefused as exc:
        fail(str(exc))
    except Exception as exc:  # DuckDB's own errors: bad column, syntax, ...
        fail(f"query failed: {str(exc).splitlines()[0]}")
    print_arrow(result, output_format)


def print_arrow(result, output_format: str) -> None:
    rows = result.to_pylist()
    if output_format == "json":
        sys.stdout.write(json.dumps(rows, default=str) + "\n")
    elif output_format == "csv":
        import csv

        writer = csv.writer(sys.stdout)
        writer.writerow(result.column_names)
        for row in rows:
            writer.writerow([row[name] for name in result.column_names])
    else:
        table = Table()
        for name in result.column_names:
            table.add_column(name)
        for row in rows:
            table.add_row(*("" if row[name] is None else str(row[name]) for name in result.column_names))
        console.print(table)


@app.command()
def tables(store: str = typer.Option(..., "--store", help=STORE_HELP),
           ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP),
           study: Optional[str] = typer.Option(None, "--study", help="One study of the store (default: all)."),
           only: Optional[str] = typer.Option(None, "--only", help="Comma-separated table numbers, e.g. VII,X."),
           output_format: str = typer.Option("md", "--format", help="md, csv or tex (a booktabs tabular)."),
           out: Optional[Path] = typer.Option(None, "--out", help="Write one file per table here (table-VII.md, "
                                              "...) and print the paths, instead of printing the tables.")):
    """Print the paper's tables that the store has the rows for; a table whose inputs are missing says so."""
    from pgsim.analysis.tables import TABLES, store_studies

    if output_format not in ("md", "csv", "tex"):
        fail(f"--format {output_format!r}: expected md, csv or tex")
    wanted = [name.strip().upper() for name in only.split(",") if name.strip()] if only else list(TABLES)
    unknown = [name for name in wanted if name not in TABLES]
    if unknown or not wanted:
        fail(f"--only {only!r}: no table {', '.join(unknown) or '(none named)'}; known tables: {', '.join(TABLES)}")
    if out is not None and out.exists() and not out.is_dir():
        fail(f"--out {str(out)!r} is a file; give a folder for the table files")
    the_store = open_store(store, must_exist=True)
    con = store_views(the_store, aggregate_views=False)  # the tables materialize the aggregates once themselves
    if study is not None:
        known = store_studies(con)
        if study not in known:
            fail(f"--study {study!r}: the store has no episodes of it; it has {', '.join(known) or 'no studies'} "
                 "(leave out --study for all of them)")
    built, missing = build_each(TABLES, wanted, con, study)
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
           study: Optional[str] = typer.Option(None, "--study", help="One study of the store (default: all)."),
           ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP)):
    """Write the evidence bundle (paper Table IV) as one self-contained HTML file: tables, figures, missing evidence."""
    from pgsim.analysis.report import UnknownStudy, write_report

    if out.exists() and out.is_dir():
        fail(f"--out {str(out)!r} is a directory; give the HTML file to write, e.g. --out {out / 'report.html'}")
    the_store = open_store(store, must_exist=True)
    try:
        path, bundle = write_report(the_store, out, study, existing_ledger_rows(the_store, ledger))
    except UnknownStudy as exc:
        fail(str(exc))
    except (StoreError, OSError) as exc:  # the store went away mid-read (S3 errors carry no secrets)
        fail(f"store {the_store.paths.root}: {str(exc).splitlines()[0]}")
    for item, message in bundle.missing:
        errors.print(f"missing evidence: {item}: {message}", highlight=False, markup=False)
    for item, message in bundle.errors:
        errors.print(f"[red]error:[/red] {item} failed: {message}", highlight=False)
    console.print(f"{len(bundle.tables)} tables, {len(bundle.figures)} figures, {len(bundle.missing)} missing, "
                  f"{len(bundle.errors)} errors", highlight=False)
    console.print(str(path), highlight=False, markup=False)


@app.command()
def figures(store: str = typer.Option(..., "--store", help=STORE_HELP),
            out: Path = typer.Option(..., "--out", help="Folder for the PNG and SVG files (created if missing)."),
            study: Optional[str] = typer.Option(None, "--study"),
            only: Optional[str] = typer.Option(None, "--only", help="Comma-separated figures, e.g. 3,4,learning.")):
    """Write the paper's figures that the store has the rows for, as PNG and SVG; a figure whose inputs are
    missing says so."""
    from pgsim.analysis.figures import FIGURES

    wanted = [name.strip() for name in only.split(",")] if only else list(FIGURES)
    unknown = [name for name in wanted if name not in FIGURES]
    if unknown:
        fail(f"--only {only!r}: no figure {', '.join(unknown)}; available: {', '.join(FIGURES)}")
    if out.exists() and not out.is_dir():
        fail(f"--out {str(out)!r} is a file; give a folder for the figures")
    built, missing = build_each(FIGURES, wanted, store_views(open_store(store, must_exist=True)), study)
    for _, result in built:
        for path in result.save(out):
            console.print(str(path), highlight=False, markup=False)
    report_missing(missing, len(built))


@app.command()
def verdict(store: str = typer.Option(..., "--store", help=STORE_HELP),
            method: str = typer.Option(..., "--method", help="The method to judge, as the store names it (e.g. pg)."),
            baselines: Optional[str] = typer.Option(
                None, "--baselines", help="Comma-separated cheap-control baselines (default: vanilla, smooth, dr, "
                "pg, l1, energy, minus the method)."),
            study: Optional[str] = typer.Option(None, "--study", help="One study of the store (default: all)."),
            budget: Optional[int] = typer.Option(
                None, "--budget", help="Training budget to judge (default: per task, the method's largest with "
                "action_shift episodes)."),
            seed: int = typer.Option(0, "--seed", help="Seed of the bootstrap resampling."),
            output_format: str = typer.Option("text", "--format", help="text or json")):
    """The falsification checklist as a gate: exit 0 if the method beats every cheap-control baseline on every
    task (paired-seed bootstrap CIs of shifted and worst-shift success above zero), 1 if not."""
    from pgsim.analysis.verdict import VerdictError, judge, render_text

    if output_format not in {"text", "json"}:
        fail(f"--format {output_format!r}: expected text or json")
    con = store_views(open_store(store, must_exist=True))
    names = baselines.split(",") if baselines is not None else None
    try:
        result = judge(con, method, names, study=study, budget=budget, seed=seed)
    except VerdictError as exc:
        fail(str(exc))
    if output_format == "json":
        sys.stdout.write(json.dumps(result.to_dict()) + "\n")
    else:
        console.print(render_text(result), highlight=False, markup=False)
    raise typer.Exit(result.exit_code)


@app.command()
def submit(spec: Path = typer.Argument(None, help="Study spec (YAML); the packaged toy study if omitted."),
           address: str = typer.Option(..., "--address", help=DASHBOARD_HELP),
           store: str = typer.Option(..., "--store", help="Store every node reaches, e.g. s3://bucket/prefix."),
           ledger: Optional[str] = typer.Option(None, "--ledger", help=LEDGER_HELP),
           resource: list[str] = typer.Option([], "--resource", help=RESOURCE_HELP)):
    """Submit the study's driver to a Ray cluster as a Ray Job; prints the job id. Resubmitting is idempotent:
    the job skips what the store already has."""
    from pgsim.orchestrator.jobs import JobsError, submit_study

    spec_path = spec or default_spec_path()
    study = load(spec_path, resource)
    try:
        job = submit_study(address, study.study, spec_path.read_text(), store, ledger, resource)
    except JobsError as exc:
        fail(str(exc))
    console.print(f"submitted {study.study} as Ray job {job.job_id}", highlight=False)
    console.print(f"  follow it:  pgsim logs {job.job_id} --address {address} --follow", highlight=False)
    console.print(f"  all jobs:   pgsim jobs --address {address}", highlight=False)
    console.print(f"  its cells:  pgsim status --store {store}" + (f" --ledger {ledger}" if ledger else ""),
                  highlight=False, markup=False)


@app.command()
def jobs(address: str = typer.Option(..., "--address", help=DASHBOARD_HELP),
         output_format: str = typer.Option("table", "--format", help="table or json")):
    """The cluster's Ray Jobs, newest first: id, status, study, start, end."""
    import time as clock

    from pgsim.orchestrator.jobs import JobsError, list_jobs

    if output_format not in {"table", "json"}:
        fail(f"--format {output_format!r}: expected table or json")
    try:
        rows = list_jobs(address)
    except JobsError as exc:
        fail(str(exc))
    if output_format == "json":
        sys.stdout.write(json.dumps(rows) + "\n")
        return
    table = Table(title=f"Ray jobs at {address}")
    longest = max((len(row["job_id"]) for row in rows), default=3)
    table.add_column("job", no_wrap=True, min_width=longest)  # ids are copied into `pgsim logs`: never cut
    for column in ("status", "study", "started", "ended"):
        table.add_column(column, overflow="fold")

    def when(epoch):
        return clock.strftime("%Y-%m-%d %H:%M:%S", clock.localtime(epoch)) if epoch else ""

    for row in rows:
        table.add_row(row["job_id"], row["status"], row["study"], when(row["start"]), when(row["end"]))
    console.print(table)


@app.command()
def logs(job_id: str = typer.Argument(..., help="The job id `pgsim submit` printed."),
         address: str = typer.Option(..., "--address", help=DASHBOARD_HELP),
         follow: bool = typer.Option(False, "--follow", "-f", help="Keep printing until the job ends.")):
    """A Ray Job's driver output; exit 0 if it succeeded or is still running, 1 if it failed or was stopped."""
    from pgsim.orchestrator.jobs import JobsError, job_logs

    def write(text: str) -> None:
        sys.stdout.write(text)
        sys.stdout.flush()

    try:
        final = job_logs(address, job_id, follow, write)
    except JobsError as exc:
        fail(str(exc))
    if final in ("FAILED", "STOPPED"):
        errors.print(f"job {job_id}: {final}", highlight=False, markup=False)
        raise typer.Exit(1)


def main() -> None:
    app()
