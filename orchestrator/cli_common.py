"""What every `pgsim` command shares: the typer app, the consoles, one-line failures, and opening a spec, a store
and a ledger with errors a user can act on."""

from __future__ import annotations

import inspect
import shlex
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from pgsim.errors import PgsimError, SpecError, StoreError
from pgsim.orchestrator.service import Study, checked_store, ledger_rows, load_study
from pgsim.orchestrator.service import open_ledger as service_open_ledger
from pgsim.schema.spec import StudySpec
from pgsim.store.files import Store, resolve_study

if TYPE_CHECKING:
    import duckdb  # store_views imports DuckDB when it is called, not when the CLI starts
    from typer._click import Context as ClickContext  # the click typer vendors: TyperGroup.invoke's argument

console = Console(soft_wrap=True)
errors = Console(stderr=True, soft_wrap=True)


def print_error(message: str) -> None:
    """One `error: ...` line on stderr; the message is text, never rich markup (it may hold [brackets])."""
    errors.print(f"[red]error:[/red] {escape(message)}", highlight=False, markup=True, soft_wrap=True)


def reflowed(text: str) -> str:
    """Each paragraph of a docstring on one line, paragraphs still apart (the terminal wraps them to its width)."""
    return "\n\n".join(" ".join(paragraph.split()) for paragraph in inspect.cleandoc(text).split("\n\n"))


class Commands(TyperGroup):
    """pgsim's command group: whatever PgsimError a command raises is printed here, once, one line per problem,
    with exit 2 (a command need not catch the errors of the layers it calls)."""

    def get_command(self, ctx: ClickContext, cmd_name: str) -> Any:
        """The command, its help's paragraphs each one line: typer keeps a docstring's single line breaks after
        the first paragraph, which the terminal then wraps again into ragged lines."""
        command = super().get_command(ctx, cmd_name)
        if command is not None and command.help:
            command.help = reflowed(command.help)
        return command

    def invoke(self, ctx: ClickContext) -> Any:
        try:
            return super().invoke(ctx)
        except PgsimError as exc:
            for line in exc.lines:
                print_error(line)
            raise typer.Exit(2) from None


app = typer.Typer(cls=Commands, add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Run the falsification checklist for simulator-RL safety claims.")

STORE_HELP = "Store directory (created if missing)."
LEDGER_HELP = "Ledger database URL (default: SQLite file inside the store)."
STUDY_HELP = "The study to show, of those the store holds (default: its only study)."
ADDRESS_HELP = ("Join this Ray cluster: auto, HOST:PORT (the head's GCS) or ray://HOST:10001. Without it a private "
                "local cluster is started, bound to 127.0.0.1.")
RESOURCE_HELP = ("Resource per cell over the spec's resources:, as FIELD=VALUE or KIND.FIELD=VALUE (kinds train, "
                 "replay; fields num_cpus, num_gpus, memory_gb, max_retries); repeatable.")
DASHBOARD_HELP = "The Ray dashboard serving the Jobs API, e.g. http://HEAD:8265."


def fail(message: str, code: int = 2) -> NoReturn:
    print_error(message)
    raise typer.Exit(code)


def default_spec_path() -> Path:
    return Path(str(resources.files("pgsim.dags") / "toy.yaml"))


# Opening a store or a ledger is service's: their errors are PgsimErrors, which the Commands group prints.
open_store = checked_store
open_ledger = service_open_ledger
existing_ledger_rows = ledger_rows  # a reading command (query, report) never creates a ledger


def select_study(store: Store, requested: str | None) -> str | None:
    """The study a reading command shows (store.files.resolve_study: --study, else the only one), or exit 2 with
    one line; None when the store records no study yet. A study recorded by other worker semantics is read with a
    one-line note on stderr."""
    try:
        selected = resolve_study(store, requested)
    except (StoreError, OSError) as exc:
        fail(str(exc).splitlines()[0])
    if selected is not None:
        note_semantics(store, selected)
        note_unfinished(store, selected)
    return selected


def resume_command(store: Store, study: str) -> str:
    """`pgsim resume` of `study` in `store`, quoted for a shell (a store path may hold spaces or quotes)."""
    return shlex.join(["pgsim", "resume", "--store", store.paths.root, "--study", study])


def note_unfinished(store: Store, study: str) -> None:
    """The one-line note on stderr when the store holds `study` in part (some of its recorded cells have a
    manifest, not all): how far it is, that what follows reads the cells done, and the `pgsim resume` that runs
    the rest. A study none of whose cells has a manifest says nothing: a reader finds no rows of it, or the rows
    were written without cells (store.synthetic)."""
    try:
        cells = store.study_cell_ids(study)
        done = len(cells & store.committed_cell_ids())
    except (StoreError, OSError) as exc:
        fail(str(exc).splitlines()[0])
    if 0 < done < len(cells):
        command = resume_command(store, study)
        errors.print(f"note: study {study} is not whole in this store ({done:,} of {len(cells):,} cells done): what "
                     f"follows reads the cells done; `{command}` runs the rest", markup=False, highlight=False)


def note_semantics(store: Store, study: str) -> None:
    """The one-line note on stderr when `study` was recorded by other worker semantics than this pgsim's."""
    try:
        note = store.semantics_note(study)
    except (StoreError, OSError) as exc:
        fail(str(exc).splitlines()[0])
    if note:
        errors.print(f"note: {note}", markup=False, highlight=False)


def load_source(spec_path: Path, resource_overrides: list[str] | None = None) -> Study:
    """service.load_study, or exit 2 with the spec's problems, one per line, each naming the file and field."""
    try:
        return load_study(spec_path, resource_overrides or [])
    except SpecError as exc:
        for line in exc.lines:
            errors.print(line, highlight=False, markup=False, soft_wrap=True)
        raise typer.Exit(2) from None


def load(spec_path: Path, resource_overrides: list[str] | None = None) -> StudySpec:
    return load_source(spec_path, resource_overrides).spec


def store_views(store: Store, ledger_rows: list[dict[str, Any]] | None = None, *, study: str | None = None,
                aggregate_views: bool = True) -> duckdb.DuckDBPyConnection:
    """DuckDB over the store's views of `study` (store.duck.connect), or a one-line error when the store cannot be
    listed."""
    from pgsim.store.duck import connect

    try:
        return connect(store, ledger_rows, study=study, aggregate_views=aggregate_views)
    except (StoreError, OSError) as exc:
        fail(f"store {store.paths.root}: cannot read its parts ({str(exc).splitlines()[0]})")
