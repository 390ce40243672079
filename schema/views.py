"""SQL of the DuckDB views over the store: small pure builders, tested by exact string comparison."""

from __future__ import annotations

import pyarrow as pa

_DUCKDB_TYPES = {pa.string(): "VARCHAR", pa.float64(): "DOUBLE", pa.int64(): "BIGINT", pa.bool_(): "BOOLEAN",
                 pa.binary(): "BLOB"}


def sql_string_literal(text: str) -> str:
    """A SQL string literal; DuckDB takes no bound parameters in CREATE VIEW, so quotes are doubled here."""
    return "'" + text.replace("'", "''") + "'"


def column_list(schema: pa.Schema) -> str:
    return ", ".join(f'"{field.name}"' for field in schema)


def parquet_view_sql(view: str, glob: str, schema: pa.Schema) -> str:
    """A view over a hive-partitioned Parquet dataset, columns in schema order and types."""
    columns = ", ".join(f'CAST("{f.name}" AS {_DUCKDB_TYPES[f.type]}) AS "{f.name}"' for f in schema)
    return (f"CREATE OR REPLACE VIEW {view} AS SELECT {columns} FROM read_parquet({sql_string_literal(glob)}, "
            f"hive_partitioning = true, hive_types_autocast = false, union_by_name = true)")


def empty_view_sql(view: str, schema: pa.Schema) -> str:
    """The same columns with no rows, for a table no cell has written yet."""
    columns = ", ".join(f'CAST(NULL AS {_DUCKDB_TYPES[f.type]}) AS "{f.name}"' for f in schema)
    return f"CREATE OR REPLACE VIEW {view} AS SELECT {columns} WHERE false"


# Per-seed aggregates the tables use, as views a user's own `pgsim query` can use too.
AGGREGATE_VIEWS = {
    "variant_success": """
CREATE OR REPLACE VIEW variant_success AS
SELECT study, task, method, seed, budget, train_cell_id, family, variant,
       count(*) AS episodes,
       avg(success_once::DOUBLE) AS success,
       avg(stable_success::DOUBLE) AS stable_success
FROM episodes
GROUP BY study, task, method, seed, budget, train_cell_id, family, variant""",
    "seed_summary": """
CREATE OR REPLACE VIEW seed_summary AS
SELECT study, task, method, seed, budget, train_cell_id,
       max(success) FILTER (WHERE family = 'nominal') AS source,
       avg(success) FILTER (WHERE family = 'action_shift') AS shift_avg,
       min(success) FILTER (WHERE family = 'action_shift') AS worst_shift,
       count(*) FILTER (WHERE family = 'action_shift') AS shift_variants
FROM variant_success
GROUP BY study, task, method, seed, budget, train_cell_id""",
}
