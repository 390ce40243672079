"""Atomic writes through pyarrow.fs: Parquet parts, content-addressed artifacts, manifests, attempt records.

Every write goes to a temporary name beside its target and is then renamed, so a reader (DuckDB, a resuming
driver) sees either the whole file or none of it. Part and manifest names derive from the cell id, so a retried
cell replaces its own output instead of adding a second copy.
"""

from __future__ import annotations

import hashlib
import io
import json
import uuid
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
from pyarrow import fs as pafs

from pgsim.schema.tables import TABLES
from pgsim.store.paths import StorePaths


class Store:
    def __init__(self, root: str):
        self.paths = StorePaths.at(root)
        self.fs, _ = self.paths.filesystem()

    # -- low level -------------------------------------------------------------------------------------------
    def _inner(self, path: str) -> str:
        """Path as the filesystem object wants it (URIs lose their scheme)."""
        if self.paths.is_local:
            return path
        return self.paths.filesystem()[1] + path[len(self.paths.root):]

    def write_bytes(self, path: str, data: bytes) -> None:
        inner = self._inner(path)
        self.fs.create_dir(inner.rsplit("/", 1)[0], recursive=True)
        temporary = f"{inner}.tmp-{uuid.uuid4().hex}"
        with self.fs.open_output_stream(temporary) as stream:
            stream.write(data)
        self.fs.move(temporary, inner)

    def read_bytes(self, path: str) -> bytes:
        with self.fs.open_input_stream(self._inner(path)) as stream:
            return stream.read()

    def exists(self, path: str) -> bool:
        return self.fs.get_file_info(self._inner(path)).type != pafs.FileType.NotFound

    def list_files(self, folder: str) -> list[str]:
        selector = pafs.FileSelector(self._inner(folder), recursive=True, allow_not_found=True)
        return sorted(info.path for info in self.fs.get_file_info(selector) if info.type == pafs.FileType.File)

    # -- tables ----------------------------------------------------------------------------------------------
    def write_part(self, table_name: str, rows: list[dict[str, Any]], cell_id: str) -> str:
        """Write one cell's rows of `table_name` as one Parquet part; returns the part's path."""
        schema, partition_keys = TABLES[table_name]
        if not rows:
            raise ValueError(f"cell {cell_id} produced no {table_name} rows")
        partitions = {key: str(rows[0][key]) for key in partition_keys}
        for row in rows:
            for key in partition_keys:
                if str(row[key]) != partitions[key]:
                    raise ValueError(f"cell {cell_id}: rows span several {key} partitions")
        table = pa.Table.from_pylist(rows, schema=schema).drop_columns(list(partition_keys))
        buffer = io.BytesIO()
        pq.write_table(table, buffer, compression="zstd")
        path = self.paths.part(table_name, partitions, cell_id)
        self.write_bytes(path, buffer.getvalue())
        return path

    # -- artifacts -------------------------------------------------------------------------------------------
    def put_artifact(self, data: bytes) -> str:
        digest = hashlib.sha256(data).hexdigest()
        path = self.paths.artifact(digest)
        if not self.exists(path):
            self.write_bytes(path, data)
        return digest

    def get_artifact(self, digest: str) -> bytes:
        data = self.read_bytes(self.paths.artifact(digest))
        if hashlib.sha256(data).hexdigest() != digest:
            raise ValueError(f"artifact {digest} in {self.paths.root} is corrupt: its content hash differs")
        return data

    # -- manifests and attempts ------------------------------------------------------------------------------
    def write_manifest(self, cell_id: str, manifest: dict[str, Any]) -> None:
        self.write_bytes(self.paths.manifest(cell_id), json.dumps(manifest, sort_keys=True).encode())

    def read_manifest(self, cell_id: str) -> dict[str, Any] | None:
        path = self.paths.manifest(cell_id)
        if not self.exists(path):
            return None
        return json.loads(self.read_bytes(path))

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
