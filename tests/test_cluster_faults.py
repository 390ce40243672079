"""Faults on a real two-node Ray cluster on loopback, driven through the CLI as a user would.

One head and one worker node (one CPU each, tests/ray_nodes.py) run in a private network namespace with only `lo`,
together with a moto S3 server and a PostgreSQL server started for this module; the nodes carry the S3 server's
AWS environment, as cluster nodes carry an instance role. Each test runs one grid with `pgsim run --address`,
kills something with SIGKILL mid-grid, lets pgsim finish (Ray's retries, or `pgsim resume`) and compares every
row with a clean in-process run of the same spec: rows lost and rows duplicated must both be 0. `pytest -s` shows
each test's counts.
"""

from __future__ import annotations

import io
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import psutil
import pytest
from conftest import read_part, result_rows, rows_without_timing, run_in_process, write_spec
from pg_server import postgres_server
from ray_nodes import loopback_namespace, ray_nodes
from s3_server import moto_server

from pgsim.orchestrator.ledger import Ledger, sqlite_url
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.store.files import Store

pytestmark = [pytest.mark.cluster, pytest.mark.server]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]
# 6 runs of two 16384-step segments: 12 train cells (~2 s each: long enough to be killed mid-run, and to outlast
# a worker whose raylet died; each segment resumes from the one before it) and 24 replay cells.
GRID = {"methods": "[vanilla, pg]", "seeds": "[0, 1, 2]", "budgets": "[16384, 32768]"}
CHECKPOINT_EVERY = 16384
TABLES = ("episodes", "train_log")
LOOPBACK_IPS = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
LEASE_TTL_S = "3"  # a killed driver's claims lapse in 3 s instead of 30, so each restart takes over at once
RUN_TIMEOUT_S = 240
# Each test's timeout covers the module's start-up too (~30 s on a loaded 2-core machine) when it runs first, and
# uses SIGALRM ("signal"): the test fails and the fixtures still stop every server and node by PID.


# -- the world: namespace, S3, PostgreSQL, two Ray nodes ----------------------------------------------------
class World:
    def __init__(self, cluster, s3, pg):
        self.cluster, self.s3, self.pg = cluster, s3, pg


@pytest.fixture(scope="module")
def world():
    with loopback_namespace(), moto_server() as s3, postgres_server() as pg, ray_nodes(env=s3.env) as cluster:
        yield World(cluster, s3, pg)


