"""S3 stores against a real moto server on 127.0.0.1: every command, the commit protocol under SIGKILL, bad
buckets and URIs, tampered checkpoints, and a secret key that must land nowhere."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import result_rows, write_spec
from s3_server import moto_server
from test_store import OLD_STORE, REFUSED, episode_row, in_study

from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.schema.tables import TIMING_COLUMNS
from pgsim.store.duck import QueryRefused, connect, run_query
from pgsim.store.files import Store
from pgsim.store.paths import StoreError, StorePaths

pytestmark = [pytest.mark.server]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]


@pytest.fixture
def s3(s3_server, monkeypatch):
    """The session's moto server with its AWS environment set in this process; yields (server, bucket)."""
    for key, value in s3_server.env.items():
        monkeypatch.setenv(key, value)
    bucket = s3_server.make_bucket(f"pgsim-{uuid.uuid4().hex[:12]}")
    return s3_server, bucket


def cli(server, *args, timeout=300) -> subprocess.CompletedProcess:
    """`pgsim ARGS` as a user on a cluster node runs it: a fresh process whose AWS settings are the environment."""
    env = {**os.environ, **server.env}
    return subprocess.run(PGSIM + [str(arg) for arg in args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def check(out: subprocess.CompletedProcess, code: int) -> subprocess.CompletedProcess:
    assert out.returncode == code, (out.stdout, out.stderr)
    return out


def one_line_error(out: subprocess.CompletedProcess) -> str:
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    return lines[0]


def s3_result_rows(store_uri: str, table: str) -> list[tuple]:
    """conftest.result_rows for an S3 store: every row of every committed part, timing columns dropped, sorted."""
    store = Store(store_uri)
    rows = []
    for path in store.table_files(table):
        data = pq.read_table(path, filesystem=store.fs, partitioning=None)
        keep = [name for name in data.column_names if name not in TIMING_COLUMNS[table]]
        rows.extend(tuple(sorted(row.items())) for row in data.select(keep).to_pylist())
    return sorted(rows, key=repr)


def ledger_bytes(ledger_file: Path) -> bytes:
    """The SQLite ledger with its WAL and shared-memory files: every byte the ledger holds."""
    return b"".join(path.read_bytes() for path in sorted(ledger_file.parent.glob(ledger_file.name + "*")))


def assert_secret_nowhere(server, bucket: str, secret: str, ledger_file: Path, outputs: list) -> None:
    objects = server.objects(bucket)
    assert objects, "the run stored nothing"
    for key, data in objects.items():
        assert secret not in key and secret.encode() not in data, f"secret key found in s3://{bucket}/{key}"
    assert secret.encode() not in ledger_bytes(ledger_file)
    for out in outputs:
        assert secret not in out.stdout + out.stderr


# -- URIs, buckets, access --------------------------------------------------------------------------------------
@pytest.mark.parametrize("uri, expected", [
    ("s3://bkt/x?access_key=AKIAXX&secret_key=SuperSecret99", "carries credentials"),
    ("s3://AKIAXX:SuperSecret99@bkt/x", "carries credentials"),
    ("s3://bkt/x?session_token=SuperSecret99", "carries credentials"),
    ("s3://bkt/x?endpoint_override=127.0.0.1:9000&scheme=http", "carries options (endpoint_override, scheme)"),
    ("s3://bkt:9000/x", "expected s3://bucket/prefix"),
    ("gs://bkt/x", "unsupported scheme"),
])
def test_store_uris_name_a_place_only(uri, expected):
    with pytest.raises(StoreError) as caught:
        StorePaths.at(uri)
    message = str(caught.value)
    assert expected in message and "\n" not in message
    assert "SuperSecret99" not in message and "AKIAXX" not in message
    assert "AWS environment/config" in message or "s3://bucket/prefix" in message


def test_uri_with_credentials_is_one_line_from_the_cli(s3):
    server, bucket = s3
    out = cli(server, "query", "SELECT 1", "--store", f"s3://{bucket}/x?secret_key=SuperSecret99")
    line = one_line_error(out)
    assert "carries credentials" in line and f"s3://{bucket}/x" in line and "SuperSecret99" not in line


def test_missing_bucket_denied_access_and_missing_ledger_fail_before_any_cell(s3, tmp_path):
    server, bucket = s3
    spec = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]")
    ledger = tmp_path / "ledger.sqlite"
    missing = cli(server, "run", spec, "--store", "s3://pgsim-no-such-bucket/s", "--ledger", f"sqlite:///{ledger}",
                  "--executor", "inprocess", "--no-progress")
    line = one_line_error(missing)
    assert "bucket 'pgsim-no-such-bucket' does not exist" in line and server.endpoint in line
    assert not ledger.exists() or b"pg" not in ledger_bytes(ledger)  # no cell was recorded, let alone run
    line = one_line_error(cli(server, "tables", "--store", "s3://pgsim-no-such-bucket/s"))
    assert "does not exist" in line
    line = one_line_error(cli(server, "run", spec, "--store", f"s3://{bucket}/s", "--executor", "inprocess"))
    assert "--ledger URL" in line and f"s3://{bucket}/s" in line
    line = one_line_error(cli(server, "status", "--store", f"s3://{bucket}/s"))
    assert "holds nothing yet" in line  # a prefix nothing was written to is no store yet
    # none of the refused commands left anything behind (pyarrow keeps a folder marker where the probe was)
    assert all(key.endswith("/") and not data for key, data in server.objects(bucket).items())
    with moto_server(enforce_auth=True) as strict:  # a server that knows none of our keys: access denied
        out = cli(strict, "run", spec, "--store", f"s3://{bucket}/s", "--ledger", f"sqlite:///{ledger}",
                  "--executor", "inprocess", "--no-progress")
        line = one_line_error(out)
        assert "access denied" in line and "read and write" in line and strict.secret_key not in line
        line = one_line_error(cli(strict, "query", "SELECT 1", "--store", f"s3://{bucket}/s"))
        assert "access denied" in line and strict.secret_key not in line


# -- readers ----------------------------------------------------------------------------------------------------
def test_s3_views_match_the_rows_and_ignore_temporaries(s3):
    server, bucket = s3
    store = in_study(Store(f"s3://{bucket}/my store's \"x\""), "s", ["c1", "c2"])
    store.write_part("episodes", [episode_row(episode=i, seed=i % 2) for i in range(4)], "c1")
    store.write_part("episodes", [episode_row(episode=i, family="action_shift", cell_id="c2") for i in range(3)],
                     "c2")
    store.write_part("episodes", [episode_row(episode=i, seed=5) for i in range(2)], "c1")  # a rerun replaces
    client = server.client()  # a finished upload that was never moved, and a stray file: neither is a part
    folder = "my store's \"x\"/episodes/task=PointMass1D-v0/family=nominal"
    client.put_object(Bucket=bucket, Key=f"{folder}/part-c3.parquet.tmp-0123", Body=b"not parquet")
    client.put_object(Bucket=bucket, Key=f"{folder}/notes.txt", Body=b"hello")
    in_study(store, "other", ["c2"])  # a second study with one of the cells
    con = connect(store, study="s")
    rows = run_query(con, "SELECT family, count(*) AS n, min(seed) AS seed, min(study) AS study FROM episodes "
                          "GROUP BY ALL ORDER BY ALL").to_pylist()
    assert rows == [{"family": "action_shift", "n": 3, "seed": 0, "study": "s"},
                    {"family": "nominal", "n": 2, "seed": 5, "study": "s"}]
    assert run_query(con, "SELECT count(*) AS n FROM variant_success").to_pylist() == [{"n": 2}]
    assert run_query(con, "SELECT count(*) AS n FROM train_log").to_pylist() == [{"n": 0}]
    assert run_query(con, "SELECT study, count(*) AS n FROM study_cells GROUP BY ALL ORDER BY ALL").to_pylist() == [
        {"study": "other", "n": 1}, {"study": "s", "n": 2}]
    other = connect(store, study="other")
    assert run_query(other, "SELECT study, family, count(*) AS n FROM episodes GROUP BY ALL").to_pylist() == [
        {"study": "other", "family": "action_shift", "n": 3}]


@pytest.mark.parametrize("sql", REFUSED + ["SELECT * FROM read_parquet('s3://any-bucket/**/*.parquet')"])
def test_query_gate_is_unchanged_on_s3(s3, sql):
    server, bucket = s3
    store = in_study(Store(f"s3://{bucket}/gate"))
    store.write_part("episodes", [episode_row()], "c1")
    con = connect(store, study="s")
    with pytest.raises(QueryRefused, match="refused|read-only"):
        run_query(con, sql)
    assert run_query(con, "SELECT count(*) AS n FROM episodes").to_pylist() == [{"n": 1}]


def test_query_cli_on_s3_refuses_file_reads(s3):
    server, bucket = s3
    in_study(Store(f"s3://{bucket}/q")).write_part("episodes", [episode_row(episode=i) for i in range(3)], "c1")
    out = check(cli(server, "query", "SELECT count(*) AS n FROM episodes", "--store", f"s3://{bucket}/q",
                    "--format", "json"), 0)
    assert json.loads(out.stdout) == [{"n": 3}]
    out = cli(server, "query", "SELECT * FROM read_csv('/etc/passwd')", "--store", f"s3://{bucket}/q")
    assert "outside the store" in one_line_error(out)
    assert "DELETE statements are not allowed" in one_line_error(
        cli(server, "query", "DELETE FROM episodes", "--store", f"s3://{bucket}/q"))


WRITER = """
import os, sys
from pgsim.store.files import Store
rows = [{"cell_id": "big", "task": "PointMass1D-v0", "method": "pg", "seed": 0, "budget": 1,
         "family": "nominal", "variant": "nominal", "episode": i, "step": 1, "png": os.urandom(1 << 20)}
        for i in range(int(sys.argv[2]))]
Store(sys.argv[1]).write_part("frames", rows, "big")
print("committed", flush=True)
"""


def test_part_upload_killed_midway_is_never_visible(s3):
    server, bucket = s3
    uri = f"s3://{bucket}/killed"
    small = [{"cell_id": "small", "task": "PointMass1D-v0", "method": "pg", "seed": 0, "budget": 1,
              "family": "nominal", "variant": "nominal", "episode": 0, "step": 1, "png": b"png"}]
    in_study(Store(uri), "s", ["small", "big"]).write_part("frames", small, "small")
    writer = subprocess.Popen([sys.executable, "-c", WRITER, uri, "64"], env={**os.environ, **server.env},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    client, deadline, uploading = server.client(), time.monotonic() + 120, None
    try:
        while uploading is None:  # wait until the 64 MiB part is being uploaded, with some of it on the server
            assert writer.poll() is None, writer.communicate()
            assert time.monotonic() < deadline, "the upload never started"
            for upload in client.list_multipart_uploads(Bucket=bucket).get("Uploads", []):
                parts = client.list_parts(Bucket=bucket, Key=upload["Key"], UploadId=upload["UploadId"])
                if "part-big.parquet" in upload["Key"] and parts.get("Parts"):
                    uploading = upload["Key"]
            time.sleep(0.01)
        os.kill(writer.pid, signal.SIGKILL)
    finally:
        if writer.poll() is None:
            os.kill(writer.pid, signal.SIGKILL)
        stdout, _ = writer.communicate(timeout=30)
    assert b"committed" not in stdout and writer.returncode == -signal.SIGKILL
    assert ".tmp-" in uploading  # it went to a temporary name, which readers never take for a part
    keys = set(server.objects(bucket))
    assert not any(key.endswith("part-big.parquet") for key in keys)
    out = check(cli(server, "query", "SELECT cell_id, count(*) AS n FROM frames GROUP BY ALL", "--store", uri,
                    "--format", "json"), 0)
    assert json.loads(out.stdout) == [{"cell_id": "small", "n": 1}] and out.stderr == ""


def test_a_store_from_before_the_shared_cell_pool_is_refused_on_s3(s3, tmp_path):
    server, bucket = s3
    client = server.client()  # the old layout: study in the path (and rows), no format marker
    client.put_object(Bucket=bucket, Key="old/episodes/study=old/task=T/family=nominal/part-c1.parquet", Body=b"x")
    client.put_object(Bucket=bucket, Key="old/manifests/c1.json", Body=b"{}")
    spec = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]")
    for args in (["query", "SELECT 1"], ["run", spec, "--ledger", f"sqlite:///{tmp_path / 'l.sqlite'}",
                                         "--executor", "inprocess", "--no-progress"]):
        assert one_line_error(cli(server, *args, "--store", f"s3://{bucket}/old")) == (
            f"error: store s3://{bucket}/old {OLD_STORE}")
    written = sorted(key for key, data in server.objects(bucket).items() if not (key.endswith("/") and not data))
    assert written == ["old/episodes/study=old/task=T/family=nominal/part-c1.parquet", "old/manifests/c1.json"]


# -- whole studies ----------------------------------------------------------------------------------------------
def run_both(server, bucket, tmp_path, executor: str, ledger_name: str = "s3-ledger.sqlite"):
    spec = write_spec(tmp_path, methods="[vanilla, pg]", seeds="[0]", budgets="[512]")
    uri, ledger = f"s3://{bucket}/toy study", tmp_path / "ledgers" / ledger_name
    run = check(cli(server, "run", spec, "--store", uri, "--ledger", f"sqlite:///{ledger}", "--executor", executor,
                    "--no-progress"), 0)
    local = tmp_path / "local"
    check(cli(server, "run", spec, "--store", local, "--executor", "inprocess", "--no-progress"), 0)
    for table in ("episodes", "train_log"):
        rows = s3_result_rows(uri, table)
        assert rows and rows == result_rows(local, table)
    return spec, uri, ledger, local, run


def test_toy_study_in_s3_reads_like_local_and_leaks_no_secret(s3, tmp_path):
    server, bucket = s3
    spec, uri, ledger, local, run = run_both(server, bucket, tmp_path, "inprocess")
    assert "6 ran, 0 failed" in run.stdout
    sql = ("SELECT method, family, count(*) AS n, sum(success_once::INT) AS wins, sum(task_return) AS ret "
           "FROM episodes GROUP BY ALL ORDER BY ALL")
    outputs = [run]
    for args in (["query", sql, "--format", "csv"], ["tables"], ["verdict", "--method", "pg"]):
        remote, here = cli(server, *args, "--store", uri), cli(server, *args, "--store", local)
        assert remote.returncode == here.returncode and remote.stdout == here.stdout and remote.stdout, args
        outputs.append(remote)
    cells = check(cli(server, "query", "SELECT kind, status, count(*) AS n FROM cells GROUP BY ALL ORDER BY ALL",
                      "--store", uri, "--ledger", f"sqlite:///{ledger}", "--format", "json"), 0)
    assert json.loads(cells.stdout) == [{"kind": "replay", "status": "done", "n": 4},
                                        {"kind": "train", "status": "done", "n": 2}]
    report = check(cli(server, "report", "--store", uri, "--ledger", f"sqlite:///{ledger}", "--out",
                       tmp_path / "report.html"), 0)
    assert "0 errors" in report.stdout and (tmp_path / "report.html").stat().st_size > 10_000
    figures = check(cli(server, "figures", "--store", uri, "--out", tmp_path / "figs", "--only", "learning"), 0)
    check(cli(server, "figures", "--store", local, "--out", tmp_path / "local-figs", "--only", "learning"), 0)
    drawn = sorted(path.name for path in (tmp_path / "figs").iterdir())
    assert drawn and drawn == sorted(path.name for path in (tmp_path / "local-figs").iterdir())
    status = check(cli(server, "status", "--store", uri, "--ledger", f"sqlite:///{ledger}"), 0)
    again = check(cli(server, "run", spec, "--store", uri, "--ledger", f"sqlite:///{ledger}", "--executor",
                      "inprocess", "--no-progress"), 0)
    assert "6 already done" in again.stdout and "0 ran" in again.stdout
    pruned = check(cli(server, "prune", "--store", uri), 0)  # an S3 store without its resume states reads the same
    assert "removed 2 resume states" in " ".join(pruned.stdout.split()), pruned.stdout
    assert cli(server, "tables", "--store", uri).stdout == cli(server, "tables", "--store", local).stdout
    outputs += [cells, report, figures, status, again, pruned]
    assert_secret_nowhere(server, bucket, server.secret_key, ledger, outputs)


def test_resume_adopts_cells_committed_to_s3(s3, tmp_path):
    server, bucket = s3
    spec_path = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]")
    uri = f"s3://{bucket}/adopt"
    spec = load_spec(spec_path)
    from conftest import run_in_process

    # A driver that recorded the study, then died after its cells committed: the store has them, no ledger does.
    Store(uri).record_study(spec.study, spec_path.read_text(), str(spec_path), expand_cells(spec))
    run_in_process(spec, uri)
    ledger = tmp_path / "fresh.sqlite"
    out = check(cli(server, "run", spec_path, "--store", uri, "--ledger", f"sqlite:///{ledger}", "--executor",
                    "inprocess", "--no-progress"), 0)
    assert "3 recovered from the store, 0 ran" in out.stdout
    assert len(expand_cells(spec)) == 3


