"""DuckDB over the store: views `episodes`, `train_log`, `cells`, and a read-only query gate.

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

import duckdb
import pyarrow as pa
import pyarrow.dataset as ds

from pgsim.schema.tables import LEDGER_COLUMNS, TABLES
from pgsim.schema.views import (AGGREGATE_VIEWS, empty_view_sql, parquet_view_sql, relation_view_sql,
                                sql_string_literal)
from pgsim.store.files import Store

ALLOWED_STATEMENTS = {duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN}

LEDGER_SCHEMA = pa.schema([
    ("cell_id", pa.string()), ("study", pa.string()), ("kind", pa.string()), ("status", pa.string()),
    ("attempts", pa.int64()), ("error", pa.string()), ("worker", pa.string()), ("started_at", pa.float64()),
    ("finished_at", pa.float64()), ("wall_s", pa.float64()),
])


class QueryRefused(ValueError):
    """A statement `pgsim query` will not run: it writes, attaches, loads, copies or reads outside the store."""


def connect(store: Store, ledger_rows: list[dict] | None = None, *,
            aggregate_views: bool = True) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB with the store's views; file access is then locked to the store directory.

    `aggregate_views=False` leaves out the per-seed aggregate views (schema/views.py): creating each one binds
    the Parquet dataset again, which costs seconds on a store of thousands of parts, and `pgsim tables`
    materializes the same SELECTs into temp tables instead.
    """
    con = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                             "autoload_known_extensions": False})
    # Every statement over a view binds the Parquet dataset anew, and union_by_name reads each part's footer to do
    # it; the cache keeps the footers (checked against each file's modification time) for the connection.
    con.execute("SET parquet_metadata_cache = true")
    for name, (schema, _) in TABLES.items():
        if store.paths.is_local:
            has_parts = bool(store.list_files(store.paths.join(name)))
            sql = parquet_view_sql(name, store.paths.table_glob(name), schema) if has_parts else None
        else:
            dataset = parts_dataset(store, name)
            if dataset is not None:
                con.register(f"_{name}_parts", dataset)
            sql = relation_view_sql(name, f"_{name}_parts", schema) if dataset is not None else None
        con.execute(sql or empty_view_sql(name, schema))
    for sql in AGGREGATE_VIEWS.values() if aggregate_views else ():
        con.execute(sql)
    rows = [{key: row.get(key) for key in LEDGER_COLUMNS} for row in (ledger_rows or [])]
    con.register("_ledger", pa.Table.from_pylist(rows, schema=LEDGER_SCHEMA))
    con.execute("CREATE OR REPLACE VIEW cells AS SELECT * FROM _ledger")
    if store.paths.is_local:
        con.execute(f"SET allowed_directories = [{sql_string_literal(store.paths.root + '/')}]")
    # An S3 store's rows come through registered Arrow datasets, so DuckDB needs no file at all there.
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def parts_dataset(store: Store, table: str) -> ds.Dataset | None:
    """The committed parts of `table` as one Arrow dataset over the store's filesystem; None when it has none.

    Each part's partition values come from its hive folders (`study=S/task=T/...`, raw as the writer names them)
    and its size from the listing, so building the dataset opens no file, and reading one costs no HEAD request
    (on S3: a footer GET and a data GET per part). A file outside the table's partition layout is left out.
    """
    schema, partition_keys = TABLES[table]
    folder = store.table_folder(table)
    file_format = ds.ParquetFileFormat()
    fragments = []
    for part in store.table_parts(table):
        expression = partition_expression(part.path[len(folder) + 1:], schema, partition_keys)
        if expression is not None:
            fragments.append(file_format.make_fragment(part.path, store.fs, expression, file_size=part.size))
    if not fragments:
        return None
    return ds.FileSystemDataset(fragments, schema=schema, format=file_format, filesystem=store.fs)


def partition_expression(relative_path: str, schema: pa.Schema,
                         partition_keys: tuple[str, ...]) -> ds.Expression | None:
    """`study=s/task=t/part-x.parquet` -> (study == 's') & (task == 't'); None unless the folders are exactly the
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
