"""`pgsim.open_store`: the Python API reads a store as `pgsim query`, `pgsim tables` and `pgsim verdict` do, as data,
on synthetic stores (local and on a moto S3 server), and refuses what would write."""

import json
import subprocess
import sys
import uuid

import duckdb
import numpy as np
import pyarrow as pa
import pytest

import pgsim
from pgsim.analysis.tables import TABLES, MissingEvidence
from pgsim.analysis.verdict import VerdictError, judge
from pgsim.store.duck import QueryRefused, connect
from pgsim.store.files import Store
from pgsim.store.paths import StoreError
from pgsim.store.synthetic import SYNTHETIC_METHODS, write_synthetic_store

METHODS = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "pg", "energy")]
PER_SEED = "SELECT method, seed, shift_avg FROM seed_summary ORDER BY method, seed"


def write_small(root, study="synthetic", seed=0):
    return write_synthetic_store(str(root), study=study, tasks=("PushCube-v1",), methods=METHODS, seeds=range(3),
                                 episodes=4, families=("nominal", "action_shift"), train_iterations=2,
                                 rng=np.random.default_rng(seed))


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("api") / "store"
    write_small(path)
    return path


def pgsim_cli(*args):
    return subprocess.run([sys.executable, "-m", "pgsim.orchestrator", *map(str, args)], capture_output=True,
                          text=True, timeout=300)


