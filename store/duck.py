"""DuckDB over the store: views `episodes`, `train_log`, `frames`, `trajectories`, `embeddings`, `visual_costs`,
`manifolds`, `study_cells`, `cells`, the per-seed aggregates, and a read-only query gate.

Stored rows name no study; every public view puts `study` first and shows the selected study's cells only
(schema/views.py, `study_selection_sql`). `store.files.resolve_study` is the one rule every reader uses to pick
the study. A study with an audit section sees `episodes.visual_cost` from its primary encoder's `visual_costs` rows.

Workers never write DuckDB; it only reads the Parquet parts they committed. The `cells` view comes from the
ledger (any SQLAlchemy URL), loaded into an in-memory Arrow table, so no DuckDB extension is needed.

A local store is read by DuckDB's own `read_parquet` over a glob. An S3 store is read through Arrow datasets over
the store's own pyarrow S3FileSystem, registered with the connection: DuckDB's httpfs extension cannot be
installed here (and would need credentials of its own), while Arrow's filesystem already reads the standard AWS
environment/config the writers use, streams in C++ with projection and partition pushdown, and needs no
extension. The dataset is built from one listing of committed `*.parquet` parts (a part still uploading is
either an unfinished multipart upload or a temporary name, never listed), with the table's schema from
schema/tables.py and the hive partition values taken from each part's path, so no part is opened to build it.
DuckDB itself then touches no file at all, and file access is locked the same way for both kinds of store.
"""

from __future__ import annotations

from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.dataset as ds
from pyarrow import fs as pafs

from pgsim.errors import StoreError
from pgsim.schema.audit_spec import AuditConfig
from pgsim.schema.tables import ADDED_COLUMNS, LEDGER_COLUMNS, STORED_TABLES, TABLES, view_schema
from pgsim.schema.views import (
    AGGREGATE_VIEWS,
    empty_view_sql,
    parquet_view_sql,
    relation_view_sql,
    sql_string_literal,
    stored_view_name,
    study_selection_sql,
    visual_cost_view_sql,
)
from pgsim.store.files import Store

ALLOWED_STATEMENTS = {duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN}
AUDITED_EPISODES = "_episodes_selected"  # the study's episodes before the audit's visual_cost is joined in

LEDGER_SCHEMA = pa.schema([
    ("cell_id", pa.string()), ("study", pa.string()), ("kind", pa.string()), ("status", pa.string()),
    ("attempts", pa.int64()), ("error", pa.string()), ("worker", pa.string()), ("started_at", pa.float64()),
    ("finished_at", pa.float64()), ("wall_s", pa.float64()),
])


class QueryRefused(StoreError):
    """A statement `pgsim query` will not run: it writes, attaches, loads, copies or reads outside the store."""


