"""The ledger: one row per cell (status, attempts, error, worker, timings) and its claim, in any SQLAlchemy database.

SQLite (the default, inside the store) runs in WAL mode so `pgsim status` can read while a run writes; PostgreSQL
(or any server database) lets drivers on several machines share one study. Drivers write in batches, inside
transactions; several drivers may work one study at once, and claims (see `claim`) keep them off each other's
cells. Every database error reaches the user as one `LedgerError` line naming the URL with its password hidden.
"""

from __future__ import annotations

import importlib.util
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from sqlalchemy import create_engine, delete, event, func, insert, select, text, update
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.engine import URL, Connection, Row, make_url
from sqlalchemy.engine.interfaces import DBAPIConnection
from sqlalchemy.exc import ArgumentError, DBAPIError, IntegrityError, NoSuchModuleError
from sqlalchemy.orm import Session
from sqlalchemy.pool import ConnectionPoolEntry

from pgsim.errors import LedgerError, SpecError
from pgsim.schema.cell_models import Manifest, manifest_json
from pgsim.schema.cells import Cell, expand_cells
from pgsim.schema.ledger_models import Base, CellRecord, ClaimRecord, StudyRecord
from pgsim.schema.spec import parse_spec_text
from pgsim.schema.tables import LEDGER_COLUMNS
from pgsim.store.files import cell_ids_digest

CHUNK = 500  # ids per IN (...) clause: well under SQLite's variable limit
CONNECT_TIMEOUT_S = 5  # a server that is down or unreachable is reported in seconds, not after TCP's minutes
RETRIES = 5  # of a transaction that lost a deadlock or its connection
SCHEMA_LOCK_KEY = 0x70677369  # "pgsi": the advisory lock that serializes creating the ledger's tables
TRANSIENT_SQLSTATES = {"40001", "40P01", "55P03"}  # serialization failure, deadlock detected, lock not available
T = TypeVar("T")




def sqlite_url(path: str | Path) -> URL:
    return URL.create("sqlite", database=str(path))


CellStatus = Literal["done", "failed"]
"""How a cell ended, as a driver records it (a ledger row is also pending or running before that: STATES)."""


@dataclass(frozen=True)
class CellResult:
    """What the driver records about one cell that finished, failed, or cannot run."""

    cell_id: str
    status: CellStatus
    attempts: int
    error: str | None = None
    worker: str | None = None
    started_at: float | None = None
    finished_at: float | None = None
    manifest: Manifest | None = None

    @classmethod
    def done(cls, cell_id: str, manifest: Manifest, attempts: int, worker: str | None = None) -> CellResult:
        return cls(cell_id, "done", max(attempts, 1), None, manifest.worker or worker, manifest.started_at,
                   manifest.finished_at, manifest)

    @classmethod
    def blocked(cls, cell_id: str, failed_dep: str) -> CellResult:
        return cls(cell_id, "failed", 0, f"not run: it depends on cell {failed_dep}, which failed")

    def values(self) -> dict[str, Any]:
        """The `cells` columns this result sets."""
        wall_s = self.finished_at - self.started_at if self.started_at and self.finished_at else None
        manifest = None if self.manifest is None else manifest_json(self.manifest)
        return {"status": self.status, "attempts": self.attempts, "error": self.error, "worker": self.worker,
                "started_at": self.started_at, "finished_at": self.finished_at, "wall_s": wall_s,
                "manifest": manifest}


@dataclass
class Claimed:
    """What `claim` found for the cells asked for: every cell asked for is in exactly one of the four."""

    won: list[str] = field(default_factory=list)
    """Now held by this driver: run them."""
    taken_over: set[str] = field(default_factory=set)
    """The subset of `won` whose claim had expired under another driver: it may have committed them before dying."""
    finished: dict[str, CellRecord] = field(default_factory=dict)
    """Recorded by another driver since this run began (done, or failed); detached records."""
    held: list[str] = field(default_factory=list)
    """Under another live driver's claim: wait for them."""
    spare: list[str] = field(default_factory=list)
    """Free, but beyond the limit asked for."""


