"""SQL of the DuckDB views over the store: small pure builders, tested by exact string comparison.

Stored rows name no study (a cell belongs to every study that expands to it), so each public view of a worker
table is two layers: `_<table>_stored`, the parts as written, and `<table>`, which puts `study` first and keeps
the rows of the selected study's cells (a semi-join on cell_id with the small `study_cells` table), or, with no
study selected, joins every study's cells (a cell two studies share appears once under each).
"""

from __future__ import annotations

import pyarrow as pa

_DUCKDB_TYPES = {pa.string(): "VARCHAR", pa.float64(): "DOUBLE", pa.int64(): "BIGINT", pa.bool_(): "BOOLEAN",
                 pa.binary(): "BLOB", pa.list_(pa.float32()): "FLOAT[]"}


def sql_string_literal(text: str) -> str:
    """A SQL string literal; DuckDB takes no bound parameters in CREATE VIEW, so quotes are doubled here."""
    return "'" + text.replace("'", "''") + "'"


def parquet_view_sql(view: str, glob: str, schema: pa.Schema, added: dict[str, str] | None = None) -> str:
    """A view over a hive-partitioned Parquet dataset, columns in schema order and types. `added` (ADDED_COLUMNS of
    the table): columns that parts written before them lack, read there as the expression given; they are there
    even when no part has them (a typed empty relation joins the union by name)."""
    added = added or {}
    columns = ", ".join(_filled(f'CAST("{f.name}" AS {_DUCKDB_TYPES[f.type]})', f.name, added) for f in schema)
    source = (f"read_parquet({sql_string_literal(glob)}, hive_partitioning = true, hive_types_autocast = false, "
              f"union_by_name = true)")
    if added:
        empty = ", ".join(f'CAST(NULL AS {_DUCKDB_TYPES[schema.field(name).type]}) AS "{name}"' for name in added)
        source = f"(SELECT * FROM {source} UNION ALL BY NAME SELECT {empty} WHERE false)"
    return f"CREATE OR REPLACE VIEW {view} AS SELECT {columns} FROM {source}"


def relation_view_sql(view: str, relation: str, schema: pa.Schema, added: dict[str, str] | None = None) -> str:
    """A view over a registered relation that already has the schema (an S3 store's Arrow dataset, which reads a
    column a part lacks as NULL); `added` as in parquet_view_sql."""
    added = added or {}
    columns = ", ".join(_filled(f'"{f.name}"', f.name, added) for f in schema)
    return f"CREATE OR REPLACE VIEW {view} AS SELECT {columns} FROM {relation}"


def _filled(expression: str, name: str, added: dict[str, str]) -> str:
    """`expression AS name`, or its value where a part predates the column: coalesce(expression, fill)."""
    return f'coalesce({expression}, {added[name]}) AS "{name}"' if name in added else f'{expression} AS "{name}"'


def stored_view_name(table: str) -> str:
    """The view of a table's parts as stored (no study column), under its public view."""
    return f"_{table}_stored"


def study_selection_sql(view: str, relation: str, columns: list[str], study: str | None, *,
                        filtered: bool = True) -> str:
    """A view with `columns` of `relation` (keyed by cell_id), its `study` column filled from study_cells.

    With a study: only that study's cells, `study` a constant (`filtered=False`: the caller knows every row of
    `relation` is the study's, so no semi-join). With none: one row per (study, row) over every study's cells;
    rows of a cell no study records keep `study` NULL.
    """
    if study is None:
        select = ", ".join('c."study"' if name == "study" else f's."{name}"' for name in columns)
        return (f"CREATE OR REPLACE VIEW {view} AS SELECT {select} FROM {relation} AS s LEFT JOIN "
                '(SELECT DISTINCT "study", "cell_id" FROM study_cells) AS c ON s."cell_id" = c."cell_id"')
    literal = sql_string_literal(study)
    select = ", ".join(f'{literal} AS "study"' if name == "study" else f'"{name}"' for name in columns)
    if not filtered:
        return f"CREATE OR REPLACE VIEW {view} AS SELECT {select} FROM {relation}"
    return (f'CREATE OR REPLACE VIEW {view} AS SELECT {select} FROM {relation} WHERE "cell_id" IN '
            f'(SELECT "cell_id" FROM study_cells WHERE "study" = {literal})')


