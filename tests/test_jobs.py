"""`pgsim submit / jobs / logs` and `pgsim run --address` against a real two-node Ray cluster on loopback (head with
the dashboard, which serves the Jobs API), as a user drives them: subprocesses, real files."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import psutil
import pytest
from conftest import result_rows, run_in_process, write_spec
from ray_nodes import ray_nodes

from pgsim.schema.spec import load_spec
from pgsim.store.files import Store

pytestmark = [pytest.mark.cluster, pytest.mark.server]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]
GRID = {"methods": "[vanilla, pg]", "seeds": "[0]", "budgets": "[512, 1024]"}  # 2 runs x 2 segments + 8 replays


def with_this_python_on_path(env: dict[str, str]) -> dict[str, str]:
    # A job's entrypoint calls `pgsim`, found on the head's PATH: this interpreter's, as in a cluster image.
    return {**env, "PATH": f"{os.path.dirname(sys.executable)}:{env.get('PATH', '')}"}


@pytest.fixture(scope="module")
def cluster():
    with ray_nodes(num_workers=1, env=with_this_python_on_path({"PATH": os.environ.get("PATH", "")})) as nodes:
        yield nodes


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    folder = tmp_path_factory.mktemp("grid")
    spec_path = write_spec(folder, study="jobs", **GRID)
    run_in_process(load_spec(spec_path), folder / "clean")
    return spec_path, folder / "clean"


def pgsim(*args, timeout=300):
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    return subprocess.run(PGSIM + [str(arg) for arg in args], capture_output=True, text=True, timeout=timeout,
                          env=env)


def submitted_job_id(out: subprocess.CompletedProcess) -> str:
    assert out.returncode == 0, (out.stdout, out.stderr)
    match = re.search(r"as Ray job (\S+)", out.stdout)
    assert match, out.stdout
    assert f"pgsim logs {match.group(1)} --address" in out.stdout  # says how to follow it
    return match.group(1)


@pytest.mark.timeout(420)
def test_submit_runs_the_driver_as_a_ray_job_and_resubmitting_skips_what_is_done(cluster, grid, tmp_path):
    spec_path, clean = grid
    store = tmp_path / "store"
    first = submitted_job_id(pgsim("submit", spec_path, "--address", cluster.dashboard_url, "--store", store))
    followed = pgsim("logs", first, "--address", cluster.dashboard_url, "--follow")
    assert followed.returncode == 0, (followed.stdout, followed.stderr)
    assert "jobs: 12 cells — 0 already done, 0 recovered from the store, 12 ran, 0 failed" in followed.stdout
    for table in ("episodes", "train_log"):
        assert result_rows(store, table) == result_rows(clean, table)

    second = submitted_job_id(pgsim("submit", spec_path, "--address", cluster.dashboard_url, "--store", store))
    assert second != first
    again = pgsim("logs", second, "--address", cluster.dashboard_url, "--follow")
    assert "jobs: 12 cells — 12 already done" in again.stdout and "0 ran" in again.stdout, again.stdout
    listed = json.loads(pgsim("jobs", "--address", cluster.dashboard_url, "--format", "json").stdout)
    ours = {row["job_id"]: row for row in listed if row["job_id"] in (first, second)}
    assert {row["status"] for row in ours.values()} == {"SUCCEEDED"} and len(ours) == 2
    assert {row["study"] for row in ours.values()} == {"jobs"}
    table = pgsim("jobs", "--address", cluster.dashboard_url)
    assert first in table.stdout.replace("\n", "").replace("│", "").replace(" ", "")  # folded, not cut short
    plain = pgsim("logs", first, "--address", cluster.dashboard_url)
    assert plain.returncode == 0 and "12 ran" in plain.stdout


@pytest.mark.parametrize("args, expected", [
    (["--address", "127.0.0.1:1", "--store", "s"], "expected the dashboard's URL"),
    (["--address", "http://127.0.0.1:1", "--store", "s"], "cannot reach the Ray Jobs API"),
    (["--address", "DASHBOARD", "--store", "s", "--ledger", "postgresql://pgsim:hunter2@127.0.0.1/db"],
     "the URL carries a password"),
])
def test_submit_refuses_bad_input_with_one_line(cluster, grid, args, expected):
    args = [cluster.dashboard_url if arg == "DASHBOARD" else arg for arg in args]
    out = pgsim("submit", grid[0], *args, timeout=120)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert expected in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "hunter2" not in out.stdout + out.stderr


def test_logs_of_an_unknown_job_is_one_line(cluster):
    out = pgsim("logs", "pgsim-nosuch-job", "--address", cluster.dashboard_url, timeout=120)
    assert out.returncode == 2 and "no job 'pgsim-nosuch-job'" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def _workers_of(store_root, nodes) -> tuple[set[int], set[int]]:
    """PIDs that ran the store's cells, and PIDs of the cluster's processes (live ones)."""
    store = Store(str(store_root))
    ran = {record["pid"] for folder in (store_root / "attempts").iterdir() for record in store.attempts(folder.name)}
    return ran, {process.pid for process in nodes.processes()}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("how", ["gcs", "client", "private"])
def test_run_joins_the_cluster_by_gcs_or_client_address_and_otherwise_starts_its_own(cluster, grid, tmp_path, how):
    spec_path, clean = grid
    store = tmp_path / "store"
    address = {"gcs": ["--address", cluster.address], "client": ["--address", cluster.client_address],
               "private": []}[how]
    out = pgsim("run", spec_path, "--store", store, *address, "--no-progress")
    assert out.returncode == 0, (out.stdout, out.stderr)
    assert "12 ran, 0 failed" in out.stdout
    for table in ("episodes", "train_log"):
        assert result_rows(store, table) == result_rows(clean, table)
    # Cells ran in the cluster's worker processes when joined, and never there with no --address, although a
    # `ray start` cluster was up on this machine all along (which used to make `pgsim run` fail).
    ran, cluster_pids = _workers_of(store, cluster)
    assert ran and psutil.pid_exists(cluster.head.process.pid)
    if how == "private":
        assert not ran & cluster_pids
    else:
        assert ran & cluster_pids or not any(psutil.pid_exists(pid) for pid in ran)