def study_digest(spec_text: str, source: str) -> str:
    """The digest of a spec's cell ids, by expanding it: only for a study recorded before the ledger kept its
    digest (StudyRecord.cells_digest), once, when that study is recorded again."""
    return cell_ids_digest(cell.cell_id for cell in expand_cells(parse_spec_text(spec_text, source)))


def _legacy_digest(record: StudyRecord) -> str | None:
    """The cells digest of a study recorded before the ledger kept one, by expanding its recorded spec; None when
    that spec no longer validates (it cannot be resumed, so the spec recorded now replaces it)."""
    try:
        return study_digest(record.spec_text, record.spec_source)
    except SpecError:
        return None


def _add_missing_columns(connection: Connection) -> None:
    """Columns added to a table after ledgers were written with it: added to an existing table (nullable)."""
    from sqlalchemy import inspect

    present = {column["name"] for column in inspect(connection).get_columns(StudyRecord.__tablename__)}
    if "cells_digest" not in present:
        connection.execute(text(f"ALTER TABLE {StudyRecord.__tablename__} ADD COLUMN cells_digest VARCHAR(64)"))


def _resolve_url(url: str | URL) -> URL:
    try:
        resolved = make_url(url) if isinstance(url, str) else url
    except ArgumentError:
        raise LedgerError(f"--ledger {url!r} is not a database URL (expected e.g. sqlite:///path/ledger.sqlite "
                          "or postgresql://user@host/db)") from None
    if resolved.drivername == "postgres":  # the spelling of Heroku and libpq; SQLAlchemy knows only postgresql
        resolved = resolved.set(drivername="postgresql")
    if resolved.drivername == "postgresql" and importlib.util.find_spec("psycopg2") is None:
        resolved = resolved.set(drivername="postgresql+psycopg")  # SQLAlchemy's default driver is psycopg2
    return resolved