def visual_cost_view_sql(view: str, relation: str, columns: list[str], primary: dict[str, str]) -> str:
    """A view with `columns` of `relation` (an episodes view that has `study`), its visual_cost taken from the
    `visual_costs` view (the selected study's audit cells): the cost the row's study's primary encoder (`primary`:
    study -> encoder, from each stored spec's audit.encoder) gave the episode (replay cell_id, variant, episode);
    NULL where it has none.

    A study has one audit cell per (task, budget, encoder) that scores every audited replay there, and it may hold
    one more of the same task, budget and encoder: the manifold a clip_reward method trains against, fit from its
    source method alone and scoring only that method's nominal replays. So of the cells that scored an episode,
    the one that scored the most episodes is the study's (then the smaller cell id, to be deterministic)."""
    select = ", ".join('a."visual_cost" AS "visual_cost"' if name == "visual_cost" else f'e."{name}"'
                       for name in columns)
    pairs = ", ".join(f"({sql_string_literal(study)}, {sql_string_literal(encoder)})"
                      for study, encoder in sorted(primary.items()))
    key = 'c."study", c."replay_cell_id", c."variant", c."episode"'
    scored = ('(SELECT c.*, count(*) OVER (PARTITION BY c."study", c."cell_id") AS "scored" FROM visual_costs AS c '
              f'JOIN (VALUES {pairs}) AS p("study", "encoder") ON c."study" = p."study" AND c."encoder" = p."encoder")')
    return (f"CREATE OR REPLACE VIEW {view} AS SELECT {select} FROM {relation} AS e LEFT JOIN "
            f'(SELECT {key}, c."visual_cost" FROM {scored} AS c QUALIFY row_number() OVER (PARTITION BY {key} '
            'ORDER BY c."scored" DESC, c."cell_id") = 1) AS a ON e."study" = a."study" AND '
            'e."cell_id" = a."replay_cell_id" AND e."variant" = a."variant" AND e."episode" = a."episode"')


def empty_view_sql(view: str, schema: pa.Schema) -> str:
    """The same columns with no rows, for a table no cell has written yet."""
    columns = ", ".join(f'CAST(NULL AS {_DUCKDB_TYPES[f.type]}) AS "{f.name}"' for f in schema)
    return f"CREATE OR REPLACE VIEW {view} AS SELECT {columns} WHERE false"


# Per-seed aggregates the tables use, as views a user's own `pgsim query` can use too. Each is a SELECT over the
# relations named in braces, so the same SQL defines the view and (analysis.tables) a temp table materialized once
# per connection. A train cell is one segment of a (task, method, seed) run, its checkpoint at `budget`; run_id
# names the run across budgets; cost, lambda, dr and cost_scale identify its method.
_CELL = 'study, task, method, cost, "lambda", dr, cost_scale, seed, budget, train_cell_id, run_id'

_LINE = ",\n       "
_EFFORT = ("action_l1", "action_energy", "action_norm", "action_delta", "torque_abs", "torque_power")


# Floating-point means are taken over lists in a fixed order, not with avg(): DuckDB's parallel aggregation adds a
# group's rows in whatever order its threads meet them, so avg() over non-integer values can differ in the last bit
# between two runs on the same files -- enough to move a bootstrap interval's end across zero. Means of booleans
# (integer sums) and min/max/count are exact in any order and stay plain aggregates.
def _ordered_mean(expression: str, order: str, where: str | None = None) -> str:
    """The mean of `expression` over the group, summed in `order` (NULLs ignored, as avg does)."""
    condition = f" FILTER (WHERE {where})" if where else ""
    return f"list_avg(list({expression} ORDER BY {order}){condition})"


def _ordered_sum(expression: str, order: str) -> str:
    return f"list_sum(list({expression} ORDER BY {order}))"