def connect(store: Store, ledger_rows: list[dict[str, Any]] | None = None, *, study: str | None = None,
            aggregate_views: bool = True) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB with the store's views; file access is then locked to the store directory.

    `study` selects whose cells the views show (resolve_study picks it for the CLI); None shows every study's,
    one row per (study, row), each study's rows apart by the `study` column. `study_cells` always holds every
    study. `aggregate_views=False` leaves out the per-seed aggregate views (schema/views.py): creating each one
    binds the Parquet dataset again, which costs seconds on a store of thousands of parts, and `pgsim tables`
    materializes the same SELECTs into temp tables instead.
    """
    con = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                             "autoload_known_extensions": False})
    # Every statement over a view binds the Parquet dataset anew, and union_by_name reads each part's footer to do
    # it; the cache keeps the footers (checked against each file's modification time) for the connection.
    con.execute("SET parquet_metadata_cache = true")
    con.execute(stored_view_sql(con, store, "study_cells", "study_cells", store.table_parts("study_cells")))
    selected = None if study is None else set(store.study_cells(study))
    primary = primary_encoders(store, study)
    for name in TABLES:
        parts = store.table_parts(name)
        con.execute(stored_view_sql(con, store, name, stored_view_name(name), parts))
        # Each part is named by its cell's id (the commit protocol), so when every part is a cell of the study (a
        # store of one study, or a study that covers the others) the rows need no join: a 1M-row scan is ~30% faster.
        whole = selected is not None and all(part_cell_id(part.path) in selected for part in parts)
        public = AUDITED_EPISODES if name == "episodes" and primary else name
        con.execute(study_selection_sql(public, stored_view_name(name), view_schema(name).names, study,
                                        filtered=not whole))
    if primary:  # episodes.visual_cost is the audit's: a join on the visual_costs view, defined in the loop above
        con.execute(visual_cost_view_sql("episodes", AUDITED_EPISODES, view_schema("episodes").names, primary))
    for sql in AGGREGATE_VIEWS.values() if aggregate_views else ():
        con.execute(sql)
    rows = [{key: row.get(key) for key in LEDGER_COLUMNS} for row in (ledger_rows or [])]
    con.register("_ledger", pa.Table.from_pylist(rows, schema=LEDGER_SCHEMA))
    con.execute(study_selection_sql("cells", "_ledger", LEDGER_SCHEMA.names, study))
    if store.paths.is_local:
        con.execute(f"SET allowed_directories = [{sql_string_literal(store.paths.root + '/')}]")
    # An S3 store's rows come through registered Arrow datasets, so DuckDB needs no file at all there.
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def primary_encoders(store: Store, study: str | None) -> dict[str, str]:
    """Study -> the encoder whose cost fills its episodes.visual_cost (its stored spec's audit.encoder), for the
    selected study (None: every study) when its spec has an audit section. The spec is read as plain YAML, not
    validated again: a reader need not have the files a spec names (the CLIP weights) to read the costs."""
    names = store.studies() if study is None else [study]
    default = AuditConfig.model_fields["encoder"].default
    encoders = {}
    for name in names:
        data = store.study_spec_data(name)
        audit = data.get("audit") if data else None
        if isinstance(audit, dict):
            encoders[name] = str(audit.get("encoder", default))
    return encoders


def part_cell_id(path: str) -> str | None:
    """`.../part-<cell_id>.parquet` -> cell_id (None for any other name)."""
    name = path.rsplit("/", 1)[-1]
    return name[len("part-"):-len(".parquet")] if name.startswith("part-") and name.endswith(".parquet") else None


def stored_view_sql(con: duckdb.DuckDBPyConnection, store: Store, table: str, view: str,
                    parts: list[pafs.FileInfo]) -> str:
    """The view `view` over a stored table's parts as written (`parts`: Store.table_parts): DuckDB's read_parquet
    over a local glob, or the S3 parts' Arrow dataset registered as `_<table>_parts`; typed and empty when the
    table has no part yet."""
    schema, added = STORED_TABLES[table][0], ADDED_COLUMNS.get(table)
    if store.paths.is_local:
        return parquet_view_sql(view, store.paths.table_glob(table), schema, added) if parts else empty_view_sql(
            view, schema)
    dataset = parts_dataset(store, table, parts)
    if dataset is None:
        return empty_view_sql(view, schema)
    con.register(f"_{table}_parts", dataset)
    return relation_view_sql(view, f"_{table}_parts", schema, added)


def parts_dataset(store: Store, table: str, parts: list[pafs.FileInfo] | None = None) -> ds.Dataset | None:
    """The committed parts of `table` as one Arrow dataset over the store's filesystem; None when it has none.

    Each part's partition values come from its hive folders (`task=T/family=F/...`, raw as the writer names them)
    and its size from the listing, so building the dataset opens no file, and reading one costs no HEAD request
    (on S3: a footer GET and a data GET per part). A file outside the table's partition layout is left out.
    """
    schema, partition_keys = STORED_TABLES[table]
    folder = store.table_folder(table)
    file_format = ds.ParquetFileFormat()
    fragments = []
    for part in store.table_parts(table) if parts is None else parts:
        expression = partition_expression(part.path[len(folder) + 1:], schema, partition_keys)
        if expression is not None:
            fragments.append(file_format.make_fragment(part.path, store.fs, expression, file_size=part.size))
    if not fragments:
        return None
    return ds.FileSystemDataset(fragments, schema=schema, format=file_format, filesystem=store.fs)


def partition_expression(relative_path: str, schema: pa.Schema,
                         partition_keys: tuple[str, ...]) -> ds.Expression | None:
    """`task=t/family=f/part-x.parquet` -> (task == 't') & (family == 'f'); None unless the folders are exactly the
    table's partition keys in order."""
    folders = relative_path.split("/")[:-1]
    pairs = [folder.split("=", 1) for folder in folders]
    if len(pairs) != len(partition_keys) or any(len(pair) != 2 for pair in pairs):
        return None
    if [key for key, _ in pairs] != list(partition_keys):
        return None
    expression = ds.scalar(True)
    for key, value in pairs:
        expression = expression & (ds.field(key) == pa.scalar(value).cast(schema.field(key).type))
    return expression


def check_read_only(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Refuse anything but SELECT / EXPLAIN statements, with the statement kind in the message."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise QueryRefused(f"cannot parse the query: {str(exc).splitlines()[0]}") from None
    if not statements:
        raise QueryRefused("the query is empty")
    for statement in statements:
        if statement.type not in ALLOWED_STATEMENTS:
            kind = statement.type.name
            raise QueryRefused(f"refused: {kind} statements are not allowed; pgsim query is read-only "
                               "(SELECT, WITH ... SELECT, DESCRIBE, SHOW and EXPLAIN only)")


def run_query(con: duckdb.DuckDBPyConnection, sql: str) -> pa.Table:
    check_read_only(con, sql)
    try:
        return con.sql(sql).to_arrow_table()
    except duckdb.PermissionException as exc:
        raise QueryRefused(f"refused: the query reads files outside the store ({str(exc).splitlines()[0]})") from None