@pytest.fixture(autouse=True)
def two_live_nodes(world):
    world.cluster.replace_dead_workers()  # a test that killed a raylet leaves the next one a whole cluster


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The spec, its cells and the rows of a clean in-process run of it."""
    folder = tmp_path_factory.mktemp("grid")
    spec_path = write_spec(folder, study="faults", **GRID)
    text = spec_path.read_text()
    assert "checkpoint_every: 512" in text
    spec_path.write_text(text.replace("checkpoint_every: 512", f"checkpoint_every: {CHECKPOINT_EVERY}"))
    spec = load_spec(spec_path)
    run_in_process(spec, folder / "clean")
    return {"spec": spec_path, "cells": expand_cells(spec),
            "rows": {table: result_rows(folder / "clean", table) for table in TABLES}}


# -- driving pgsim ------------------------------------------------------------------------------------------
def driver_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    env.update({"PGSIM_LEASE_TTL_S": LEASE_TTL_S, **(extra or {})})
    return env


def start_driver(args: list, log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    with log.open("ab") as out:
        return subprocess.Popen(PGSIM + [str(arg) for arg in args], stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=driver_env(env), start_new_session=True)


def finish(driver: subprocess.Popen, log: Path) -> None:
    try:
        driver.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(driver.pid, signal.SIGKILL)
        driver.wait()
        pytest.fail(f"pgsim did not finish in {RUN_TIMEOUT_S} s:\n{log.read_text()[-3000:]}")
    assert driver.returncode == 0, log.read_text()[-3000:]


def kill_driver(driver: subprocess.Popen) -> bool:
    """SIGKILL the driver's process group; True if the driver was still running."""
    alive = driver.poll() is None
    try:
        os.killpg(driver.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    driver.wait(timeout=30)
    return alive


def wait_until(condition, what: str, driver: subprocess.Popen, log: Path, timeout_s: float = 120.0):
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if driver.poll() is not None:
            pytest.fail(f"the driver exited ({driver.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


# -- what the store holds ------------------------------------------------------------------------------------
def running_attempts(store: Path) -> dict[str, dict]:
    """Cells with an attempt but no manifest yet -> their latest attempt record (worker pid among its facts)."""
    running = {}
    for folder in sorted((store / "attempts").glob("*")):
        if not (store / "manifests" / f"{folder.name}.json").exists():
            records = Store(store).attempts(folder.name)
            if records:
                running[folder.name] = records[-1]
    return running


def blob_rows(blobs: list[bytes], table: str) -> list[tuple]:
    """result_rows for Parquet parts given as bytes (an S3 store's objects)."""
    return rows_without_timing((read_part(io.BytesIO(blob)) for blob in blobs), table)


def compare_rows(got: dict[str, list], clean: dict[str, list]) -> tuple[int, int]:
    """(rows lost, rows duplicated) over all tables, as multisets against the clean run."""
    lost = duplicated = 0
    for table in TABLES:
        have, want = Counter(got[table]), Counter(clean[table])
        lost += sum((want - have).values())
        duplicated += sum((have - want).values())
    return lost, duplicated


def report(test: str, cells: int, kills: int, lost: int, duplicated: int, **more) -> None:
    extra = "".join(f", {key.replace('_', ' ')} {value}" for key, value in more.items())
    print(f"\n[cluster faults] {test}: cells {cells}, kills {kills}, rows lost {lost}, rows duplicated "
          f"{duplicated}{extra}")


def assert_all_done(ledger: Ledger, cells: list) -> None:
    assert ledger.counts([cell.cell_id for cell in cells]) == {"done": len(cells)}


# -- the tests ----------------------------------------------------------------------------------------------
@pytest.mark.timeout(240, method="signal")
def test_every_listening_socket_of_the_cluster_and_its_servers_is_on_loopback(world):
    cluster = world.cluster
    sockets = cluster.listening_sockets()
    ports = {port for _, port, _, _ in sockets}
    assert int(cluster.address.rsplit(":", 1)[1]) in ports  # the GCS is among them, so the scan sees Ray's servers
    assert {name for _, _, name, _ in sockets} >= {"gcs_server", "raylet"}
    assert {ip for ip, _, _, _ in sockets} <= LOOPBACK_IPS, sockets
    # The namespace has nothing but loopback, and every process of the cluster (and the servers) lives in it.
    assert cluster.namespace.interfaces() == ["lo"]
    servers = [psutil.Process(world.s3.pid), psutil.Process(world.pg.pid)]
    for process in cluster.processes() + servers:
        assert os.stat(f"/proc/{process.pid}/ns/net").st_ino == cluster.namespace.inode, process
    # What `ss` lists in the namespace: every listener there, Ray's, moto's and PostgreSQL's.
    listing = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, check=True).stdout.splitlines()
    local = {line.split()[3].rsplit(":", 1)[0].strip("[]") for line in listing}
    assert local and local <= LOOPBACK_IPS, listing


@pytest.mark.timeout(240, method="signal")
def test_dashboard_serves_the_jobs_api_on_loopback_behind_ray_token(world):
    import urllib.error
    import urllib.request

    url = f"{world.cluster.dashboard_url}/api/version"
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(url, timeout=10)
    assert refused.value.code == 401
    token_path = Path(os.environ.get("RAY_AUTH_TOKEN_PATH", Path.home() / ".ray" / "auth_token"))
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token_path.read_text().strip()}"})
    with urllib.request.urlopen(request, timeout=10) as response:
        assert json.loads(response.read())["ray_version"]


