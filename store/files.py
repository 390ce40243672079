"""Atomic writes through pyarrow.fs: Parquet parts, content-addressed artifacts, manifests, attempt records, and
the studies: which cells each study has (study_cells parts) and the store's format marker.

Every write goes to a temporary name beside its target and is then renamed, so a reader (DuckDB, a resuming
driver) sees either the whole file or none of it. Part and manifest names derive from the cell id, so a retried
cell replaces its own output instead of adding a second copy. No part names a study: a cell is shared by every
study that expands to it, and `record_study` writes the selection the readers go by.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import uuid
from collections.abc import Iterable
from typing import Any, Protocol
from urllib.parse import urlsplit

import pyarrow as pa
import pyarrow.parquet as pq
from pyarrow import fs as pafs

from pgsim.errors import StoreError
from pgsim.schema.cell_models import Manifest, manifest_json
from pgsim.schema.registry import WORKER_SEMANTICS_VERSION
from pgsim.schema.tables import STORED_TABLES
from pgsim.store.paths import CREDENTIALS_HINT, OPTIONS_HINT, STORE_FORMAT, StorePaths

AWS_ERROR = re.compile(r"AWS Error (\w+)")
DENIED = ("ACCESS_DENIED", "INVALID_ACCESS_KEY_ID", "SIGNATURE_DOES_NOT_MATCH", "EXPIRED_TOKEN", "INVALID_TOKEN")


class ArtifactError(StoreError):
    """An artifact that is missing or whose bytes no longer match its digest."""


class ArtifactMissing(ArtifactError):
    """An artifact the store does not hold (removed by `pgsim prune`, or lost), as against one that changed."""


def resolve_study(store: Store, requested: str | None, *, flag: str = "--study") -> str | None:
    """The study a reader shows: `requested` if given (it must be one the store records), else the store's only
    study; None when the store records none yet. Several and none requested is a one-line StoreError naming the
    fix as the caller spells it (`flag`: "--study" for the CLI, "study=" for pgsim.open_store)."""
    studies = store.studies()
    option = "--study " if flag == "--study" else flag
    if requested is not None:
        if requested not in studies:
            held = f"it holds {', '.join(studies)}" if studies else "it holds no study yet"
            raise StoreError(f"{option}{requested!r}: store {store.paths.root} has no study of that name; {held}")
        return requested
    if len(studies) > 1:
        fix = "pass --study NAME" if flag == "--study" else f"open_store(uri, {flag}NAME)"
        raise StoreError(f"store {store.paths.root} holds several studies ({', '.join(studies)}): {fix}")
    return studies[0] if studies else None


def partition_value(path: str, key: str) -> str | None:
    """The value of a hive partition folder `key=value` in a part's path."""
    for folder in path.split("/")[:-1]:
        if folder.startswith(f"{key}="):
            return folder[len(key) + 1:]
    return None


class StudyCell(Protocol):
    """What a study records of each of its cells (a schema.cells.Cell is one)."""

    @property
    def cell_id(self) -> str: ...

    @property
    def kind(self) -> str: ...


# Top-level folders that hold cells' output: a store with any of them but no format marker predates the marker.
CELL_FOLDERS = ("manifests", *STORED_TABLES)


