"""The use cases the CLI and the Python API share, below both: open a store checked for what the caller will do,
its ledger, the study a reader shows (store.duck.resolve_study, re-exported), the ledger's rows. Errors are
PgsimErrors (one line each); the CLI prints them (cli_common.Commands), a notebook gets them raised. Nothing here
prints or exits.
"""

from __future__ import annotations

import os
from pathlib import Path

from pgsim.orchestrator.ledger import Ledger, LedgerError, sqlite_url
from pgsim.store.duck import resolve_study
from pgsim.store.files import Store
from pgsim.store.paths import StoreError


def checked_store(store_dir: str, must_exist: bool = False, writable: bool | None = None) -> Store:
    """The store at a directory or s3://bucket/prefix, or a one-line StoreError naming the fix: reading needs it
    to exist (`must_exist`); `writable` (default: when it need not exist yet, as for `run`) also checks that cells
    can write to it (Store.check_access(write=True): one probe object on S3)."""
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


def open_ledger(store: Store, ledger_url: str | None, must_exist: bool = False) -> Ledger:
    """The ledger at `ledger_url`, else the store's own SQLite file (StorePaths.ledger_path), read as it is when
    nothing can write beside it (a read-only mount, a published copy); an S3 store has none (SQLite needs a local
    file with working locks), so there a URL is required."""
    if ledger_url:
        return Ledger(ledger_url)
    path = store.paths.ledger_path
    if must_exist and not path.exists():
        raise LedgerError(f"no ledger in {store.paths.root} (pass --ledger URL if the run used another database)")
    return Ledger(sqlite_url(path), read_only=not os.access(path.parent, os.W_OK))


def ledger_rows(store: Store, ledger_url: str | None) -> list[dict]:
    """The ledger's rows when there is a ledger; a reader never creates one. Without a URL an S3 store reads as
    having no ledger (its `cells` view is empty), as a local store without one does."""
    if ledger_url:
        return open_ledger(store, ledger_url).rows()
    if store.paths.is_local and store.paths.ledger_path.exists():
        return open_ledger(store, None).rows()
    return []


__all__ = ["checked_store", "ledger_rows", "open_ledger", "resolve_study"]
