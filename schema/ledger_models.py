"""Ledger tables (SQLAlchemy ORM): what the driver knows about each cell, and the specs of the studies it ran."""

from __future__ import annotations

from sqlalchemy import Float, Integer, String, Text
from sqlalchemy.orm import DeclarativeBase, Mapped, deferred, mapped_column

STATES = ("pending", "running", "done", "failed")


class Base(DeclarativeBase):
    pass


class StudyRecord(Base):
    __tablename__ = "studies"

    name: Mapped[str] = mapped_column(String(200), primary_key=True)
    spec_text: Mapped[str] = mapped_column(Text)
    """The YAML a run was given, so `pgsim resume` needs nothing but the store."""
    spec_source: Mapped[str] = mapped_column(Text)
    updated_at: Mapped[float] = mapped_column(Float)
    cells_digest: Mapped[str | None] = deferred(mapped_column(String(64), nullable=True))
    """The digest of the study's cell ids when first recorded (store.files.cell_ids_digest): what makes another
    spec the same study, compared without expanding the recorded spec again. Null in ledgers written before it
    existed; deferred, so a reader of such a ledger on a read-only medium never selects it."""


class CellRecord(Base):
    __tablename__ = "cells"

    cell_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    study: Mapped[str] = mapped_column(String(200), index=True, default="")
    """Only a grouping label of no-op cells (benchmarks, tests); "" for content cells, which belong to every study
    that expands to them (the store's study_cells says which). Kept so ledgers written before still take rows."""
    kind: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), index=True, default="pending")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    """Worker attempts recorded for this cell, Ray's retries of dead workers included."""
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    """host:pid of the attempt that finished (or failed)."""
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    finished_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    manifest: Mapped[str | None] = mapped_column(Text, nullable=True)
    """JSON the worker returned: parts written, checkpoint digests by budget."""


class ClaimRecord(Base):
    """Which driver runs a cell now. A driver runs a cell only while it holds an unexpired claim on it, renews its
    claims by heartbeat while it lives and releases them as it records each cell, so two drivers on one ledger
    never run one cell twice, and the claims of a driver that was killed expire for another to take over. A table
    of its own, so ledgers written before claims existed gain it without touching their `cells` table."""

    __tablename__ = "claims"

    cell_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    driver: Mapped[str | None] = mapped_column(String(200), nullable=True, index=True)
    """host:pid:token of the driver holding the claim; NULL when free."""
    lease_expires_at: Mapped[float] = mapped_column(Float, default=0.0)
    """Seconds since the epoch on the ledger database's clock (PostgreSQL's, so hosts with skewed clocks agree)."""
