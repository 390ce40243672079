"""`pgsim run / status / resume / query / tables` as a user runs them: subprocesses, real Ray, real files."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import result_rows, write_spec

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]


def pgsim(*args, check_rc=None, timeout=600):
    out = subprocess.run(PGSIM + [str(a) for a in args], capture_output=True, text=True, timeout=timeout)
    if check_rc is not None:
        assert out.returncode == check_rc, (out.stdout, out.stderr)
    return out


def test_sigkill_driver_mid_grid_then_resume_gives_exactly_the_clean_rows(tmp_path, awkward_dir):
    spec = write_spec(tmp_path, methods="[vanilla, pg]", seeds="[0, 1]", budgets="[1024, 2048]")
    store = awkward_dir / "store"
    driver = subprocess.Popen(PGSIM + ["run", str(spec), "--store", str(store), "--no-progress"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while len(list((store / "manifests").glob("*.json"))) < 6:  # some train and replay cells committed
        assert driver.poll() is None, "the run ended before it could be killed"
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    committed_at_kill = len(list((store / "manifests").glob("*.json")))
    assert committed_at_kill < 20  # killed mid-grid: 4 train + 16 replay cells in all
    status = pgsim("status", "--store", store, check_rc=0)
    assert "study tiny (20 cells)" in status.stdout
    resumed = pgsim("resume", "--store", store, "--no-progress", check_rc=0)
    assert "0 failed" in resumed.stdout
    clean = tmp_path / "clean"
    pgsim("run", spec, "--store", clean, "--executor", "inprocess", "--no-progress", check_rc=0)
    for table in ("episodes", "train_log"):
        rows = result_rows(store, table)
        assert rows == result_rows(clean, table)
        assert len(rows) == len(set(rows))
    assert len(result_rows(store, "episodes")) == 4 * 2 * (1 + 5) * 4  # trains x budgets x variants x episodes
    # a third run finds everything done and runs nothing
    again = pgsim("run", spec, "--store", store, "--no-progress", check_rc=0)
    assert "20 already done" in again.stdout and "0 ran" in again.stdout
    counts = json.loads(pgsim("query", "SELECT status, count(*) AS n FROM cells GROUP BY status", "--store", store,
                              "--format", "json", check_rc=0).stdout)
    assert counts == [{"status": "done", "n": 20}]


def test_failing_cells_are_reported_by_run_status_and_retried_by_resume(tmp_path, awkward_dir):
    spec = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[256]")
    text = spec.read_text().replace("tasks: [PointMass1D-v0]", "tasks: [PointMass1D-v0, 'gym:NoSuchEnv-v0']")
    spec.write_text(text)
    store = awkward_dir
    run = pgsim("run", spec, "--store", store, "--no-progress", check_rc=1)
    assert "1 failed, 2 blocked" in run.stdout and "NoSuchEnv" in run.stdout
    status = pgsim("status", "--store", store, check_rc=0)
    assert "Traceback" in status.stdout and "NoSuchEnv" in status.stdout
    assert status.stdout.count("failed train") == 1 and status.stdout.count("failed replay") == 2
    assert "not run: it depends on cell" in status.stdout
    resumed = pgsim("resume", "--store", store, "--no-progress", check_rc=1)
    assert "3 already done" in resumed.stdout and "0 ran, 1 failed" in resumed.stdout


def test_cli_errors_are_one_line(tmp_path):
    out = pgsim("status", "--store", tmp_path / "nowhere", check_rc=2)
    assert "does not exist" in out.stderr and "Traceback" not in out.stderr
    out = pgsim("run", tmp_path / "missing.yaml", "--store", tmp_path / "s", check_rc=2)
    assert "cannot read the spec" in out.stderr
    out = pgsim("tables", "--store", tmp_path, check_rc=1)
    assert "Table VI needs nominal-family episodes" in out.stderr
    out = pgsim("run", "--store", tmp_path / "s2", "--ledger", "nonsense://", check_rc=2)
    assert "Traceback" not in out.stderr and "ledger" in out.stderr.lower()


def test_packaged_toy_spec_is_the_default(tmp_path):
    out = pgsim("validate", check_rc=0)
    assert "study 'toy' is valid: 75 cells (25 train, 50 replay)" in out.stdout
