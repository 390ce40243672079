import json
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pgsim.schema.cells import Cell
from pgsim.schema.registry import WORKER_SEMANTICS_VERSION
from pgsim.schema.tables import EPISODES
from pgsim.schema.views import empty_view_sql, parquet_view_sql, sql_string_literal, study_selection_sql
from pgsim.store.duck import QueryRefused, connect, run_query
from pgsim.store.files import Store, resolve_study
from pgsim.store.paths import StoreError


def episode_row(**overrides):
    row = {field.name: None for field in EPISODES}
    row.update({"cell_id": "c1", "task": "PointMass1D-v0", "family": "nominal", "method": "pg",
                "seed": 0, "episode": 0, "success_once": True, "stable_success": False})
    row.update(overrides)
    return row


def in_study(store: Store, study: str = "s", cell_ids=("c1",), kind: str = "replay") -> Store:
    """Record hand-written cells as a study's, as the driver records a spec's cells before they run."""
    store.add_study_cells(study, [Cell(cell_id, kind, {}) for cell_id in cell_ids])
    return store


def test_view_sql_builders_quote_paths_exactly():
    assert sql_string_literal("it's") == "'it''s'"
    schema = pa.schema([("a", pa.string()), ("b", pa.int64())])
    assert parquet_view_sql("t", "/x/it's/**/*.parquet", schema) == (
        "CREATE OR REPLACE VIEW t AS SELECT CAST(\"a\" AS VARCHAR) AS \"a\", CAST(\"b\" AS BIGINT) AS \"b\" "
        "FROM read_parquet('/x/it''s/**/*.parquet', hive_partitioning = true, hive_types_autocast = false, "
        "union_by_name = true)")
    assert empty_view_sql("t", schema) == (
        "CREATE OR REPLACE VIEW t AS SELECT CAST(NULL AS VARCHAR) AS \"a\", CAST(NULL AS BIGINT) AS \"b\" WHERE false")


def test_study_selection_sql_exactly():
    assert study_selection_sql("v", "_v_stored", ["study", "cell_id", "x"], "it's") == (
        "CREATE OR REPLACE VIEW v AS SELECT 'it''s' AS \"study\", \"cell_id\", \"x\" FROM _v_stored "
        "WHERE \"cell_id\" IN (SELECT \"cell_id\" FROM study_cells WHERE \"study\" = 'it''s')")
    assert study_selection_sql("v", "_v_stored", ["study", "x"], "s", filtered=False) == (
        "CREATE OR REPLACE VIEW v AS SELECT 's' AS \"study\", \"x\" FROM _v_stored")
    assert study_selection_sql("v", "_v_stored", ["cell_id", "study", "x"], None) == (
        "CREATE OR REPLACE VIEW v AS SELECT s.\"cell_id\", c.\"study\", s.\"x\" FROM _v_stored AS s LEFT JOIN "
        "(SELECT DISTINCT \"study\", \"cell_id\" FROM study_cells) AS c ON s.\"cell_id\" = c.\"cell_id\"")


def test_part_is_atomic_partitioned_and_replaced_not_duplicated(awkward_dir):
    store = in_study(Store(str(awkward_dir)))
    rows = [episode_row(episode=i) for i in range(3)]
    path = store.write_part("episodes", rows, "c1")
    assert path.endswith("episodes/task=PointMass1D-v0/family=nominal/part-c1.parquet")
    store.write_part("episodes", rows, "c1")  # a retried cell rewrites its own part
    files = list((awkward_dir / "episodes").rglob("*"))
    assert [f.name for f in files if f.is_file()] == ["part-c1.parquet"]  # no temp files left, one part
    assert "task" not in pq.read_schema(path).names and "study" not in pq.read_schema(path).names
    con = connect(store)
    assert run_query(con, "SELECT count(*) AS n, min(study) AS s, min(family) AS f FROM episodes").to_pylist() == [
        {"n": 3, "s": "s", "f": "nominal"}]
    with pytest.raises(ValueError, match="span several family partitions"):
        store.write_part("episodes", [episode_row(), episode_row(family="action_shift")], "c2")


