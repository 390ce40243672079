import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from pgsim.schema.tables import EPISODES
from pgsim.schema.views import empty_view_sql, parquet_view_sql, sql_string_literal
from pgsim.store.duck import QueryRefused, connect, run_query
from pgsim.store.files import Store


def episode_row(**overrides):
    row = {field.name: None for field in EPISODES}
    row.update({"study": "s", "cell_id": "c1", "task": "PointMass1D-v0", "family": "nominal", "method": "pg",
                "seed": 0, "episode": 0, "success_once": True, "stable_success": False})
    row.update(overrides)
    return row


def test_view_sql_builders_quote_paths_exactly():
    assert sql_string_literal("it's") == "'it''s'"
    import pyarrow as pa

    schema = pa.schema([("a", pa.string()), ("b", pa.int64())])
    assert parquet_view_sql("t", "/x/it's/**/*.parquet", schema) == (
        "CREATE OR REPLACE VIEW t AS SELECT CAST(\"a\" AS VARCHAR) AS \"a\", CAST(\"b\" AS BIGINT) AS \"b\" "
        "FROM read_parquet('/x/it''s/**/*.parquet', hive_partitioning = true, hive_types_autocast = false, "
        "union_by_name = true)")
    assert empty_view_sql("t", schema) == (
        "CREATE OR REPLACE VIEW t AS SELECT CAST(NULL AS VARCHAR) AS \"a\", CAST(NULL AS BIGINT) AS \"b\" WHERE false")


def test_part_is_atomic_partitioned_and_replaced_not_duplicated(awkward_dir):
    store = Store(str(awkward_dir))
    rows = [episode_row(episode=i) for i in range(3)]
    path = store.write_part("episodes", rows, "c1")
    assert path.endswith("episodes/study=s/task=PointMass1D-v0/family=nominal/part-c1.parquet")
    store.write_part("episodes", rows, "c1")  # a retried cell rewrites its own part
    files = list((awkward_dir / "episodes").rglob("*"))
    assert [f.name for f in files if f.is_file()] == ["part-c1.parquet"]  # no temp files left, one part
    assert "study" not in pq.read_schema(path).names  # partition columns live in the path
    con = connect(store)
    assert run_query(con, "SELECT count(*) AS n, min(study) AS s, min(family) AS f FROM episodes").to_pylist() == [
        {"n": 3, "s": "s", "f": "nominal"}]
    with pytest.raises(ValueError, match="span several family partitions"):
        store.write_part("episodes", [episode_row(), episode_row(family="action_shift")], "c2")


def test_empty_store_has_typed_empty_views(tmp_path):
    con = connect(Store(str(tmp_path)))
    result = run_query(con, "SELECT * FROM episodes")
    assert result.num_rows == 0 and result.column_names == EPISODES.names
    assert run_query(con, "SELECT count(*) AS n FROM train_log").to_pylist() == [{"n": 0}]
    assert run_query(con, "SELECT count(*) AS n FROM cells").to_pylist() == [{"n": 0}]


def test_artifacts_are_content_addressed_and_checked(tmp_path):
    store = Store(str(tmp_path))
    digest = store.put_artifact(b"weights")
    assert store.put_artifact(b"weights") == digest
    assert store.get_artifact(digest) == b"weights"
    (tmp_path / "artifacts" / "sha256" / digest[:2] / digest).write_bytes(b"tampered")
    with pytest.raises(ValueError, match="corrupt"):
        store.get_artifact(digest)


REFUSED = [
    "CREATE TABLE x AS SELECT 1",
    "INSERT INTO episodes VALUES (1)",
    "DELETE FROM episodes",
    "DROP VIEW episodes",
    "UPDATE cells SET status = 'done'",
    "ATTACH '/tmp/other.duckdb' AS other",
    "INSTALL httpfs",
    "LOAD httpfs",
    "COPY episodes TO '/tmp/out.csv'",
    "COPY (SELECT 1) TO 'inside.csv'",
    "EXPORT DATABASE '/tmp/dump'",
    "SET enable_external_access = true",
    "PRAGMA version",
    "SELECT 1; DROP VIEW episodes",
    "SELECT * FROM read_csv('/etc/passwd')",
    "SELECT * FROM read_text('/etc/hostname')",
    "SELECT * FROM glob('/etc/*')",
]


@pytest.mark.parametrize("sql", REFUSED)
def test_query_refuses_writes_and_outside_reads(awkward_dir, sql):
    store = Store(str(awkward_dir))
    store.write_part("episodes", [episode_row()], "c1")
    con = connect(store)
    with pytest.raises(QueryRefused, match="refused|read-only"):
        run_query(con, sql)
    assert run_query(con, "SELECT count(*) AS n FROM episodes").to_pylist() == [{"n": 1}]


def test_query_cli_formats_and_refusal_message(awkward_dir):
    store = Store(str(awkward_dir))
    store.write_part("episodes", [episode_row(episode=i, seed=i % 2) for i in range(4)], "c1")
    base = [sys.executable, "-m", "pgsim.orchestrator", "query"]
    sql = "SELECT seed, count(*) AS n FROM episodes GROUP BY seed ORDER BY seed"
    out = subprocess.run(base + [sql, "--store", str(awkward_dir), "--format", "json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [{"seed": 0, "n": 2}, {"seed": 1, "n": 2}]
    out = subprocess.run(base + [sql, "--store", str(awkward_dir), "--format", "csv"], capture_output=True, text=True)
    assert out.stdout.splitlines() == ["seed,n", "0,2", "1,2"]
    out = subprocess.run(base + ["DELETE FROM episodes", "--store", str(awkward_dir)], capture_output=True, text=True)
    assert out.returncode == 2 and "DELETE statements are not allowed" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(base + ["SELECT * FROM read_csv('/etc/passwd')", "--store", str(awkward_dir)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "outside the store" in out.stderr


def test_query_does_not_create_a_ledger(tmp_path):
    store = Store(str(tmp_path))
    store.write_part("episodes", [episode_row()], "c1")
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "query", "SELECT count(*) AS n FROM cells",
                          "--store", str(tmp_path), "--format", "json"], capture_output=True, text=True)
    assert out.returncode == 0 and json.loads(out.stdout) == [{"n": 0}]
    assert not (tmp_path / "ledger.sqlite").exists()