def _episode_weighted(column: str) -> str:
    """The mean over episodes of a per-variant mean column, from rows that hold `episodes` each."""
    return (f"{_ordered_sum(f'{column} * episodes', 'variant')} / sum(episodes) FILTER (WHERE {column} IS NOT NULL) "
            f"AS {column}")


AGGREGATE_SELECTS = {
    # One row per train cell x budget x family x variant: event success (success_once), stable success (the goal
    # held over the final 5 steps), the effort diagnostics and the toy's exploit / plausible rates, each the mean
    # over the variant's episodes (NULL where a task does not measure it).
    "variant_success": f"""
SELECT {_CELL}, family, variant,
       count(*) AS episodes,
       avg(success_once::DOUBLE) AS success,
       avg(stable_success::DOUBLE) AS stable_success,
       count(*) FILTER (WHERE stable_success) AS stable_successes,
       {_LINE.join(f"{_ordered_mean(column, 'episode')} AS {column}" for column in _EFFORT)},
       avg(exploit::DOUBLE) AS exploit,
       avg(plausible::DOUBLE) AS plausible
FROM {{episodes}}
GROUP BY {_CELL}, family, variant""",
    # One row per train cell x budget x family: the family's success is the mean over its variants, worst the min.
    "family_success": f"""
SELECT {_CELL}, family,
       count(*) AS variants,
       sum(episodes) AS episodes,
       {_ordered_mean("success", "variant")} AS success,
       min(success) AS worst,
       {_ordered_mean("stable_success", "variant")} AS stable_success
FROM {{variant_success}}
GROUP BY {_CELL}, family""",
    # One row per train cell x budget: source (nominal success, the mean over its variants: one by default), shift
    # average and worst shift (the mean and the min over the action_shift variants: five by default).
    "seed_summary": f"""
SELECT {_CELL},
       {_ordered_mean("success", "variant", "family = 'nominal'")} AS source,
       {_ordered_mean("success", "variant", "family = 'action_shift'")} AS shift_avg,
       min(success) FILTER (WHERE family = 'action_shift') AS worst_shift,
       count(*) FILTER (WHERE family = 'action_shift') AS shift_variants
FROM {{variant_success}}
GROUP BY {_CELL}""",
    # One row per train cell x budget over its nominal replay, means over its episodes: source success, the
    # stable-final-state count, the effort diagnostics, and the toy's exploit / plausible rates. (A task measures
    # effort and exploit on all of its episodes or on none, so the episode-weighted means are exact.)
    "seed_effort": f"""
SELECT {_CELL},
       sum(episodes) AS episodes,
       {_ordered_sum("success * episodes", "variant")} / sum(episodes) AS source,
       sum(stable_successes) AS stable_successes,
       {_LINE.join(_episode_weighted(column) for column in (*_EFFORT, "exploit", "plausible"))}
FROM {{variant_success}}
WHERE family = 'nominal'
GROUP BY {_CELL}""",
}
AGGREGATE_SOURCES = {"variant_success": "episodes", "family_success": "variant_success",
                     "seed_summary": "variant_success", "seed_effort": "variant_success"}
"""The relation each aggregate reads (dicts keep this order, so each is defined after what it reads): one scan of
`episodes` feeds them all."""


def aggregate_select_sql(name: str, relations: dict[str, str] | None = None) -> str:
    """The SELECT of aggregate `name`, reading `relations[source]` (default: the views of the same names)."""
    source = AGGREGATE_SOURCES[name]
    return AGGREGATE_SELECTS[name].format(**{source: (relations or {}).get(source, source)}).strip()


def aggregate_view_sql(name: str) -> str:
    return f"CREATE OR REPLACE VIEW {name} AS\n{aggregate_select_sql(name)}"


def materialized_aggregate_sql(name: str, prefix: str) -> str:
    """A temp table `<prefix><name>` with the aggregate's rows, reading the temp tables materialized before it."""
    relations = {source: prefix + source for source in AGGREGATE_SELECTS}
    return f"CREATE OR REPLACE TEMP TABLE {prefix}{name} AS\n{aggregate_select_sql(name, relations)}"


AGGREGATE_VIEWS = {name: aggregate_view_sql(name) for name in AGGREGATE_SELECTS}