class Ledger:
    def __init__(self, url: str | URL, connect_timeout_s: int = CONNECT_TIMEOUT_S, read_only: bool = False):
        """`read_only`: a SQLite file on a medium nothing can write (a published store, a read-only mount), opened
        as immutable (no locks, no WAL files to create); only the reading methods work then."""
        self.url = _resolve_url(url)
        self.shown_url = self.url.render_as_string(hide_password=True)
        self._claims_lock = threading.Lock()  # a driver's heartbeat thread and its loop never lock rows together
        backend = self.url.get_backend_name()
        read_only = read_only and backend == "sqlite" and self.url.database not in (None, "", ":memory:")
        if read_only:
            # SQLite's URI form: the file as it is, read-only and immutable (pysqlite takes it with uri=true)
            self.url = self.url.set(database=f"file:{Path(str(self.url.database)).resolve()}?mode=ro&immutable=1",
                                    query={"uri": "true"})
        elif backend == "sqlite" and self.url.database not in (None, "", ":memory:"):
            Path(self.url.database).parent.mkdir(parents=True, exist_ok=True)
        options: dict[str, Any] = {}
        if backend == "postgresql":
            options = {"pool_pre_ping": True}
            if "connect_timeout" not in self.url.query:  # the URL's own setting wins
                options["connect_args"] = {"connect_timeout": connect_timeout_s}
        try:
            self.engine = create_engine(self.url, **options)
        except (ArgumentError, NoSuchModuleError, ImportError) as exc:
            raise LedgerError(f"--ledger {self.shown_url!r}: cannot use this database ({self._scrub(exc)}); "
                              "expected e.g. sqlite:///path/ledger.sqlite or postgresql://user@host/db") from None
        if backend == "sqlite" and not read_only:
            @event.listens_for(self.engine, "connect")
            def _sqlite_pragmas(connection: DBAPIConnection, _record: ConnectionPoolEntry) -> None:
                cursor = connection.cursor()
                # The busy timeout first: switching a new file to WAL takes a lock that a second driver opening the
                # same ledger at that moment would otherwise meet with an immediate "database is locked".
                cursor.execute("PRAGMA busy_timeout=30000")
                cursor.execute("PRAGMA journal_mode=WAL")
                cursor.execute("PRAGMA synchronous=NORMAL")
                cursor.close()
        try:
            if read_only:
                with self.engine.connect() as connection:  # opens it now, so a bad file fails here in one line
                    connection.execute(text("SELECT 1"))
            else:
                self._create_tables()
        except DBAPIError as exc:
            raise LedgerError(f"cannot open the ledger {self.shown_url}: {self._first_line(exc)}; check that its "
                              "server runs and accepts this URL's host, port, user, password and database, or "
                              "pass another --ledger URL") from None

    def _create_tables(self) -> None:
        """Create missing tables; drivers starting at once on a new database must not race to create them."""
        attempts = 10
        for attempt in range(attempts):
            try:
                with self.engine.begin() as connection:
                    if self.engine.dialect.name == "postgresql":  # held until commit; other drivers wait here
                        connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": SCHEMA_LOCK_KEY})
                    Base.metadata.create_all(connection)
                    _add_missing_columns(connection)
                return
            except DBAPIError as exc:
                # SQLite has no such lock: the loser of the race finds the tables made, or (its read of the schema
                # upgrading to a write while the winner writes) is told "locked" at once, without the busy timeout
                message = str(exc.orig)
                if not ("already exists" in message or "database is locked" in message) or attempt == attempts - 1:
                    raise
                time.sleep(0.05 * (attempt + 1))

    # -- plumbing --------------------------------------------------------------------------------------------
    def _scrub(self, message: Any) -> str:
        shown = str(message)
        return shown.replace(self.url.password, "***") if self.url.password else shown

    def _first_line(self, exc: DBAPIError) -> str:
        lines = str(exc.orig).strip().splitlines() or [type(exc.orig).__name__]
        return self._scrub(lines[0].strip())

    def _transaction(self, work: Callable[[Session], T]) -> T:
        """Run `work(session)` in one transaction; rerun it when it lost a deadlock or its connection."""
        for attempt in range(RETRIES):
            try:
                with Session(self.engine, expire_on_commit=False) as session, session.begin():
                    return work(session)
            except DBAPIError as exc:
                transient = exc.connection_invalidated or getattr(exc.orig, "sqlstate", None) in TRANSIENT_SQLSTATES
                if not transient or attempt == RETRIES - 1:
                    raise LedgerError(f"the ledger {self.shown_url} failed: {self._first_line(exc)}") from None
                time.sleep(0.05 * 2 ** attempt)
        raise AssertionError("unreachable")

    def _now(self, session: Session) -> float:
        """The database's clock where there is a server (so drivers on skewed hosts agree), else this host's."""
        if self.engine.dialect.name == "postgresql":
            return float(session.scalar(text("SELECT extract(epoch FROM clock_timestamp())")))
        return time.time()

    def _insert_missing(self, session: Session, model: type[Base], rows: list[dict[str, Any]]) -> None:
        """Insert rows whose primary key is not there yet; rows another driver inserted first are left alone."""
        if not rows:
            return
        dialect_insert = {"postgresql": postgresql_insert, "sqlite": sqlite_insert}.get(self.engine.dialect.name)
        if dialect_insert is not None:
            session.execute(dialect_insert(model).on_conflict_do_nothing(), rows)  # type: ignore[attr-defined]
            return
        for row in rows:  # any other database: one savepoint per row
            try:
                with session.begin_nested():
                    session.execute(insert(model), [row])
            except IntegrityError:
                pass

    # -- studies ---------------------------------------------------------------------------------------------
    def record_study(self, name: str, spec_text: str, source: str, cells_digest: str) -> None:
        """Record (or re-record) the spec of a study; refuse a different spec under a name the ledger has. Two
        specs are one study when their cells are (`cells_digest`, store.files.cell_ids_digest of the cell ids:
        comments, key order and resources do not count, anything that changes results does)."""
        def work(session: Session) -> None:
            self._insert_missing(session, StudyRecord, [{"name": name, "spec_text": spec_text, "spec_source": source,
                                                         "updated_at": time.time(), "cells_digest": cells_digest}])
            record = session.scalars(select(StudyRecord).where(StudyRecord.name == name).with_for_update()).one()
            recorded = record.cells_digest or _legacy_digest(record)
            if recorded is not None and recorded != cells_digest:
                raise LedgerError(
                    f"study {name!r} is already in the ledger {self.shown_url} with a different spec (recorded "
                    f"from {record.spec_source}); its cells would mix with this spec's: rename the study (the "
                    f"`study:` field of {source}) or pass another --ledger")
            record.spec_text, record.spec_source, record.updated_at = spec_text, source, time.time()
            record.cells_digest = cells_digest

        self._transaction(work)

    def study(self, name: str | None) -> StudyRecord:
        def work(session: Session) -> StudyRecord | None:
            if name is None:
                return session.scalars(select(StudyRecord).order_by(StudyRecord.updated_at.desc())).first()
            return session.get(StudyRecord, name)

        record = self._transaction(work)
        if record is None and name is None:
            raise LedgerError("this ledger records no study yet: run `pgsim run SPEC --store DIR` first")
        if record is None:
            known = ", ".join(self.studies()) or "none"
            raise LedgerError(f"no study named {name!r} in this ledger (studies: {known})")
        return record

    def studies(self) -> list[str]:
        return self._transaction(lambda session: list(
            session.scalars(select(StudyRecord.name).order_by(StudyRecord.updated_at))))

    # -- cells -----------------------------------------------------------------------------------------------
    def ensure_cells(self, cells: list[Cell]) -> dict[str, CellRecord]:
        """Insert missing cells as pending; return every cell's record (detached), keyed by id."""
        # `study` is only a label of no-op cells now: a content cell belongs to every study that expands to it, and
        # the store's study_cells says which. The column stays (non-null, "") so older ledger databases take rows.
        ordered = sorted(cells, key=lambda cell: cell.cell_id)
        rows = [{"cell_id": cell.cell_id, "study": str(cell.identity.get("study", "")), "kind": cell.kind,
                 "status": "pending", "attempts": 0} for cell in ordered]
        ids = [cell.cell_id for cell in ordered]

        def work(session: Session) -> dict[str, CellRecord]:
            records: dict[str, CellRecord] = {}
            for start in range(0, len(rows), CHUNK):
                self._insert_missing(session, CellRecord, rows[start:start + CHUNK])
            for start in range(0, len(ids), CHUNK):
                chunk = ids[start:start + CHUNK]
                records.update({record.cell_id: record for record in
                                session.scalars(select(CellRecord).where(CellRecord.cell_id.in_(chunk)))})
            session.expunge_all()
            return records

        return self._transaction(work)

    def mark_finished(self, results: list[CellResult], driver: str | None = None) -> None:
        """Record results and release this driver's claims on them, in one transaction. A failure never
        overwrites `done`: a driver whose lease lapsed may report late on a cell another driver committed."""
        if not results:
            return
        ordered = sorted(results, key=lambda result: result.cell_id)  # rows locked in one order by every driver

        def work(session: Session) -> None:
            if driver is not None:  # claims before cells, in the order `claim` locks them: no deadlock between drivers
                ids = [result.cell_id for result in ordered]
                for start in range(0, len(ids), CHUNK):
                    session.execute(delete(ClaimRecord).where(ClaimRecord.cell_id.in_(ids[start:start + CHUNK]),
                                                              ClaimRecord.driver == driver))
            done = [{"cell_id": result.cell_id, **result.values()} for result in ordered if result.status == "done"]
            if done:  # one executemany by primary key
                session.execute(update(CellRecord), done)
            for result in ordered:
                if result.status != "done":
                    session.execute(update(CellRecord).where(CellRecord.cell_id == result.cell_id,
                                                             CellRecord.status != "done").values(**result.values()))

        with self._claims_lock:
            self._transaction(work)

    # -- claims ----------------------------------------------------------------------------------------------
    def claim(self, cell_ids: list[str], driver: str, ttl_s: float, limit: int,
              failed_before: dict[str, float | None]) -> Claimed:
        """Claim up to `limit` of these cells for `driver` (in their order) and mark them running.

        A cell is free when nobody claims it, its claim expired, or `driver` holds it already, and it is neither
        done nor failed since this run began (`failed_before`: finished_at of the cells that had failed when it
        began, which this run retries). On PostgreSQL the claim rows are locked with FOR UPDATE SKIP LOCKED, so a
        row another driver is claiming this instant counts as held, not waited for; SQLite has one writer at a
        time, and this transaction's first statement is a write, so it holds that lock throughout.
        """
        cell_ids = list(dict.fromkeys(cell_ids))
        wanted = sorted(cell_ids)

        def work(session: Session) -> Claimed:
            claimed, now = Claimed(), self._now(session)
            rows = {}
            for start in range(0, len(wanted), CHUNK):
                chunk = wanted[start:start + CHUNK]
                self._insert_missing(session, ClaimRecord, [{"cell_id": cell_id, "driver": None,
                                                             "lease_expires_at": 0.0} for cell_id in chunk])
                query = (select(ClaimRecord.cell_id, ClaimRecord.driver, ClaimRecord.lease_expires_at, CellRecord)
                         .join(CellRecord, CellRecord.cell_id == ClaimRecord.cell_id)
                         .where(ClaimRecord.cell_id.in_(chunk))
                         .with_for_update(skip_locked=True, of=ClaimRecord))
                rows.update({row[0]: row for row in session.execute(query)})
            for cell_id in cell_ids:
                self._sort_claim(cell_id, rows.get(cell_id), driver, now, limit, failed_before, claimed)
            finished = sorted(claimed.finished)  # free claim rows of finished cells would only linger
            for start in range(0, len(finished), CHUNK):
                session.execute(delete(ClaimRecord).where(ClaimRecord.cell_id.in_(finished[start:start + CHUNK]),
                                                          ClaimRecord.driver.is_(None)))
            for start in range(0, len(claimed.won), CHUNK):
                chunk = sorted(claimed.won[start:start + CHUNK])
                session.execute(update(ClaimRecord).where(ClaimRecord.cell_id.in_(chunk))
                                .values(driver=driver, lease_expires_at=now + ttl_s))
                session.execute(update(CellRecord).where(CellRecord.cell_id.in_(chunk))
                                .values(status="running", started_at=time.time(), error=None))
            session.expunge_all()
            return claimed

        with self._claims_lock:
            return self._transaction(work)

    @staticmethod
    def _sort_claim(cell_id: str, row: Row[str, str | None, float, CellRecord] | None, driver: str, now: float,
                    limit: int, failed_before: dict[str, float | None], claimed: Claimed) -> None:
        if row is None:  # locked by a driver claiming it right now
            claimed.held.append(cell_id)
            return
        _, holder, expires_at, record = row
        if record.status == "done" or (record.status == "failed" and (
                cell_id not in failed_before or failed_before[cell_id] != record.finished_at)):
            claimed.finished[cell_id] = record
        elif holder not in (None, driver) and expires_at > now:
            claimed.held.append(cell_id)
        elif len(claimed.won) >= limit:
            claimed.spare.append(cell_id)
        else:
            claimed.won.append(cell_id)
            if holder not in (None, driver):
                claimed.taken_over.add(cell_id)

    def renew(self, driver: str, ttl_s: float) -> int:
        """Extend every lease `driver` holds; returns how many it still holds."""
        def work(session: Session) -> int:
            now = self._now(session)
            result = session.execute(update(ClaimRecord).where(ClaimRecord.driver == driver)
                                     .values(lease_expires_at=now + ttl_s))
            held: int = result.rowcount  # type: ignore[attr-defined]
            return held

        with self._claims_lock:
            return self._transaction(work)

    def release(self, driver: str) -> None:
        """Give up every claim `driver` still holds (its cells did not finish), for other drivers to take now."""
        with self._claims_lock:
            self._transaction(lambda session: session.execute(delete(ClaimRecord).where(ClaimRecord.driver == driver)))

    def claims(self) -> dict[str, tuple[str | None, float]]:
        """cell_id -> (driver, lease_expires_at) of every claim row: for `pgsim status` and tests."""
        return self._transaction(lambda session: {cell_id: (driver, expires) for cell_id, driver, expires in
                                                  session.execute(select(ClaimRecord.cell_id, ClaimRecord.driver,
                                                                         ClaimRecord.lease_expires_at))})

    def leased(self) -> set[str]:
        """The cells a driver holds under a lease that has not lapsed (by the database's clock): a run going."""
        def work(session: Session) -> set[str]:
            now = self._now(session)
            rows = session.execute(select(ClaimRecord.cell_id, ClaimRecord.driver, ClaimRecord.lease_expires_at))
            return {cell_id for cell_id, driver, expires in rows if driver is not None and expires > now}
        return self._transaction(work)

    def active_leases(self) -> int:
        """How many cells are leased (`leased`)."""
        return len(self.leased())

    # -- reading ---------------------------------------------------------------------------------------------
    def manifests(self, cell_ids: Iterable[str]) -> dict[str, Manifest]:
        ids = list(cell_ids)

        def work(session: Session) -> dict[str, Manifest]:
            found: dict[str, Manifest] = {}
            for start in range(0, len(ids), CHUNK):
                rows = session.execute(select(CellRecord.cell_id, CellRecord.manifest).where(
                    CellRecord.cell_id.in_(ids[start:start + CHUNK]), CellRecord.manifest.is_not(None)))
                found.update({cell_id: Manifest.model_validate_json(manifest) for cell_id, manifest in rows
                              if manifest is not None})
            return found

        return self._transaction(work)

    def counts(self, cell_ids: Iterable[str] | None = None) -> dict[str, int]:
        """Cells by status: of these cells (a study's), or of the whole ledger."""
        if cell_ids is None:
            query = select(CellRecord.status, func.count()).group_by(CellRecord.status)
            return self._transaction(lambda session: {status: count for status, count in session.execute(query)})
        counts: dict[str, int] = {}
        for row in self.rows(cell_ids):
            counts[row["status"]] = counts.get(row["status"], 0) + 1
        return counts

    def rows(self, cell_ids: Iterable[str] | None = None, status: str | None = None) -> list[dict[str, Any]]:
        """The `cells` rows (LEDGER_COLUMNS) of these cells (a study's; None: every cell), kind then id order."""
        query = select(CellRecord).order_by(CellRecord.kind.desc(), CellRecord.cell_id)
        if status is not None:
            query = query.where(CellRecord.status == status)

        def as_dicts(records: Iterable[CellRecord]) -> list[dict[str, Any]]:
            return [{column: getattr(record, column) for column in LEDGER_COLUMNS} for record in records]

        if cell_ids is None:
            return self._transaction(lambda session: as_dicts(session.scalars(query)))
        ids = sorted(set(cell_ids))

        def work(session: Session) -> list[dict[str, Any]]:
            found = []
            for start in range(0, len(ids), CHUNK):
                found += as_dicts(session.scalars(query.where(CellRecord.cell_id.in_(ids[start:start + CHUNK]))))
            found.sort(key=lambda row: row["cell_id"])  # then a stable sort by kind: the order of `query`
            return sorted(found, key=lambda row: row["kind"], reverse=True)

        return self._transaction(work)

