"""The ledger: one row per cell (status, attempts, error, worker, timings), in any SQLAlchemy database.

Only the driver writes it, in batches, inside transactions. SQLite (the default, inside the store) runs in WAL
mode so `pgsim status` can read while a run writes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from pathlib import Path

from sqlalchemy import create_engine, event, func, select, update
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import Session

from pgsim.schema.cells import Cell
from pgsim.schema.ledger_models import Base, CellRecord, StudyRecord
from pgsim.schema.tables import LEDGER_COLUMNS

CHUNK = 500  # ids per IN (...) clause: well under SQLite's variable limit


class LedgerError(RuntimeError):
    pass


def sqlite_url(path: str | Path) -> URL:
    return URL.create("sqlite", database=str(path))


class Ledger:
    def __init__(self, url: str | URL):
        try:
            self.url = make_url(url) if isinstance(url, str) else url
        except ArgumentError:
            raise LedgerError(f"--ledger {url!r} is not a database URL (expected e.g. sqlite:///path/ledger.sqlite "
                              "or postgresql://user@host/db)") from None
        if self.url.get_backend_name() == "sqlite" and self.url.database not in (None, "", ":memory:"):
            Path(self.url.database).parent.mkdir(parents=True, exist_ok=True)
        try:
            self.engine = create_engine(self.url)
        except (ArgumentError, NoSuchModuleError, ImportError) as exc:
            raise LedgerError(f"--ledger {self.url.render_as_string(hide_password=True)!r}: cannot use this "
                              f"database ({exc}); expected e.g. sqlite:///path/ledger.sqlite") from None
        if self.url.get_backend_name() == "sqlite":
            @event.listens_for(self.engine, "connect")
            def _sqlite_pragmas(connection, _record):
                cursor = connection.cursor()
                cursor.execute("PRAGMA journal_mode=WAL")
                cursor.execute("PRAGMA synchronous=NORMAL")
                cursor.execute("PRAGMA busy_timeout=30000")
                cursor.close()
        try:
            Base.metadata.create_all(self.engine)
        except OperationalError as exc:
            raise LedgerError(f"cannot open the ledger {self.url.render_as_string(hide_password=True)}: "
                              f"{str(exc.orig)}") from None

    # -- studies ---------------------------------------------------------------------------------------------
    def record_study(self, name: str, spec_text: str, source: str) -> None:
        with Session(self.engine) as session, session.begin():
            session.merge(StudyRecord(name=name, spec_text=spec_text, spec_source=source, updated_at=time.time()))

    def study(self, name: str | None) -> StudyRecord:
        with Session(self.engine) as session:
            if name is None:
                record = session.scalars(select(StudyRecord).order_by(StudyRecord.updated_at.desc())).first()
                if record is None:
                    raise LedgerError("this ledger records no study yet: run `pgsim run SPEC --store DIR` first")
            else:
                record = session.get(StudyRecord, name)
                if record is None:
                    known = ", ".join(session.scalars(select(StudyRecord.name))) or "none"
                    raise LedgerError(f"no study named {name!r} in this ledger (studies: {known})")
            session.expunge(record)
            return record

    def studies(self) -> list[str]:
        with Session(self.engine) as session:
            return list(session.scalars(select(StudyRecord.name).order_by(StudyRecord.updated_at)))

    # -- cells -----------------------------------------------------------------------------------------------
    def ensure_cells(self, cells: list[Cell]) -> dict[str, CellRecord]:
        """Insert missing cells as pending; return every cell's record (detached), keyed by id."""
        records: dict[str, CellRecord] = {}
        ids = [cell.cell_id for cell in cells]
        with Session(self.engine, expire_on_commit=False) as session, session.begin():
            for start in range(0, len(ids), CHUNK):
                chunk = ids[start:start + CHUNK]
                for record in session.scalars(select(CellRecord).where(CellRecord.cell_id.in_(chunk))):
                    records[record.cell_id] = record
            missing = [CellRecord(cell_id=cell.cell_id, study=cell.identity.get("study", ""), kind=cell.kind,
                                  status="pending", attempts=0) for cell in cells if cell.cell_id not in records]
            session.add_all(missing)
            records.update({record.cell_id: record for record in missing})
            session.flush()
            session.expunge_all()
        return records

    def mark_running(self, cell_ids: Iterable[str], at: float) -> None:
        ids = list(cell_ids)
        with Session(self.engine) as session, session.begin():
            for start in range(0, len(ids), CHUNK):
                session.execute(update(CellRecord).where(CellRecord.cell_id.in_(ids[start:start + CHUNK]))
                                .values(status="running", started_at=at, error=None))

    def mark_finished(self, results: list[dict]) -> None:
        """results: dicts with cell_id, status ('done' | 'failed'), attempts, error, worker, started_at,
        finished_at, manifest (dict or None)."""
        if not results:
            return
        with Session(self.engine) as session, session.begin():
            for result in results:
                values = {key: result.get(key) for key in ("status", "attempts", "error", "worker", "started_at",
                                                            "finished_at")}
                if result.get("started_at") and result.get("finished_at"):
                    values["wall_s"] = result["finished_at"] - result["started_at"]
                manifest = result.get("manifest")
                values["manifest"] = None if manifest is None else json.dumps(manifest, sort_keys=True)
                session.execute(update(CellRecord).where(CellRecord.cell_id == result["cell_id"]).values(**values))

    def manifests(self, cell_ids: Iterable[str]) -> dict[str, dict]:
        ids = list(cell_ids)
        found: dict[str, dict] = {}
        with Session(self.engine) as session:
            for start in range(0, len(ids), CHUNK):
                rows = session.execute(select(CellRecord.cell_id, CellRecord.manifest).where(
                    CellRecord.cell_id.in_(ids[start:start + CHUNK]), CellRecord.manifest.is_not(None)))
                found.update({cell_id: json.loads(text) for cell_id, text in rows})
        return found

    def counts(self, study: str | None = None) -> dict[str, int]:
        query = select(CellRecord.status, func.count()).group_by(CellRecord.status)
        if study is not None:
            query = query.where(CellRecord.study == study)
        with Session(self.engine) as session:
            return {status: count for status, count in session.execute(query)}

    def rows(self, study: str | None = None, status: str | None = None) -> list[dict]:
        query = select(CellRecord).order_by(CellRecord.kind.desc(), CellRecord.cell_id)
        if study is not None:
            query = query.where(CellRecord.study == study)
        if status is not None:
            query = query.where(CellRecord.status == status)
        with Session(self.engine) as session:
            return [{column: getattr(record, column) for column in LEDGER_COLUMNS}
                    for record in session.scalars(query)]