class Store:
    def __init__(self, root: str):
        self.paths = StorePaths.at(root)
        try:
            self.fs, self._base = self.paths.filesystem()
        except (OSError, pa.ArrowInvalid) as exc:
            raise StoreError(f"store {self.paths.root}: {str(exc).splitlines()[0]}") from None

    # -- low level -------------------------------------------------------------------------------------------
    def _inner(self, path: str) -> str:
        """Path as the filesystem object wants it (URIs lose their scheme)."""
        if self.paths.is_local:
            return path
        return self._base + path[len(self.paths.root):]

    def write_bytes(self, path: str, data: bytes) -> None:
        """Write under a temporary name (never *.parquet or *.json), then move it into place.

        On S3 the temporary object appears only once its upload completed (a killed upload leaves an unfinished
        multipart upload, which no listing shows), and the move is a server-side copy, so readers, which list
        *.parquet parts and manifests only, see the whole object or nothing. S3 has no directories to create.
        """
        inner = self._inner(path)
        if self.paths.is_local:
            self.fs.create_dir(inner.rsplit("/", 1)[0], recursive=True)
        temporary = f"{inner}.tmp-{uuid.uuid4().hex}"
        with self.fs.open_output_stream(temporary) as stream:
            stream.write(data)
        self.fs.move(temporary, inner)

    def read_bytes(self, path: str) -> bytes:
        with self.fs.open_input_stream(self._inner(path)) as stream:
            data: bytes = stream.read()
            return data

    def _open(self, inner_path: str) -> io.BytesIO:
        """A file listed by list_files / table_parts (a path as the filesystem wants it), read into memory."""
        with self.fs.open_input_stream(inner_path) as stream:
            return io.BytesIO(stream.read())

    def exists(self, path: str) -> bool:
        found: bool = self.fs.get_file_info(self._inner(path)).type != pafs.FileType.NotFound
        return found

    def list_files(self, folder: str) -> list[str]:
        selector = pafs.FileSelector(self._inner(folder), recursive=True, allow_not_found=True)
        return sorted(info.path for info in self.fs.get_file_info(selector) if info.type == pafs.FileType.File)

    def table_parts(self, table: str) -> list[pafs.FileInfo]:
        """The committed Parquet parts of a table, with their sizes (paths as the filesystem wants them), from one
        listing: temporaries (`*.parquet.tmp-*`) and folder markers excluded."""
        selector = pafs.FileSelector(self._inner(self.paths.join(table)), recursive=True, allow_not_found=True)
        parts = [info for info in self.fs.get_file_info(selector)
                 if info.type == pafs.FileType.File and info.path.endswith(".parquet")]
        return sorted(parts, key=lambda info: info.path)

    def table_files(self, table: str) -> list[str]:
        return [info.path for info in self.table_parts(table)]

    def committed_cell_ids(self) -> set[str]:
        """Ids of the cells whose manifest exists (committed cells), from one listing of the manifests folder."""
        names = (path.rsplit("/", 1)[-1] for path in self.list_files(self.paths.join("manifests")))
        return {name[: -len(".json")] for name in names if name.endswith(".json")}

    def parts_by_partition(self, table: str, key: str) -> dict[str, list[str]]:
        """A table's committed parts grouped by the value of one hive partition key (e.g. task), each group in
        listing (cell id) order; parts without the key are left out."""
        grouped: dict[str, list[str]] = {}
        for info in self.table_parts(table):
            value = partition_value(info.path, key)
            if value is not None:
                grouped.setdefault(value, []).append(info.path)
        return grouped

    def read_column(self, path: str, column: str) -> list[Any]:
        """One column of one part (a path as table_parts gives it), read on the calling thread with no I/O pool
        (see tests/conftest.py read_part) and without pyarrow.dataset, whose import pulls in pandas (~0.5 s on
        every `pgsim` command)."""
        with self.fs.open_input_file(path) as source:
            table = pq.ParquetFile(source).read(columns=[column], use_threads=False)
            values: list[Any] = table.column(column).to_pylist()
            return values

    def table_folder(self, table: str) -> str:
        """The folder of a table, as the filesystem wants it (the base of its hive partitions)."""
        return self._inner(self.paths.join(table))

    # -- access ----------------------------------------------------------------------------------------------
    def check_access(self, write: bool = False) -> None:
        """Raise a one-line StoreError unless this store can be listed (and written, with `write`).

        The CLI calls it before any cell runs, so a bucket that does not exist or denies access is one clear
        error instead of a grid of failed cells. On S3 it asks for the bucket, lists the prefix and, with `write`,
        puts and deletes a probe object (not *.parquet / *.json, so no reader ever sees it).
        """
        if self.paths.is_local:
            check_local_access(self.paths.root, write)
            return
        try:
            bucket = self.fs.get_file_info(self.paths.bucket)
            if bucket.type == pafs.FileType.NotFound:
                raise StoreError(f"store {self.paths.root}: bucket {self.paths.bucket!r} does not exist at "
                                 f"{s3_endpoint()}; create it, or fix --store or {OPTIONS_HINT}")
            self.fs.get_file_info(pafs.FileSelector(self._base, recursive=False, allow_not_found=True))
            if write:
                probe = f"{self._base}/.pgsim-access-probe-{uuid.uuid4().hex}"
                with self.fs.open_output_stream(probe) as stream:
                    stream.write(b"probe")
                self.fs.delete_file(probe)
        except OSError as exc:
            raise access_error(self.paths, exc, write) from None

    def is_empty(self) -> bool:
        """True when nothing is stored under the root yet (a fresh prefix, or a missing/empty directory)."""
        selector = pafs.FileSelector(self._base, recursive=False, allow_not_found=True)
        return not self.fs.get_file_info(selector)

    # -- tables ----------------------------------------------------------------------------------------------
    def write_part(self, table_name: str, rows: list[dict[str, Any]], cell_id: str) -> str:
        """Write one cell's rows of `table_name` as one Parquet part; returns the part's path."""
        schema, partition_keys = STORED_TABLES[table_name]
        if not rows:
            raise ValueError(f"cell {cell_id} produced no {table_name} rows")
        partitions = {key: str(rows[0][key]) for key in partition_keys}
        for row in rows:
            for key in partition_keys:
                if str(row[key]) != partitions[key]:
                    raise ValueError(f"cell {cell_id}: rows span several {key} partitions")
        table = pa.Table.from_pylist(rows, schema=schema).drop_columns(list(partition_keys))
        buffer = io.BytesIO()
        pq.write_table(table, buffer, compression="zstd", **part_encodings(table.schema))
        path = self.paths.part(table_name, partitions, cell_id)
        self.write_bytes(path, buffer.getvalue())
        return path

    # -- format ----------------------------------------------------------------------------------------------
    def check_format(self) -> None:
        """Refuse (one-line StoreError) a store written by a pgsim before the shared cell pool: its cells were
        hashed with their study name and its rows carry it, so new rows must not land beside them. A store with
        no cell output yet (new, or only a ledger) is fine; a marker of a newer format is refused too."""
        marker = self.paths.format_marker
        if self.exists(marker):
            written = json.loads(self.read_bytes(marker)).get("format")
            if written == STORE_FORMAT:
                return
            if isinstance(written, int) and written > STORE_FORMAT:
                raise StoreError(f"store {self.paths.root} has format {written}, newer than this pgsim reads "
                                 f"({STORE_FORMAT}); upgrade pgsim")
        elif not self._holds_cell_output():
            return
        raise StoreError(f"store {self.paths.root} was written by an older pgsim (cells hashed with their study name, "
                         "before the shared cell pool): its rows cannot be mixed with new ones; run into a new --store")

    def _holds_cell_output(self) -> bool:
        selector = pafs.FileSelector(self._base, recursive=False, allow_not_found=True)
        names = {info.path.rstrip("/").rsplit("/", 1)[-1] for info in self.fs.get_file_info(selector)}
        return bool(names & set(CELL_FOLDERS))

    def mark_format(self) -> None:
        """Write the format marker unless it is there (before any study's cells are recorded)."""
        if not self.exists(self.paths.format_marker):
            self.write_bytes(self.paths.format_marker, json.dumps({"format": STORE_FORMAT}).encode())

    # -- studies ---------------------------------------------------------------------------------------------
    def check_study(self, name: str, source: str, cells: Iterable[StudyCell]) -> set[str] | None:
        """Refuse (one-line StoreError) a study name this store holds with other cells; returns the ids it holds
        (None when the name is new). Reads only, so a driver checks the store before the ledger records anything."""
        self.check_format()
        ids = {cell.cell_id for cell in cells}
        recorded = self.study_cell_ids(name)
        if recorded and recorded != ids:
            before = self.study_source(name) or "a spec whose source was not recorded"
            raise StoreError(f"study {name!r} is already in store {self.paths.root} with other cells (recorded from "
                             f"{before}; {source} has {len(ids)} cells, {len(ids & recorded)} of them shared): "
                             f"rename the study (the `study:` field of {source}) or use another --store")
        return recorded or None

    def record_study(self, name: str, spec_text: str, source: str, cells: Iterable[StudyCell]) -> None:
        """Record a study before its cells run: its spec (studies/<name>.yaml, with its source path beside it in
        studies/<name>.json) and its study_cells part (every expanded cell), which the views select by.

        Re-recording the same cells is a no-op apart from the spec text and source (comments, resources). A name
        this store already holds with other cells is refused (check_study): the views would mix two selections
        under one name.
        """
        cells = list(cells)
        recorded = self.check_study(name, source, cells)
        self.mark_format()
        if recorded is None:
            self.add_study_cells(name, cells)
        ids = [cell.cell_id for cell in cells]
        self.write_bytes(self.paths.study_spec(name), spec_text.encode())
        self.write_bytes(self.paths.study_record(name), json.dumps({
            "source": source, "cells": len(set(ids)), "digest": cell_ids_digest(ids),
            "worker_semantics_version": WORKER_SEMANTICS_VERSION}).encode())

    def add_study_cells(self, name: str, cells: Iterable[StudyCell]) -> str:
        """Add cells to study `name`'s selection with no check (synthetic and hand-built stores; record_study
        checks first): one study_cells part named by the digest of its ids, so the same cells replace their part."""
        rows = sorted(({"study": name, "cell_id": cell.cell_id, "kind": cell.kind} for cell in cells),
                      key=lambda row: row["cell_id"])
        if not rows:
            raise ValueError(f"study {name!r} has no cells")
        self.mark_format()
        return self.write_part("study_cells", rows, cell_ids_digest(row["cell_id"] for row in rows))

    def studies(self) -> list[str]:
        """The studies whose cells this store records, sorted."""
        folder = self.table_folder("study_cells")
        names = set()
        for part in self.table_parts("study_cells"):
            first = part.path[len(folder) + 1:].split("/", 1)[0]
            if first.startswith("study="):
                names.add(first[len("study="):])
        return sorted(names)

    def study_cells(self, name: str) -> dict[str, str]:
        """cell_id -> kind of every cell study `name` records (empty when the store has no such study)."""
        cells: dict[str, str] = {}
        for part in self.list_files(self.paths.study_cells(name)):
            if part.endswith(".parquet"):
                table = pq.read_table(self._open(part), partitioning=None, use_threads=False, pre_buffer=False)
                cells.update(zip(table.column("cell_id").to_pylist(), table.column("kind").to_pylist()))
        return cells

    def study_cell_ids(self, name: str) -> set[str]:
        return set(self.study_cells(name))

    def _study_record(self, name: str) -> dict[str, Any]:
        """studies/<name>.json as record_study wrote it ({} when the store has none)."""
        path = self.paths.study_record(name)
        return json.loads(self.read_bytes(path)) if self.exists(path) else {}

    def study_source(self, name: str) -> str | None:
        """The path of the spec study `name` was last recorded from, if the store has it."""
        return self._study_record(name).get("source")

    def study_semantics(self, name: str) -> int | None:
        """The WORKER_SEMANTICS_VERSION of the pgsim that last recorded study `name` (None: not recorded, a record
        from before the field existed)."""
        return self._study_record(name).get("worker_semantics_version")

    def semantics_note(self, name: str) -> str | None:
        """One line for a reader when study `name` was recorded by a pgsim of other worker semantics (its rows are
        read as stored; this pgsim would compute other cells for its spec); None when they agree or it is unknown."""
        version = self.study_semantics(name)
        if version is None or version == WORKER_SEMANTICS_VERSION:
            return None
        return (f"study {name!r} in store {self.paths.root} was recorded by a pgsim of worker semantics v{version}; "
                f"this pgsim is v{WORKER_SEMANTICS_VERSION}: its rows are read as stored, but running its spec here "
                "would compute other cells (docs/usage.md, \"Studies share cells\")")

    def study_spec(self, name: str) -> tuple[str, str] | None:
        """(spec text, source path) study `name` was last recorded with, or None."""
        path = self.paths.study_spec(name)
        if not self.exists(path):
            return None
        return self.read_bytes(path).decode(), self.study_source(name) or path

    def study_spec_data(self, name: str) -> dict[str, Any] | None:
        """The mapping study `name` was last recorded with, parsed as plain YAML and not validated again (a reader
        need not have the files a spec names, e.g. CLIP weights, to read its settings); None without one."""
        import yaml

        recorded = self.study_spec(name)
        try:
            data = yaml.safe_load(recorded[0]) if recorded else None
        except yaml.YAMLError:  # record_study keeps only specs that parsed; nothing to read from another
            return None
        return data if isinstance(data, dict) else None

    # -- artifacts -------------------------------------------------------------------------------------------
    def put_artifact(self, data: bytes) -> str:
        digest = hashlib.sha256(data).hexdigest()
        path = self.paths.artifact(digest)
        if not self.exists(path):
            self.write_bytes(path, data)
        return digest

    def get_artifact(self, digest: str) -> bytes:
        """The artifact's bytes, checked against their digest: a changed or missing object is an ArtifactError."""
        try:
            data = self.read_bytes(self.paths.artifact(digest))
        except FileNotFoundError:
            raise ArtifactMissing(f"artifact sha256 {digest} is missing from {self.paths.root}") from None
        if hashlib.sha256(data).hexdigest() != digest:
            raise ArtifactError(f"artifact sha256 {digest} in {self.paths.root} is corrupt: its content hash "
                                f"differs ({hashlib.sha256(data).hexdigest()[:12]}...)")
        return data

    # -- manifests and attempts ------------------------------------------------------------------------------
    def write_manifest(self, manifest: Manifest) -> None:
        """Commit a cell: its manifest, written last (only the fields it was given: a manifest's JSON is what it
        says, nothing filled in)."""
        self.write_bytes(self.paths.manifest(manifest.cell_id), manifest_json(manifest).encode())

    def manifests(self) -> list[Manifest]:
        """Every committed cell's manifest, in cell-id order (one listing, then one read each)."""
        return [manifest for cell_id in sorted(self.committed_cell_ids())
                if (manifest := self.read_manifest(cell_id)) is not None]

    def artifact_size(self, digest: str) -> int | None:
        """The stored size of an artifact in bytes; None when the store does not hold it."""
        info = self.fs.get_file_info(self._inner(self.paths.artifact(digest)))
        return None if info.type == pafs.FileType.NotFound else int(info.size or 0)

    def delete_artifact(self, digest: str) -> None:
        """Remove an artifact (pgsim prune: only ones that can be recomputed); an absent one is left as it is."""
        path = self.paths.artifact(digest)
        if self.exists(path):
            self.fs.delete_file(self._inner(path))

    def read_manifest(self, cell_id: str) -> Manifest | None:
        path = self.paths.manifest(cell_id)
        if not self.exists(path):
            return None
        return Manifest.model_validate_json(self.read_bytes(path))

    def record_attempt(self, cell_id: str, record: dict[str, Any]) -> str:
        attempt = uuid.uuid4().hex
        self.write_bytes(f"{self.paths.attempts(cell_id)}/{attempt}.json", json.dumps(record).encode())
        return attempt

    def attempts(self, cell_id: str) -> list[dict[str, Any]]:
        records = []
        for path in self.list_files(self.paths.attempts(cell_id)):
            if path.endswith(".json"):
                with self.fs.open_input_stream(path) as stream:
                    records.append(json.loads(stream.read()))
        return sorted(records, key=lambda record: record.get("started_at", 0))


