"""What every `pgsim` command shares: the typer app, the consoles, one-line failures, and opening a spec, a store
and a ledger with errors a user can act on."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from pgsim.errors import PgsimError
from pgsim.orchestrator.ledger import Ledger, sqlite_url
from pgsim.schema.spec import SpecError, StudySpec, load_spec, with_resource_overrides
from pgsim.store.files import Store
from pgsim.store.paths import StoreError

console = Console(soft_wrap=True)
errors = Console(stderr=True, soft_wrap=True)


def print_error(message: str) -> None:
    """One `error: ...` line on stderr; the message is text, never rich markup (it may hold [brackets])."""
    errors.print(f"[red]error:[/red] {escape(message)}", highlight=False, markup=True, soft_wrap=True)


class Commands(TyperGroup):
    """pgsim's command group: whatever PgsimError a command raises is printed here, once, one line per problem,
    with exit 2 (a command need not catch the errors of the layers it calls)."""

    def invoke(self, ctx):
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


def fail(message: str, code: int = 2) -> None:
    print_error(message)
    raise typer.Exit(code)


def default_spec_path() -> Path:
    return Path(str(resources.files("pgsim.dags") / "toy.yaml"))


def open_store(store_dir: str, must_exist: bool = False, writable: bool | None = None) -> Store:
    """The store at a directory or s3://bucket/prefix, checked before anything runs (one line and exit 2 if not):
    see checked_store."""
    return checked_store(store_dir, must_exist, writable)


def checked_store(store_dir: str, must_exist: bool = False, writable: bool | None = None) -> Store:
    """The store at a directory or s3://bucket/prefix, or a one-line StoreError naming the fix (the CLI's
    open_store and the Python API share it): reading needs it to exist (`must_exist`); `writable` (default: when it
    need not exist yet, as for `run`) also checks that cells can write to it (Store.check_access(write=True): one
    probe object on S3)."""
    writable = not must_exist if writable is None else writable
    try:
        the_store = Store(store_dir)
        root = the_store.paths.root
        if the_store.paths.is_local and must_exist and not Path(root).is_dir():
            raise StoreError(f"store {store_dir!r} does not exist; run `pgsim run SPEC --store {store_dir}` first")
        the_store.check_access(write=writable)
        if must_exist and not the_store.paths.is_local and the_store.is_empty():
            raise StoreError(f"store {root} holds nothing yet; run `pgsim run SPEC --store {root} --ledger URL` "
                             "first")
        the_store.check_format()  # a store from before the shared cell pool: refused by every command
    except OSError as exc:  # listing or reading the marker failed after access was granted (S3 errors carry no secret)
        raise StoreError(f"store {store_dir}: {str(exc).splitlines()[0]}") from None
    return the_store


def select_study(store: Store, requested: str | None) -> str | None:
    """The study a reading command shows (store.duck.resolve_study: --study, else the only one), or exit 2 with
    one line; None when the store records no study yet. A study recorded by other worker semantics is read with a
    one-line note on stderr."""
    from pgsim.store.duck import resolve_study

    try:
        selected = resolve_study(store, requested)
        note = None if selected is None else store.semantics_note(selected)
    except (StoreError, OSError) as exc:
        fail(str(exc).splitlines()[0])
    if note:
        errors.print(f"note: {note}", markup=False, highlight=False)
    return selected


def open_ledger(store: Store, ledger_url: str | None, must_exist: bool = False) -> Ledger:
    """The ledger at --ledger URL, else the store's own SQLite file (StorePaths.ledger_path); an S3 store has
    none (SQLite needs a local file with working locks), so there --ledger is required, with a one-line error."""
    if ledger_url:
        return Ledger(ledger_url)
    path = store.paths.ledger_path
    if must_exist and not path.exists():
        fail(f"no ledger in {store.paths.root} (pass --ledger URL if the run used another database)")
    # a store nothing can write here (a read-only mount, a published copy): its ledger is read as it is
    return Ledger(sqlite_url(path), read_only=not os.access(path.parent, os.W_OK))


def load(spec_path: Path, resource_overrides: list[str] | None = None) -> StudySpec:
    try:
        spec = with_resource_overrides(load_spec(spec_path), resource_overrides or [])
    except SpecError as exc:
        for line in exc.lines:
            errors.print(line, highlight=False, markup=False, soft_wrap=True)
        raise typer.Exit(2) from None
    check_audit_encoders(spec_path, spec)
    return spec


def check_audit_encoders(spec_path: Path, spec: StudySpec) -> None:
    """Exit 2 with one line when an audit encoder cannot load here (e.g. a clip file of another architecture),
    before any cell runs; the spec check only knows the names and that the clip file exists."""
    if spec.audit is None:
        return
    from pgsim.workers.audit.encoders import check_encoder

    for name in spec.audit.encoders:
        problem = check_encoder(name, spec.audit.clip_path(), spec.audit.clip_model)
        if problem:
            field = "audit.clip_checkpoint" if name == "clip" else "audit.encoder"
            errors.print(f"{spec_path}: {field}: {problem}", highlight=False, markup=False, soft_wrap=True)
            raise typer.Exit(2)


def existing_ledger_rows(store: Store, ledger_url: str | None) -> list[dict]:
    """The ledger's rows when there is a ledger; a reading command (query, report) never creates one. Without
    --ledger an S3 store reads as having no ledger (its `cells` view is empty), as a local store without one does."""
    if ledger_url:
        return open_ledger(store, ledger_url).rows()
    if store.paths.is_local and store.paths.ledger_path.exists():
        return open_ledger(store, None).rows()
    return []


def store_views(store: Store, ledger_rows: list[dict] | None = None, *, study: str | None = None,
                aggregate_views: bool = True):
    """DuckDB over the store's views of `study` (store.duck.connect), or a one-line error when the store cannot be
    listed."""
    from pgsim.store.duck import connect

    try:
        return connect(store, ledger_rows, study=study, aggregate_views=aggregate_views)
    except (StoreError, OSError) as exc:
        fail(f"store {store.paths.root}: cannot read its parts ({str(exc).splitlines()[0]})")