def test_float_columns_are_stored_byte_stream_split_and_read_back_the_same(tmp_path):
    """Store.write_part's encodings (part_encodings): floats and float-list elements byte-stream-split, the rest
    dictionary-encoded; the rows read back equal through pyarrow and DuckDB, in fewer bytes than pyarrow's
    default dictionary pages of floats on embedding-like vectors (non-negative, many zeros)."""
    import io

    import numpy as np

    store = in_study(Store(str(tmp_path)))
    rng = np.random.default_rng(0)
    vectors = np.maximum(rng.normal(size=(64, 256)), 0).astype(np.float32)
    rows = [{"cell_id": "c1", "task": "PushCube-v1", "method": "pg", "seed": 0, "budget": 512,
             "family": "nominal", "variant": "nominal", "episode": i // 8, "step": i % 8 * 10,
             "encoder": "efficientnet_lite0", "vector": vectors[i].tolist()} for i in range(64)]
    path = store.write_part("embeddings", rows, "c1")
    meta = pq.ParquetFile(path).metadata.row_group(0)
    encodings = {meta.column(i).path_in_schema: meta.column(i).encodings for i in range(meta.num_columns)}
    assert "BYTE_STREAM_SPLIT" in encodings["vector.list.element"]
    assert "RLE_DICTIONARY" in encodings["method"]
    stored = pq.read_table(path, partitioning=None)
    assert np.array_equal(np.array(stored.column("vector").to_pylist(), dtype=np.float32), vectors)
    default = io.BytesIO()
    pq.write_table(stored, default, compression="zstd")
    assert Path(path).stat().st_size < len(default.getvalue())
    episodes = store.write_part("episodes", [episode_row(episode=i, task_return=i / 3) for i in range(3)], "c2")
    meta = pq.ParquetFile(episodes).metadata.row_group(0)
    columns = {meta.column(i).path_in_schema: meta.column(i) for i in range(meta.num_columns)}
    assert "BYTE_STREAM_SPLIT" in columns["task_return"].encodings
    assert pq.read_table(episodes, partitioning=None).column("task_return").to_pylist() == [0.0, 1 / 3, 2 / 3]
    assert run_query(connect(store), "SELECT count(*) AS n, sum(len(vector)) AS v FROM embeddings").to_pylist() == [
        {"n": 64, "v": 64 * 256}]


def test_empty_store_has_typed_empty_views(tmp_path):
    con = connect(Store(str(tmp_path)))
    result = run_query(con, "SELECT * FROM episodes")
    assert result.num_rows == 0 and result.column_names == ["study", *EPISODES.names]
    assert run_query(con, "SELECT * FROM study_cells").column_names == ["study", "cell_id", "kind"]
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
    store = in_study(Store(str(awkward_dir)))
    store.write_part("episodes", [episode_row()], "c1")
    con = connect(store, study="s")
    with pytest.raises(QueryRefused, match="refused|read-only"):
        run_query(con, sql)
    assert run_query(con, "SELECT count(*) AS n FROM episodes").to_pylist() == [{"n": 1}]


@pytest.mark.slow  # ~10 s: pgsim query as a subprocess, once per format
def test_query_cli_formats_and_refusal_message(awkward_dir):
    store = in_study(Store(str(awkward_dir)))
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
    store = in_study(Store(str(tmp_path)))
    store.write_part("episodes", [episode_row()], "c1")
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "query", "SELECT count(*) AS n FROM cells",
                          "--store", str(tmp_path), "--format", "json"], capture_output=True, text=True)
    assert out.returncode == 0 and json.loads(out.stdout) == [{"n": 0}]
    assert not (tmp_path / "ledger.sqlite").exists()


# -- studies and the store format ---------------------------------------------------------------------------------
def cells_of(*ids, kind="train"):
    return [Cell(cell_id, kind, {}) for cell_id in ids]


def test_record_study_is_idempotent_and_refuses_other_cells_under_its_name(tmp_path):
    store = Store(str(tmp_path))
    store.record_study("grid", "study: grid\n", "specs/grid.yaml", cells_of("a", "b", "c"))
    assert json.loads((tmp_path / "pgsim-store.json").read_text()) == {"format": 3}
    assert store.study_cells("grid") == {"a": "train", "b": "train", "c": "train"}
    part = [f for f in (tmp_path / "study_cells" / "study=grid").iterdir()]
    # the same cells again, from other text (a comment, resources): no new part, the spec text and source follow
    store.record_study("grid", "# again\nstudy: grid\n", "elsewhere/grid.yaml", cells_of("c", "b", "a"))
    assert [f for f in (tmp_path / "study_cells" / "study=grid").iterdir()] == part
    assert store.study_spec("grid") == ("# again\nstudy: grid\n", "elsewhere/grid.yaml")
    assert store.study_semantics("grid") == WORKER_SEMANTICS_VERSION and store.semantics_note("grid") is None
    with pytest.raises(StoreError) as caught:
        store.record_study("grid", "study: grid\nseeds: [0, 1]\n", "new/grid.yaml", cells_of("a", "b", "d"))
    message = str(caught.value)
    assert "\n" not in message and "'grid'" in message and str(tmp_path) in message
    assert "elsewhere/grid.yaml" in message and "new/grid.yaml" in message  # both specs named
    assert "3 cells, 2 of them shared" in message and "rename the study" in message and "another --store" in message
    assert store.study_cells("grid") == {"a": "train", "b": "train", "c": "train"}  # the refusal changed nothing
    assert store.study_spec("grid")[1] == "elsewhere/grid.yaml"
    store.record_study("other", "study: other\n", "other.yaml", cells_of("a", "x"))  # another name may share cells
    assert store.studies() == ["grid", "other"]