def test_ray_workers_take_credentials_from_the_environment(s3, tmp_path):
    server, bucket = s3
    sessions = Path("/tmp/ray")
    before = set(sessions.glob("session_*")) if sessions.exists() else set()
    _, uri, ledger, _, run = run_both(server, bucket, tmp_path, "ray")
    assert "6 ran, 0 failed" in run.stdout
    assert_secret_nowhere(server, bucket, server.secret_key, ledger, [run])
    started = set(sessions.glob("session_*")) - before  # Ray's own logs of the run's local cluster
    assert started
    for session in started:
        for path in session.rglob("*"):
            if path.is_file() and not path.is_symlink():
                assert server.secret_key.encode() not in path.read_bytes(), path


# -- checkpoints ------------------------------------------------------------------------------------------------
def test_tampered_checkpoint_in_s3_fails_its_replay_cells_with_one_line(s3, tmp_path):
    server, bucket = s3
    spec_path = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]")
    uri, first = f"s3://{bucket}/tamper", tmp_path / "first.sqlite"
    check(cli(server, "run", spec_path, "--store", uri, "--ledger", f"sqlite:///{first}", "--executor", "inprocess",
              "--no-progress"), 0)
    store, client = Store(uri), server.client()
    manifests = {path: json.loads(store.fs.open_input_stream(path).read())
                 for path in store.list_files(store.paths.join("manifests"))}
    (digest,) = [m["checkpoints"]["512"] for m in manifests.values() if m["kind"] == "train"]
    replays = {m["cell_id"] for m in manifests.values() if m["kind"] == "replay"}
    key = store.table_folder("artifacts").split("/", 1)[1] + f"/sha256/{digest[:2]}/{digest}"
    client.put_object(Bucket=bucket, Key=key, Body=b"weights that are not the ones trained")
    for path in manifests:  # the replays go again (a fresh ledger adopts the train cell from the store)
        if manifests[path]["kind"] == "replay":
            client.delete_object(Bucket=bucket, Key=path.split("/", 1)[1])
    ledger = tmp_path / "second.sqlite"
    out = check(cli(server, "run", spec_path, "--store", uri, "--ledger", f"sqlite:///{ledger}", "--executor",
                    "inprocess", "--no-progress"), 1)
    assert "1 recovered from the store, 0 ran, 2 failed" in out.stdout
    from pgsim.orchestrator.ledger import Ledger

    errors = {row["cell_id"]: row["error"] for row in Ledger(f"sqlite:///{ledger}").rows() if row["error"]}
    assert set(errors) == replays
    for cell_id, error in errors.items():
        assert "\n" not in error.strip() and "Traceback" not in error
        assert f"replay cell {cell_id}" in error and digest in error and "corrupt" in error
        assert f"failed replay {cell_id}: {error}" in out.stdout
    status = check(cli(server, "status", "--store", uri, "--ledger", f"sqlite:///{ledger}"), 0)
    assert "Traceback" not in status.stdout
    for error in errors.values():
        assert error in status.stdout.replace("\n    ", " ") or error in status.stdout


def test_checkpoints_load_as_weights_only(s3, tmp_path):
    """A checkpoint with the right digest that carries pickled code fails its replay cell; the code never runs."""
    import torch

    from pgsim.workers.run import CellError, run_cell

    server, bucket = s3
    marker = tmp_path / "code-ran"

    class Gadget:
        def __reduce__(self):
            return (os.system, (f"touch '{marker}'",))

    buffer = io.BytesIO()
    torch.save({"meta": Gadget(), "state_dict": {}}, buffer)
    store = Store(f"s3://{bucket}/gadget")
    digest = store.put_artifact(buffer.getvalue())
    spec = load_spec(write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]"))
    replay = next(cell for cell in expand_cells(spec) if cell.kind == "replay")
    train_id = replay.identity["train_cell_id"]
    trained = Manifest(cell_id=train_id, kind="train", checkpoints={"512": digest})
    with pytest.raises(CellError) as caught:
        run_cell(replay.payload(), store.paths.root, {train_id: trained})
    message = str(caught.value)
    assert "weights_only=True" in message and digest in message and replay.cell_id in message
    assert "\n" not in message and not marker.exists()