def cell_ids_digest(cell_ids: Iterable[str]) -> str:
    """A short digest of a set of cell ids (order and repeats do not count)."""
    return hashlib.sha256("\n".join(sorted(set(cell_ids))).encode()).hexdigest()[:20]


# -- access errors -------------------------------------------------------------------------------------------------
def s3_endpoint() -> str:
    """The S3 endpoint clients here use, for error messages (scheme, host and port only)."""
    url = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if not url:
        return "AWS S3"
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.hostname}" + (f":{parts.port}" if parts.port else "")


def access_error(paths: StorePaths, exc: OSError, write: bool) -> StoreError:
    """One line for an S3 failure: denied, unreachable or else; AWS messages carry no secret, but only their
    error code and first clause are kept."""
    message = str(exc)
    found = AWS_ERROR.search(message)
    code = found.group(1) if found else ""
    if code in DENIED:
        need = "read and write" if write else "read"
        return StoreError(f"store {paths.root}: access denied by {s3_endpoint()} ({code}); give this machine "
                          f"credentials that may {need} s3://{paths.bucket} in {CREDENTIALS_HINT}")
    if code == "NETWORK_CONNECTION" or "curlCode" in message:
        return StoreError(f"store {paths.root}: cannot reach {s3_endpoint()}; check the network and {OPTIONS_HINT}")
    first = message.splitlines()[0].split(";")[0] if message else type(exc).__name__
    return StoreError(f"store {paths.root}: {first}")