@pytest.mark.timeout(420, method="signal")
def test_sigkill_of_the_worker_nodes_raylet_mid_grid_reschedules_its_cells(world, grid, tmp_path):
    cluster, store, log = world.cluster, tmp_path / "store", tmp_path / "driver.log"
    worker = cluster.workers[0]
    driver = start_driver(["run", grid["spec"], "--store", store, "--address", cluster.address, "--no-progress"],
                          log)

    kinds = {cell.cell_id: cell.kind for cell in grid["cells"]}

    def running_on_worker_node() -> set[str]:
        return {cell_id for cell_id, attempt in running_attempts(store).items() if worker.owns(attempt["pid"])}

    def fresh_train_cell_on_worker_node() -> str | None:
        """Once cells have been committed, a train cell that started on the worker node under half a second ago
        (train cells run about two seconds, so it is still running when its worker notices the raylet is gone)."""
        if len(list((store / "manifests").glob("*.json"))) < 2:
            return None
        for cell_id, attempt in running_attempts(store).items():
            if (kinds[cell_id] == "train" and time.time() - attempt["started_at"] < 0.5
                    and worker.owns(attempt["pid"])):
                return cell_id
        return None

    wait_until(fresh_train_cell_on_worker_node, "a train cell starting on the worker node", driver, log)
    on_node = running_on_worker_node()
    committed_at_kill = len(list((store / "manifests").glob("*.json")))
    os.kill(worker.raylet_pid(), signal.SIGKILL)
    cut_short = {cell_id for cell_id in on_node if not (store / "manifests" / f"{cell_id}.json").exists()}
    finish(driver, log)

    assert not worker.alive()  # the node went down with its raylet
    assert committed_at_kill < len(grid["cells"])  # killed mid-grid
    assert cut_short, f"no cell was in flight on the worker node when it died: {on_node}"
    # A cell in flight there when the node died either ran again elsewhere, or was finished by the very worker that
    # ran it (a worker outlives its raylet for a moment, and a small result goes straight to the driver): once
    # either way, never lost.
    rerun, finished_by_survivor = set(), set()
    for cell_id in cut_short:
        attempts = Store(store).attempts(cell_id)
        manifest = json.loads((store / "manifests" / f"{cell_id}.json").read_text())
        if len(attempts) >= 2:
            rerun.add(cell_id)
        else:
            assert manifest["worker"] == attempts[0]["worker"], (cell_id, manifest, attempts)
            finished_by_survivor.add(cell_id)
    assert rerun, f"no cell cut short on the dead node was rescheduled: {sorted(finished_by_survivor)}"
    got = {table: result_rows(store, table) for table in TABLES}
    lost, duplicated = compare_rows(got, grid["rows"])
    report("raylet SIGKILL", len(grid["cells"]), 1, lost, duplicated, committed_at_kill=committed_at_kill,
           cells_cut_short=len(cut_short), rerun_elsewhere=len(rerun),
           finished_by_their_worker=len(finished_by_survivor))
    assert (lost, duplicated) == (0, 0)
    assert got == grid["rows"]
    assert_all_done(Ledger(sqlite_url(store / "ledger.sqlite")), grid["cells"])