def test_sql_gives_arrow_rows_equal_to_pgsim_query(root):
    store = pgsim.open_store(str(root))
    assert (store.study, store.studies) == ("synthetic", ("synthetic",))
    result = store.sql(PER_SEED)
    assert isinstance(result, pa.Table) and result.column_names == ["method", "seed", "shift_avg"]
    assert result.num_rows == 9
    out = pgsim_cli("query", PER_SEED, "--store", root, "--format", "json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == result.to_pylist()
    csv_out = pgsim_cli("query", PER_SEED, "--store", root, "--format", "csv")
    # \n line ends, as tail and [[ ]] expect (csv's default is \r\n)
    assert "\r" not in csv_out.stdout and csv_out.stdout.count("\n") == 10
    assert csv_out.stdout.split("\n")[0] == "method,seed,shift_avg"
    md_out = pgsim_cli("query", PER_SEED, "--store", root, "--format", "md")
    md_lines = md_out.stdout.splitlines()
    assert md_lines[:2] == ["| method | seed | shift_avg |", "|---|---|---|"] and len(md_lines) == 11
    first = result.to_pylist()[0]  # unrounded, as json gives it
    assert md_lines[2] == f"| {first['method']} | {first['seed']} | {first['shift_avg']} |"
    relation = store.relation(PER_SEED)
    assert isinstance(relation, duckdb.DuckDBPyRelation)
    means = dict(relation.aggregate("method, avg(shift_avg)", "method").fetchall())
    for method in ("vanilla", "pg", "energy"):
        rows = [row["shift_avg"] for row in result.to_pylist() if row["method"] == method]
        assert means[method] == pytest.approx(np.mean(rows), abs=1e-12)


def test_writes_are_refused_and_the_store_is_untouched(root):
    before = sorted(path.relative_to(root) for path in root.rglob("*"))
    store = pgsim.open_store(str(root))
    inside = root / "written-by-a-relation.parquet"
    for statement, message in (("DELETE FROM episodes", "DELETE statements are not allowed"),
                               ("CREATE TABLE t AS SELECT 1", "CREATE statements are not allowed"),
                               (f"COPY (SELECT 1) TO '{inside}'", "COPY statements are not allowed"),
                               ("SELECT * FROM read_csv('/etc/passwd')", "reads files outside the store")):
        with pytest.raises(QueryRefused, match=message):
            store.sql(statement)
        with pytest.raises(QueryRefused, match=message):
            store.relation(statement)
    relation = store.relation("SELECT * FROM episodes LIMIT 3")
    for write in (lambda: relation.write_parquet(str(inside)), lambda: relation.write_csv(str(inside)),
                  lambda: relation.query("r", f"COPY (SELECT * FROM r) TO '{inside}'")):
        with pytest.raises(duckdb.PermissionException):
            write()
    store.close()
    assert sorted(path.relative_to(root) for path in root.rglob("*")) == before


def test_a_table_is_its_rows_and_columns(root):
    with pgsim.open_store(str(root)) as store:
        table = store.table("vii")
        expected = TABLES["VII"](connect(Store(str(root))), "synthetic", None)
        assert (table.title, table.columns, table.rows, table.notes) == (expected.title, expected.columns,
                                                                         expected.rows, expected.notes)
        arrow = table.to_arrow()
        assert arrow.column_names == expected.columns and arrow.num_rows == len(expected.rows) == 3
        assert arrow.schema.field("Budget").type == pa.int64() and arrow.column("Budget").to_pylist() == [131072] * 3
        assert arrow.column("Source").to_pylist() == [row[expected.columns.index("Source")] for row in expected.rows]
        assert table.render("md") == expected.render("md")
        assert store.tables == tuple(TABLES) and "XXII" in store.tables
        with pytest.raises(LookupError, match=r"^no table 'XXX'; known tables: I, II, III, VI, VII"):
            store.table("XXX")
        with pytest.raises(MissingEvidence, match="Table VI needs nominal-family episodes"):
            store.table("VI")  # the toy's exploit table: no toy task here


def test_the_verdict_is_data(root):
    store = pgsim.open_store(str(root))
    verdict = store.verdict("energy", metric="stable_success", baselines=["vanilla", "pg"])
    expected = judge(connect(Store(str(root)), study="synthetic"), "energy", ["vanilla", "pg"], study="synthetic",
                     metric="stable_success")
    assert verdict.to_dict() == expected.to_dict() and verdict.metric == "stable_success"
    (task,) = verdict.tasks
    assert task.task == "PushCube-v1" and {c.baseline for c in task.comparisons} == {"vanilla", "pg"}
    assert task.stability.resamples == 400
    with pytest.raises(VerdictError, match=r"^--metric 'held': expected success_once or stable_success$"):
        store.verdict("energy", metric="held")
    with pytest.raises(VerdictError, match=r"no episodes of method 'l1' in study 'synthetic'"):
        store.verdict("l1")


def test_the_claims_are_data_and_equal_the_clis(root, tmp_path):
    import json

    from typer.testing import CliRunner

    from pgsim.orchestrator.cli import app
    from pgsim.schema.claims import SpecError

    store = pgsim.open_store(str(root))
    report = store.claims()
    assert report.studies == ("synthetic",) and {c.id for c in report.claims} >= {"energy-beats-pg-pushcube"}
    # The API's store is opened on one study, so its claims are `pgsim claims --study` of it (the CLI's default is
    # the whole store, every study's cells).
    out = CliRunner().invoke(app, ["claims", "--store", str(root), "--study", "synthetic", "--format", "json"])
    assert json.loads(out.stdout) == json.loads(json.dumps(report.to_dict())) and out.exit_code == report.exit_code
    bad = tmp_path / "bad.yaml"
    bad.write_text("claims: [{id: x}]\n")
    with pytest.raises(SpecError, match=r"bad.yaml: claims\[0\] \(x\)\.text: required"):
        store.claims(str(bad))


def test_studies_are_chosen_as_the_cli_chooses_them(tmp_path):
    root = tmp_path / "two"
    write_small(root, study="alpha", seed=1)
    write_small(root, study="beta", seed=2)
    with pytest.raises(StoreError, match=r"holds several studies \(alpha, beta\): open_store\(uri, study=NAME\)$"):
        pgsim.open_store(str(root))
    with pytest.raises(StoreError, match=r"^study='gamma': store .* has no study of that name; it holds alpha, beta$"):
        pgsim.open_store(str(root), study="gamma")
    beta = pgsim.open_store(str(root), study="beta")
    assert beta.studies == ("alpha", "beta") and beta.study == "beta"
    assert set(beta.sql("SELECT DISTINCT study FROM episodes").column("study").to_pylist()) == {"beta"}
    assert beta.sql(PER_SEED).to_pylist() == pgsim.open_store(str(root), study="beta").sql(PER_SEED).to_pylist()
    assert beta.sql(PER_SEED) != pgsim.open_store(str(root), study="alpha").sql(PER_SEED)
    with pytest.raises(StoreError, match="does not exist; run `pgsim run SPEC --store"):
        pgsim.open_store(str(tmp_path / "absent"))


def test_import_pgsim_stays_light_and_open_store_loads_on_use():
    probe = ("import sys, pgsim; heavy = ('duckdb', 'numpy', 'pyarrow', 'torch', 'typer'); "
             "print(sorted(m for m in heavy if m in sys.modules)); pgsim.open_store; "
             "print(sorted(m for m in heavy if m in sys.modules)); print(pgsim.__all__)\n"
             "try:\n    pgsim.nothing\nexcept AttributeError as exc:\n    print(exc)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    before, after, exported, missing = out.stdout.splitlines()
    assert before == "[]" and {"duckdb", "pyarrow"} <= set(eval(after))
    assert eval(exported) == ["open_store", "plan", "prune", "resume", "run", "validate"]
    assert missing == "module 'pgsim' has no attribute 'nothing'"


def test_an_s3_store_opens_as_the_cli_opens_it(s3_server, monkeypatch):
    for key, value in s3_server.env.items():
        monkeypatch.setenv(key, value)
    bucket = s3_server.make_bucket(f"pgsim-{uuid.uuid4().hex[:12]}")
    uri = f"s3://{bucket}/api"
    counts = write_small(uri)
    store = pgsim.open_store(uri)
    assert store.study == "synthetic"
    (rows,) = store.sql("SELECT count(*) AS n FROM episodes").column("n").to_pylist()
    assert rows == counts["episodes"] == 3 * 3 * (1 + 5) * 4
    assert store.table("VII").rows == TABLES["VII"](connect(Store(uri)), "synthetic", None).rows
    with pytest.raises(QueryRefused, match="DROP statements are not allowed"):
        store.sql("DROP VIEW episodes")
    with pytest.raises(StoreError, match="holds nothing yet"):
        pgsim.open_store(f"s3://{bucket}/empty")