def part_encodings(schema: pa.Schema) -> dict[str, Any]:
    """Parquet encodings of a part: floating-point columns (and the elements of float lists, the embeddings'
    vectors) byte-stream-split, which zstd then compresses far better than dictionary pages of floats (embeddings
    ~37% smaller, episodes ~12%); every other column dictionary-encoded, as pyarrow does by default. Only bytes
    change: the rows read back the same, and no digest covers a part's bytes."""
    split, dictionary = {}, []
    for field in schema:
        if pa.types.is_floating(field.type):
            split[field.name] = "BYTE_STREAM_SPLIT"
        elif pa.types.is_list(field.type) and pa.types.is_floating(field.type.value_type):
            split[f"{field.name}.list.element"] = "BYTE_STREAM_SPLIT"
        else:
            dictionary.append(field.name)
    return {"use_dictionary": dictionary, "column_encoding": split} if split else {}


def check_local_access(root: str, write: bool) -> None:
    if os.path.exists(root) and not os.path.isdir(root):
        raise StoreError(f"store {root!r} is a file, not a directory")
    if write:
        try:
            os.makedirs(root, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"store {root!r} cannot be created ({exc.strerror}); choose a writable folder") from None
        if not os.access(root, os.W_OK | os.X_OK):
            raise StoreError(f"store {root!r} is not writable; choose a writable folder")