@pytest.mark.timeout(420, method="signal")
def test_sigkill_of_a_tenth_of_the_cell_workers_commits_every_cell_once(world, grid, tmp_path):
    cluster, store, log = world.cluster, tmp_path / "store", tmp_path / "driver.log"
    rng = random.Random(20260916)
    wanted = max(1, round(0.1 * len(grid["cells"])))
    driver = start_driver(["run", grid["spec"], "--store", store, "--address", cluster.address, "--no-progress"],
                          log)
    killed: dict[str, int] = {}  # cell id -> pid of the worker killed while it ran the cell
    while len(killed) < wanted:
        running = wait_until(lambda: {cell_id: attempt for cell_id, attempt in running_attempts(store).items()
                                      if cell_id not in killed}, "a cell to kill", driver, log)
        cell_id = rng.choice(sorted(running))
        time.sleep(rng.uniform(0.0, 0.15))  # a random moment of its run (replay cells last ~0.1 s)
        latest = running_attempts(store).get(cell_id)
        if latest is None or latest["pid"] != running[cell_id]["pid"] or not psutil.pid_exists(latest["pid"]):
            continue  # it finished (or moved on) meanwhile: pick another
        os.kill(latest["pid"], signal.SIGKILL)
        killed[cell_id] = latest["pid"]
        time.sleep(rng.uniform(0.1, 0.8))
    finish(driver, log)

    the_store = Store(store)
    for cell_id, pid in killed.items():
        pids = [record["pid"] for record in the_store.attempts(cell_id)]
        assert pid in pids and len(pids) >= 2, (cell_id, pids)  # it was retried after its worker died
        assert the_store.read_manifest(cell_id) is not None
    got = {table: result_rows(store, table) for table in TABLES}
    lost, duplicated = compare_rows(got, grid["rows"])
    retried = sum(1 for cell in grid["cells"] if len(the_store.attempts(cell.cell_id)) > 1)
    report("cell worker SIGKILLs", len(grid["cells"]), len(killed), lost, duplicated, cells_retried=retried)
    assert (lost, duplicated) == (0, 0)
    assert got == grid["rows"]
    assert len(list((store / "manifests").glob("*.json"))) == len(grid["cells"])
    assert_all_done(Ledger(sqlite_url(store / "ledger.sqlite")), grid["cells"])


@pytest.mark.timeout(600, method="signal")
def test_sigkill_of_the_driver_at_five_random_points_then_resume_converges_on_s3_and_postgres(world, grid,
                                                                                             tmp_path):
    cluster, s3, log = world.cluster, world.s3, tmp_path / "driver.log"
    bucket = s3.make_bucket("cluster-faults")
    store, ledger_url = f"s3://{bucket}/study", world.pg.new_database()
    ledger = ledger_url.render_as_string(hide_password=False)
    where = ["--store", store, "--ledger", ledger, "--address", cluster.address, "--no-progress"]
    client, cells = s3.client(), len(grid["cells"])

    def committed() -> int:
        pages = client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix="study/manifests/")
        return sum(1 for page in pages for item in page.get("Contents", []) if item["Key"].endswith(".json"))

    rng = random.Random(9)
    points = sorted(rng.sample(range(1, cells - 3), 5))  # committed cells at which to kill; the last leaves work
    kills, committed_at = 0, []
    for number, point in enumerate(points):
        command = ["run", grid["spec"], *where] if number == 0 else ["resume", *where]
        driver = start_driver(command, log, s3.env)
        wait_until(lambda: committed() >= point, f"{point} committed cells", driver, log)
        kills += kill_driver(driver)
        committed_at.append(committed())
    assert kills == 5 and committed_at[-1] < cells  # five live drivers killed, the grid unfinished

    final = start_driver(["resume", *where], log, s3.env)
    finish(final, log)
    objects = s3.objects(bucket)
    got = {table: blob_rows([data for key, data in objects.items()
                             if key.startswith(f"study/{table}/") and key.endswith(".parquet")], table)
           for table in TABLES}
    lost, duplicated = compare_rows(got, grid["rows"])
    report("driver SIGKILLs (S3 store, PostgreSQL ledger)", cells, kills, lost, duplicated,
           committed_at_each_kill=committed_at)
    assert (lost, duplicated) == (0, 0)
    assert got == grid["rows"]
    assert_all_done(Ledger(ledger_url), grid["cells"])
    secret = s3.secret_key.encode()
    assert not [key for key, data in objects.items() if secret in data]  # the credentials stayed in the env
