"""The ledger on a real PostgreSQL (started on 127.0.0.1 by the `postgres_server` fixture) and on SQLite: bad
URLs and a server that is down give one line with the password hidden, a study name cannot change its spec, and
claims keep drivers that share a ledger off each other's cells, including one that was SIGKILLed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from conftest import write_spec
from processes import free_port
from sqlalchemy.engine import URL

from pgsim.orchestrator.driver import run_cells
from pgsim.orchestrator.executors import InProcessExecutor, RayExecutor
from pgsim.orchestrator.ledger import CellResult, Ledger, LedgerError, sqlite_url
from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import expand_cells, noop_cell
from pgsim.schema.spec import ResourceRequest, load_spec
from pgsim.store.files import Store, cell_ids_digest

TESTS = Path(__file__).parent
RESOURCES = {kind: ResourceRequest(num_cpus=1, num_gpus=0, memory=None, max_retries=3)
             for kind in ("train", "replay", "noop")}


@pytest.fixture(params=["postgresql", "sqlite"])
def ledger_url(request, tmp_path) -> URL:
    if request.param == "sqlite":
        return sqlite_url(tmp_path / "ledger.sqlite")
    return request.getfixturevalue("postgres_server").new_database()


def one_line_error(make) -> str:
    with pytest.raises(LedgerError) as caught:
        make()
    message = str(caught.value)
    assert "\n" not in message and "Traceback" not in message, message
    return message


# -- the server fixture itself ---------------------------------------------------------------------------------
def test_postgres_listens_on_loopback_only(postgres_server):
    server = psutil.Process(postgres_server.pid)
    listening = []
    for process in [server, *server.children(recursive=True)]:
        try:  # a backend can exit while we look
            listening += [conn.laddr for conn in process.net_connections(kind="inet")
                          if conn.status == psutil.CONN_LISTEN]
        except psutil.NoSuchProcess:
            pass
    assert listening and all(address.ip == "127.0.0.1" for address in listening), listening
    assert server.username() == ("nobody" if os.geteuid() == 0 else psutil.Process().username())


# -- URLs and errors -------------------------------------------------------------------------------------------
def test_plain_postgresql_url_uses_psycopg_and_round_trips(postgres_server):
    url = postgres_server.new_database().set(drivername="postgresql")
    ledger = Ledger(url.render_as_string(hide_password=False))
    assert ledger.engine.dialect.driver == "psycopg"
    cells = [noop_cell(i, study="plain") for i in range(3)]
    ledger.ensure_cells(cells)
    manifest = Manifest(cell_id=cells[0].cell_id, kind="noop", parts=["x"])
    ledger.mark_finished([CellResult(cells[0].cell_id, "done", 1, manifest=manifest)])
    assert ledger.counts() == {"done": 1, "pending": 2}
    assert ledger.manifests([c.cell_id for c in cells]) == {cells[0].cell_id: manifest}


def test_server_that_is_down_is_one_line_naming_the_url_without_its_password():
    port = free_port()  # nothing listens there
    started = time.monotonic()
    message = one_line_error(lambda: Ledger(f"postgresql://alice:s3cret-pw@127.0.0.1:{port}/studies"))
    assert time.monotonic() - started < 10
    assert "s3cret-pw" not in message
    assert f"postgresql+psycopg://alice:***@127.0.0.1:{port}/studies" in message
    assert "Connection refused" in message and "--ledger" in message


def test_wrong_password_and_missing_database_never_show_the_password(postgres_server):
    wrong = postgres_server.url("postgres").set(password="not-the-password-xyz")
    message = one_line_error(lambda: Ledger(wrong))
    assert "not-the-password-xyz" not in message and "password authentication failed" in message
    missing = postgres_server.url("no_such_db")
    message = one_line_error(lambda: Ledger(missing))
    assert postgres_server.password not in message and 'database "no_such_db" does not exist' in message


def test_cli_refuses_a_ledger_that_is_down_with_exit_2_and_one_line(tmp_path):
    port = free_port()
    pgsim = Path(sys.executable).with_name("pgsim")
    result = subprocess.run([str(pgsim), "run", str(write_spec(tmp_path)), "--store", str(tmp_path / "store"),
                             "--ledger", f"postgresql://bob:hunter2-pw@127.0.0.1:{port}/db", "--executor",
                             "inprocess", "--no-progress"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "hunter2-pw" not in result.stderr + result.stdout and f"127.0.0.1:{port}" in result.stderr


def test_not_a_url_is_one_line():
    assert "is not a database URL" in one_line_error(lambda: Ledger("no-such-scheme:/ x"))


# -- studies ---------------------------------------------------------------------------------------------------
def digest_of(spec_path) -> str:
    return cell_ids_digest(cell.cell_id for cell in expand_cells(load_spec(spec_path)))


def test_same_study_name_with_another_spec_is_refused(ledger_url, tmp_path):
    ledger = Ledger(ledger_url)
    spec_path = write_spec(tmp_path, study="shared", seeds="[0]")
    ledger.record_study("shared", spec_path.read_text(), str(spec_path), digest_of(spec_path))
    # Same cells, other text (a comment, other resources): the same study, resubmitting it is fine.
    cosmetic = "# resubmitted with more CPUs\n" + spec_path.read_text() + "resources:\n  num_cpus: 2\n"
    ledger.record_study("shared", cosmetic, "again.yaml", digest_of(spec_path))
    other = write_spec(tmp_path / "..", study="shared", seeds="[0, 1]")
    message = one_line_error(lambda: ledger.record_study("shared", other.read_text(), str(other), digest_of(other)))
    assert "'shared'" in message and "rename the study" in message and "another --ledger" in message
    assert ledger.study("shared").spec_source == "again.yaml"  # the refused spec changed nothing


def test_studies_are_compared_by_their_recorded_cells_digest_not_by_expanding_specs(ledger_url, tmp_path):
    """A recorded spec that no longer validates (a renamed method, a removed option) does not make every other
    spec 'the same study': the digest recorded with it decides."""
    from sqlalchemy import update

    from pgsim.schema.ledger_models import StudyRecord

    ledger = Ledger(ledger_url)
    first = write_spec(tmp_path, study="kept", seeds="[0]")
    ledger.record_study("kept", first.read_text(), str(first), digest_of(first))
    with ledger.engine.begin() as connection:  # as if this pgsim could no longer read the recorded spec
        connection.execute(update(StudyRecord).values(spec_text="study: kept\nmethods: [a_method_since_removed]\n"))
    other = write_spec(tmp_path / "..", study="kept", seeds="[0, 1]")
    message = one_line_error(lambda: ledger.record_study("kept", other.read_text(), str(other), digest_of(other)))
    assert "'kept'" in message and "rename the study" in message
    ledger.record_study("kept", first.read_text(), "back.yaml", digest_of(first))  # its own cells: the same study


def test_a_ledger_from_before_the_digest_is_migrated_and_compared_once_by_its_spec(tmp_path):
    import sqlite3

    url = sqlite_url(tmp_path / "ledger.sqlite")
    spec_path = write_spec(tmp_path, study="old", seeds="[0]")
    Ledger(url).record_study("old", spec_path.read_text(), str(spec_path), digest_of(spec_path))
    with sqlite3.connect(tmp_path / "ledger.sqlite") as db:  # the studies table as ledgers wrote it before
        db.execute("ALTER TABLE studies DROP COLUMN cells_digest")
    with sqlite3.connect(tmp_path / "ledger.sqlite") as db:  # as a published ledger is: no WAL left beside it
        db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    assert Ledger(url, read_only=True).study("old").spec_source == str(spec_path)  # a reader: no column needed
    ledger = Ledger(url)  # a writer adds the column
    with sqlite3.connect(tmp_path / "ledger.sqlite") as db:
        assert "cells_digest" in {row[1] for row in db.execute("PRAGMA table_info(studies)")}
    other = write_spec(tmp_path / "..", study="old", seeds="[0, 1]")
    assert "rename the study" in one_line_error(
        lambda: ledger.record_study("old", other.read_text(), str(other), digest_of(other)))
    ledger.record_study("old", spec_path.read_text(), str(spec_path), digest_of(spec_path))
    with sqlite3.connect(tmp_path / "ledger.sqlite") as db:  # recorded now: later comparisons need no expansion
        assert db.execute("SELECT cells_digest FROM studies").fetchone()[0] == digest_of(spec_path)


def test_cli_refuses_another_spec_under_a_recorded_study_name_with_exit_2(postgres_server, tmp_path):
    url = postgres_server.new_database()
    first = write_spec(tmp_path, study="named", seeds="[0]")
    Ledger(url).record_study("named", first.read_text(), str(first), digest_of(first))
    other = write_spec(tmp_path / "..", study="named", seeds="[0, 1]")
    pgsim = Path(sys.executable).with_name("pgsim")
    result = subprocess.run([str(pgsim), "run", str(other), "--store", str(tmp_path / "store"), "--ledger",
                             url.render_as_string(hide_password=False), "--executor", "inprocess", "--no-progress"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stdout + result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "rename the study" in result.stderr, result.stderr
    assert postgres_server.password not in result.stderr + result.stdout
    assert not (tmp_path / "store" / "attempts").exists()  # refused before any cell ran


# -- cells of a study -------------------------------------------------------------------------------------------
def test_rows_and_counts_select_a_studys_cells_by_id(ledger_url):
    """A cell belongs to every study that expands to it, so the ledger selects a study's rows by its cell ids
    (chunked: more ids than one IN clause holds), not by a study column."""
    ledger = Ledger(ledger_url)
    cells = [noop_cell(i, study="pool") for i in range(1203)]
    ledger.ensure_cells(cells)
    ledger.mark_finished([CellResult(cell.cell_id, "done", 1, manifest=Manifest(cell_id=cell.cell_id, kind=cell.kind))
                         for cell in cells[:700]])
    wanted = [cell.cell_id for cell in cells[600:1201]]  # 100 done, 501 pending
    rows = ledger.rows(wanted)
    assert [row["cell_id"] for row in rows] == sorted(wanted) and {row["study"] for row in rows} == {"pool"}
    assert ledger.counts(wanted) == {"done": 100, "pending": 501}
    assert ledger.counts() == {"done": 700, "pending": 503} and len(ledger.rows()) == 1203
    assert ledger.rows([]) == [] and ledger.counts(["not-a-cell"]) == {}
    assert [row["cell_id"] for row in ledger.rows(wanted, status="done")] == sorted(wanted[:100])


# -- claims ----------------------------------------------------------------------------------------------------
def test_claims_are_exclusive_expire_and_skip_finished_cells(ledger_url):
    first, second = Ledger(ledger_url), Ledger(ledger_url)  # two drivers, each with its own connections
    cells = [noop_cell(i, study="claims") for i in range(6)]
    ids = [cell.cell_id for cell in cells]
    first.ensure_cells(cells)
    second.ensure_cells(cells)  # a second driver inserting the same cells is not an error
    won = first.claim(ids, "A", ttl_s=1.0, limit=4, failed_before={})
    assert won.won == ids[:4] and won.spare == ids[4:] and not won.held
    lost = second.claim(ids, "B", ttl_s=30.0, limit=10, failed_before={})
    assert lost.held == ids[:4] and lost.won == ids[4:] and not lost.taken_over
    first.mark_finished([CellResult(ids[0], "done", 1, manifest=Manifest(cell_id=ids[0], kind="noop"))], "A")
    assert first.renew("A", ttl_s=1.0) == 3
    time.sleep(1.2)  # A stops renewing: its three leases lapse
    later = second.claim(ids[:4], "B", ttl_s=30.0, limit=10, failed_before={})
    assert set(later.finished) == {ids[0]} and later.won == ids[1:4] and later.taken_over == set(ids[1:4])
    assert first.renew("A", ttl_s=1.0) == 0
    # B fails one; a driver that started before that failure sees it as finished, one started after retries it
    second.mark_finished([CellResult(ids[1], "failed", 1, error="boom", finished_at=123.0)], "B")
    second.release("B")
    assert set(first.claim([ids[1]], "A", 1.0, 10, failed_before={}).finished) == {ids[1]}
    assert first.claim([ids[1]], "A", 1.0, 10, failed_before={ids[1]: 123.0}).won == [ids[1]]
    # a late failure report never overwrites a cell another driver committed
    second.mark_finished([CellResult(ids[0], "failed", 1, error="late")], "B")
    assert {row["cell_id"]: row["status"] for row in first.rows()}[ids[0]] == "done"


def drive(url: str, store_root: str, spec_path: str | None, noops: int, sleep_s: float, ttl_s: float,
          max_in_flight: int, go_file: str) -> None:
    """One driver process (run by the tests through `python -c`): waits for go_file, runs, prints its summary."""
    cells = (expand_cells(load_spec(Path(spec_path))) if spec_path
             else [noop_cell(i, sleep_s=sleep_s, study="kill") for i in range(noops)])
    store, ledger = Store(store_root), Ledger(url)
    if spec_path:
        import pgsim.workers.train  # noqa: F401 - torch's import (seconds) before the start line, not in the race
    Path(f"{go_file}.{os.getpid()}.ready").touch()
    while not os.path.exists(go_file):
        time.sleep(0.01)
    summary = run_cells(cells, store, ledger, InProcessExecutor(store_root), RESOURCES, lease_ttl_s=ttl_s,
                        max_in_flight=max_in_flight)
    print(json.dumps({"done": summary.done, "by_others": summary.by_others, "failed": summary.failed}))


def start_driver(url: URL, store_root: Path, go_file: Path, spec_path: Path | None = None, noops: int = 0,
                 sleep_s: float = 0.0, ttl_s: float = 2.0, max_in_flight: int = 1) -> subprocess.Popen:
    # The URL (password and all) goes through the environment, not the command line other users can read.
    code = (f"import os, sys; sys.path.insert(0, {str(TESTS)!r}); from test_ledger import drive; "
            f"drive(os.environ['LEDGER_URL'], {str(store_root)!r}, {str(spec_path) if spec_path else None!r}, "
            f"{noops}, {sleep_s}, {ttl_s}, {max_in_flight}, {str(go_file)!r})")
    env = {**os.environ, "LEDGER_URL": url.render_as_string(hide_password=False)}
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def start_together(drivers: list[subprocess.Popen], go_file: Path, timeout: float = 120) -> None:
    """Let the drivers go once every one of them is ready (imports done, ledger open)."""
    deadline = time.monotonic() + timeout
    while len(list(go_file.parent.glob(f"{go_file.name}.*.ready"))) < len(drivers):
        assert time.monotonic() < deadline and all(d.poll() is None for d in drivers), "a driver never got ready"
        time.sleep(0.05)
    go_file.touch()


def finish(process: subprocess.Popen, timeout: float = 240) -> dict:
    try:
        out, err = process.communicate(timeout=timeout)
    finally:
        process.kill()
    assert process.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_two_driver_processes_on_postgresql_run_every_cell_once(postgres_server, tmp_path):
    url, store_root, go = postgres_server.new_database(), tmp_path / "store", tmp_path / "go"
    spec_path = write_spec(tmp_path, study="pair", budgets="[1024, 2048]")
    drivers = [start_driver(url, store_root, go, spec_path=spec_path) for _ in range(2)]
    try:
        start_together(drivers, go)
        summaries = [finish(driver) for driver in drivers]
    finally:
        for driver in drivers:
            driver.kill()
    cells = expand_cells(load_spec(spec_path))
    store, ledger = Store(str(store_root)), Ledger(url)
    assert {cell.cell_id: len(store.attempts(cell.cell_id)) for cell in cells} == {c.cell_id: 1 for c in cells}
    assert ledger.counts() == {"done": len(cells)} and not ledger.claims()
    assert sum(summary["done"] for summary in summaries) == len(cells)
    # each driver ran some cells and learned of the rest from the ledger
    assert all(summary["done"] > 0 and summary["done"] + summary["by_others"] == len(cells)
               for summary in summaries), summaries
    assert not any(summary["failed"] for summary in summaries)


def test_two_drivers_on_one_ray_cluster_and_sqlite_ledger_run_every_cell_once(ray_cluster, tmp_path):
    store_root = tmp_path / "store"
    url = sqlite_url(store_root / "ledger.sqlite")
    cells = [noop_cell(i, sleep_s=0.05, study="ray-pair") for i in range(40)]
    summaries, barrier = [], threading.Barrier(2)

    def one_driver() -> None:
        store, ledger = Store(str(store_root)), Ledger(url)
        barrier.wait()
        summaries.append(run_cells(cells, store, ledger, RayExecutor(str(store_root)), RESOURCES, max_in_flight=2))

    threads = [threading.Thread(target=one_driver) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert len(summaries) == 2 and all(summary.ok for summary in summaries)
    store = Store(str(store_root))
    assert all(len(store.attempts(cell.cell_id)) == 1 for cell in cells)
    assert sum(summary.done for summary in summaries) == len(cells)
    assert all(summary.done > 0 for summary in summaries), [summary.done for summary in summaries]
    assert Ledger(url).counts() == {"done": len(cells)}


def test_cells_of_a_sigkilled_driver_are_taken_over_after_its_lease_expires(postgres_server, tmp_path):
    url, store_root, go = postgres_server.new_database(), tmp_path / "store", tmp_path / "go"
    cells = [noop_cell(i, sleep_s=2.0, study="kill") for i in range(4)]  # 2 s: time to look before it moves on
    store, ledger = Store(str(store_root)), Ledger(url)
    # The victim claims three cells and runs them one by one (in-process executor).
    victim = start_driver(url, store_root, go, noops=4, sleep_s=2.0, ttl_s=2.0, max_in_flight=3)
    try:
        start_together([victim], go)
        deadline = time.monotonic() + 60
        while sum(len(store.attempts(cell.cell_id)) for cell in cells) < 2:  # one cell done, the next running
            assert time.monotonic() < deadline and victim.poll() is None, "the driver never got going"
            time.sleep(0.02)
        held = {cell_id: expires for cell_id, (holder, expires) in ledger.claims().items() if holder}
        os.kill(victim.pid, signal.SIGKILL)
    finally:
        victim.kill()
        victim.wait()
    # it held the cell it was running, the one queued behind it, and the one it claimed when the first finished
    first, running, queued, refilled = (cell.cell_id for cell in cells)
    assert set(held) == {running, queued, refilled}, held
    summary = run_cells(cells, store, ledger, InProcessExecutor(str(store_root)), RESOURCES, lease_ttl_s=2.0)
    assert summary.ok and ledger.counts() == {"done": len(cells)} and not ledger.claims()
    attempts = {cell.cell_id: store.attempts(cell.cell_id) for cell in cells}
    assert [len(attempts[cell_id]) for cell_id in (first, running, queued, refilled)] == [1, 2, 1, 1]
    for cell_id in (running, queued, refilled):  # taken over only once the dead driver's lease had lapsed
        assert attempts[cell_id][-1]["started_at"] >= held[cell_id] - 0.05
    assert summary.done == 3  # the cell the killed driver finished was not rerun


@pytest.mark.slow  # waits out leases
def test_heartbeats_keep_a_long_cell_from_being_taken_over(tmp_path):
    store_root = tmp_path / "store"
    url = sqlite_url(store_root / "ledger.sqlite")
    cells = [noop_cell(0, sleep_s=4.0, study="long")]  # twice the lease TTL
    store, first_summary = Store(str(store_root)), []
    first = threading.Thread(target=lambda: first_summary.append(run_cells(
        cells, store, Ledger(url), InProcessExecutor(str(store_root)), RESOURCES, lease_ttl_s=2.0)))
    first.start()
    deadline = time.monotonic() + 30
    while not store.attempts(cells[0].cell_id):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    second = run_cells(cells, store, Ledger(url), InProcessExecutor(str(store_root)), RESOURCES, lease_ttl_s=2.0)
    first.join(timeout=30)
    assert first_summary[0].done == 1 and second.done == 0 and second.by_others == 1
    assert len(store.attempts(cells[0].cell_id)) == 1


class InterruptedExecutor(InProcessExecutor):
    """Stops the driver with an exception once cells are claimed, as Ctrl-C would."""

    def wait(self, handles, timeout):
        raise KeyboardInterrupt


def test_a_driver_that_stops_early_releases_its_claims_at_once(ledger_url, tmp_path):
    cells = [noop_cell(i, study="stop") for i in range(3)]
    ledger = Ledger(ledger_url)
    with pytest.raises(KeyboardInterrupt):
        run_cells(cells, Store(str(tmp_path)), ledger, InterruptedExecutor(str(tmp_path)), RESOURCES,
                  lease_ttl_s=600.0)
    assert not any(holder for holder, _ in ledger.claims().values())
    started = time.monotonic()  # another driver need not wait out the 600 s lease
    assert run_cells(cells, Store(str(tmp_path)), ledger, InProcessExecutor(str(tmp_path)), RESOURCES).done == 3
    assert time.monotonic() - started < 30


def test_drivers_opening_a_new_sqlite_ledger_at_once_all_open_it(tmp_path):
    """Three drivers creating one new ledger file at the same instant: none is told 'database is locked' (SQLite
    refuses a schema read upgrading to a write at once, without the busy timeout; 2 races in 40 failed before)."""
    for trial in range(20):
        url = sqlite_url(tmp_path / f"race-{trial}" / "ledger.sqlite")
        barrier, failures = threading.Barrier(3), []

        def open_it() -> None:
            barrier.wait()
            try:
                Ledger(url)
            except LedgerError as exc:
                failures.append(str(exc))

        threads = [threading.Thread(target=open_it) for _ in range(3)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
        assert not failures, failures[0]


def test_status_tells_cells_under_a_live_lease_from_those_a_stopped_driver_left(tmp_path):
    """`pgsim status`: a cell marked running counts as running only while a driver's lease on it is live; one whose
    lease lapsed (its driver was killed or stopped, as in a committed store) is `stopped`, with the resume command."""
    from typer.testing import CliRunner

    from pgsim.orchestrator import service
    from pgsim.orchestrator.cli import app

    study = service.load_study(write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]"))
    store = service.checked_store(str(tmp_path / "store"), writable=True)
    ledger = service.open_ledger(store, None)
    service.record_study(study, study.cells, store, ledger)
    ledger.ensure_cells(study.cells)
    first, second, _ = (cell.cell_id for cell in study.cells)
    assert ledger.claim([first], "live-driver", 300.0, 1, {}).won == [first]
    assert ledger.claim([second], "killed-driver", 0.05, 1, {}).won == [second]
    time.sleep(0.2)
    out = CliRunner().invoke(app, ["status", "--store", store.paths.root])
    assert out.exit_code == 0, out.output
    header, counts = (line for line in out.output.splitlines() if "done" in line or "│" in line)
    assert header.split("┃")[1:-1] == [f" {state} " for state in
                                        ("done", "failed", "running", "stopped", "pending", "missing")], header
    assert [int(n) for n in counts.split("│")[1:-1]] == [0, 0, 1, 1, 1, 0], counts
    assert "1 cells were running when their driver stopped" in " ".join(out.output.split())
    assert ledger.leased() == {first} and ledger.active_leases() == 1