def test_resolve_study_rule(tmp_path):
    store = Store(str(tmp_path))
    assert resolve_study(store, None) is None  # nothing recorded yet
    with pytest.raises(StoreError, match="--study 'x': store .* has no study of that name; it holds no study yet"):
        resolve_study(store, "x")
    in_study(store, "only")
    assert resolve_study(store, None) == "only" == resolve_study(store, "only")
    in_study(store, "beta")
    in_study(store, "alpha", ["c2"])
    with pytest.raises(StoreError) as caught:
        resolve_study(store, None)
    assert str(caught.value) == f"store {tmp_path} holds several studies (alpha, beta, only): pass --study NAME"
    assert resolve_study(store, "beta") == "beta"
    with pytest.raises(StoreError, match="--study 'gamma': .* no study of that name; it holds alpha, beta, only$"):
        resolve_study(store, "gamma")


def old_layout_store(root: Path) -> Path:
    """A store as pgsim wrote it before the shared cell pool: study in the path and the rows, no format marker."""
    folder = root / "episodes" / "study=old" / "task=PointMass1D-v0" / "family=nominal"
    folder.mkdir(parents=True)
    rows = [{"study": "old", "cell_id": "c1", "train_cell_id": "t1", "method": "pg", "seed": 0, "episode": 0,
             "success_once": True}]
    pq.write_table(pa.Table.from_pylist(rows), folder / "part-c1.parquet")
    (root / "manifests").mkdir()
    (root / "manifests" / "c1.json").write_text(json.dumps({"cell_id": "c1", "kind": "replay"}))
    (root / "studies").mkdir()
    (root / "studies" / "old.yaml").write_text("study: old\n")
    return root


OLD_STORE = ("was written by an older pgsim (cells hashed with their study name, before the shared cell pool): its "
             "rows cannot be mixed with new ones; run into a new --store")


@pytest.mark.slow  # subprocess CLIs, one per command
def test_every_command_refuses_a_store_from_before_the_shared_cell_pool(tmp_path):
    from conftest import write_spec

    store = old_layout_store(tmp_path / "old store")
    spec = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]")
    commands = [["run", spec, "--executor", "inprocess", "--no-progress"], ["resume", "--no-progress"], ["status"],
                ["query", "SELECT count(*) FROM episodes"], ["tables"], ["figures", "--out", tmp_path / "figs"],
                ["verdict", "--method", "pg"], ["report", "--out", tmp_path / "report.html"]]
    running = [subprocess.Popen([sys.executable, "-m", "pgsim.orchestrator", *map(str, command), "--store",
                                 str(store)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for command in commands]  # side by side: each is seconds of imports, then one refusal
    try:
        outputs = [process.communicate(timeout=120) for process in running]
    finally:
        for process in running:
            process.kill()
    for command, process, (stdout, stderr) in zip(commands, running, outputs):
        assert process.returncode == 2, (command, stdout, stderr)
        assert stderr.strip() == f"error: store {store} {OLD_STORE}", (command, stderr)
    assert sorted(path.name for path in store.iterdir()) == ["episodes", "manifests", "studies"]  # nothing written
    with pytest.raises(StoreError, match="older pgsim"):  # nor through the API
        Store(str(store)).record_study("new", "study: new\n", "new.yaml", cells_of("a"))


def test_format_marker_versions(tmp_path):
    store = Store(str(tmp_path))
    store.check_format()  # empty: fine
    (tmp_path / "ledger.sqlite").write_bytes(b"")
    (tmp_path / "studies").mkdir()
    store.check_format()  # a ledger and specs but no cell output: nothing to mix with
    (tmp_path / "train_log").mkdir()
    with pytest.raises(StoreError, match="older pgsim"):
        store.check_format()
    (tmp_path / "pgsim-store.json").write_text('{"format": 2}')
    with pytest.raises(StoreError, match="older pgsim"):
        store.check_format()
    (tmp_path / "pgsim-store.json").write_text('{"format": 4}')
    with pytest.raises(StoreError, match="has format 4, newer than this pgsim reads \\(3\\); upgrade pgsim"):
        store.check_format()
    (tmp_path / "pgsim-store.json").write_text('{"format": 3}')
    store.check_format()
