"""`pgsim run / status / resume / query / tables` as a user runs them: subprocesses, real Ray, real files."""

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import result_rows, write_spec

pytestmark = [pytest.mark.cluster]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]


def pgsim(*args, check_rc=None, timeout=600, env=None):
    out = subprocess.run(PGSIM + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                         env=None if env is None else {**os.environ, **env})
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
    assert committed_at_kill < 32  # killed mid-grid: 4 runs x 4 train segments + 16 replay cells in all
    status = pgsim("status", "--store", store, check_rc=0)
    assert "study tiny (32 cells)" in status.stdout
    partial = pgsim("query", "SELECT count(*) AS n FROM episodes", "--store", store, check_rc=0)  # says it's partial
    note = re.search(r"note: study tiny is not whole in this store \((\d+) of 32 cells done\): what follows reads "
                     r"the cells done; `(.*)` runs the rest", partial.stderr)
    assert note, partial.stderr  # a cell its worker was running may have committed since the kill
    assert committed_at_kill <= int(note.group(1)) < 32, partial.stderr
    assert shlex.split(note.group(2)) == ["pgsim", "resume", "--store", str(store), "--study", "tiny"]
    ray_dirs = [Path(tempfile.mkdtemp(prefix="pgsim-ray-")) for _ in range(2)]  # short: Ray's socket paths
    resumed = pgsim("resume", "--store", store, "--no-progress", check_rc=0, env={"RAY_TMPDIR": ray_dirs[0]})
    assert "0 failed" in resumed.stdout
    assert list(ray_dirs[0].glob("ray/session_*")), "the resume ran cells on a local Ray cluster of its own"
    clean = tmp_path / "clean"
    pgsim("run", spec, "--store", clean, "--executor", "inprocess", "--no-progress", check_rc=0)
    for table in ("episodes", "train_log"):
        rows = result_rows(store, table)
        assert rows == result_rows(clean, table)
        assert len(rows) == len(set(rows))
    assert len(result_rows(store, "episodes")) == 4 * 2 * (1 + 5) * 4  # trains x budgets x variants x episodes
    whole = pgsim("tables", "--store", store, "--only", "VII", check_rc=0)  # whole: no note
    assert "not whole" not in whole.stderr, whole.stderr
    # a third run finds everything done and runs nothing, without starting a Ray cluster
    again = pgsim("run", spec, "--store", store, "--no-progress", check_rc=0, env={"RAY_TMPDIR": ray_dirs[1]})
    assert "32 already done" in again.stdout and "0 ran" in again.stdout
    assert not list(ray_dirs[1].iterdir())
    for folder in ray_dirs:
        shutil.rmtree(folder, ignore_errors=True)
    counts = json.loads(pgsim("query", "SELECT status, count(*) AS n FROM cells GROUP BY status", "--store", store,
                              "--format", "json", check_rc=0).stdout)
    assert counts == [{"status": "done", "n": 32}]


def test_sigterm_stops_a_run_cleanly_and_resume_finishes_it(tmp_path):
    """`kill PID` (SIGTERM: a batch scheduler's or a container's stop) stops `pgsim run` as Ctrl-C does: exit 130
    with one line saying how to go on, its leases released, the Ray cluster it started gone with it (nothing left
    in its process group), and `pgsim resume` then runs the rest."""
    from pgsim.orchestrator.ledger import Ledger, sqlite_url

    spec = write_spec(tmp_path, methods="[vanilla, pg]", seeds="[0, 1]", budgets="[1024, 2048]")
    store = tmp_path / "store"
    driver = subprocess.Popen(PGSIM + ["run", str(spec), "--store", str(store), "--no-progress"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while len(list((store / "manifests").glob("*.json"))) < 4:
        assert driver.poll() is None, driver.communicate()
        assert time.time() < deadline
        time.sleep(0.05)
    driver.terminate()
    out, err = driver.communicate(timeout=120)
    assert driver.returncode == 130, (out, err)
    assert (f"stopped: the cells committed so far stay in {store}; the ones under way run again with "
            f"`pgsim resume --store {store} --study tiny`") in " ".join(err.split()), err
    deadline = time.time() + 30
    while True:  # the local Ray cluster's processes were the driver's; they go with it
        try:
            os.killpg(driver.pid, 0)
        except ProcessLookupError:
            break
        assert time.time() < deadline, "processes of the stopped run's group outlived it"
        time.sleep(0.2)
    claims = Ledger(sqlite_url(str(store / "ledger.sqlite"))).claims()
    assert not [cell for cell, (holder, _) in claims.items() if holder is not None], claims
    committed = len(list((store / "manifests").glob("*.json")))
    assert 4 <= committed < 32
    resumed = pgsim("resume", "--store", store, "--no-progress", check_rc=0)
    counts = re.search(r"(\d+) already done, (\d+) recovered from the store, (\d+) ran, 0 failed", resumed.stdout)
    assert counts, resumed.stdout  # recovered: committed by a worker before the stopped driver recorded it
    assert int(counts[1]) + int(counts[2]) == committed and int(counts[3]) == 32 - committed, resumed.stdout
    assert len(list((store / "manifests").glob("*.json"))) == 32


def test_failing_cells_are_reported_by_run_status_and_retried_by_resume(tmp_path, awkward_dir):
    spec = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[512]")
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
    assert "study 'toy' is valid: 127 cells (75 train, 50 replay, 2 audit)" in out.stdout


def test_studies_share_a_store_and_its_cells_and_readers_pick_one(tmp_path):
    """A second study asking for a larger budget runs only the cells no study ran yet; every reader shows one
    study (the only one, else --study), and a study name cannot change its cells."""
    store = tmp_path / "store"
    small = write_spec(tmp_path, study="small", methods="[pg]", seeds="[0]", budgets="[512]")
    wider = write_spec(tmp_path, study="wider", methods="[pg]", seeds="[0]", budgets="[512, 1024]")
    first = pgsim("run", small, "--store", store, "--executor", "inprocess", "--no-progress", check_rc=0)
    assert "small: 3 cells — 0 already done" in first.stdout
    query = ["SELECT study, budget, count(*) AS n FROM episodes GROUP BY ALL ORDER BY ALL", "--format", "json"]
    assert json.loads(pgsim("query", *query, "--store", store, check_rc=0).stdout) == [
        {"study": "small", "budget": 512, "n": 24}]  # the only study: no --study needed
    second = pgsim("run", wider, "--store", store, "--executor", "inprocess", "--no-progress", check_rc=0)
    assert "wider: 6 cells — 3 already done, 0 recovered from the store, 3 ran" in second.stdout
    for command in (["query", "SELECT 1"], ["tables"], ["status"], ["verdict", "--method", "pg"], ["resume"]):
        out = pgsim(*command, "--store", store, check_rc=2)
        assert out.stderr.strip() == f"error: store {store} holds several studies (small, wider): pass --study NAME"
    assert json.loads(pgsim("query", *query, "--store", store, "--study", "wider", check_rc=0).stdout) == [
        {"study": "wider", "budget": 512, "n": 24}, {"study": "wider", "budget": 1024, "n": 24}]
    assert "study small (3 cells)" in pgsim("status", "--store", store, "--study", "small", check_rc=0).stdout
    unknown = pgsim("tables", "--store", store, "--study", "nope", check_rc=2)
    assert unknown.stderr.strip() == (f"error: --study 'nope': store {store} has no study of that name; it holds "
                                      "small, wider")
    shared = json.loads(pgsim("query", "SELECT cell_id, count(*) AS n FROM study_cells GROUP BY ALL HAVING n > 1",
                              "--store", store, "--study", "small", "--format", "json", check_rc=0).stdout)
    assert len(shared) == 3  # the 512 segment and its two replays belong to both studies
    changed = write_spec(tmp_path / "..", study="small", methods="[pg]", seeds="[0, 1]", budgets="[512]")
    refused = pgsim("run", changed, "--store", store, "--executor", "inprocess", "--no-progress", check_rc=2)
    line = refused.stderr.strip()
    assert len(line.splitlines()) == 1 and str(small) in line and str(changed) in line and "rename the study" in line
    resumed = pgsim("resume", "--store", store, "--study", "small", "--executor", "inprocess", "--no-progress",
                    check_rc=0)
    assert "small: 3 cells — 3 already done" in resumed.stdout
    # one budget of a study with several: tables, figures and report show that one; another is one line, exit 2
    at_512 = pgsim("tables", "--store", store, "--study", "wider", "--only", "VII", "--format", "csv", "--budget",
                   512, check_rc=0).stdout
    budgets = {line.split(",")[2] for line in at_512.strip().splitlines()[1:]}
    assert budgets == {"512"}, at_512
    for command in (["tables"], ["figures", "--out", tmp_path / "figs"], ["report", "--out", tmp_path / "r.html"]):
        out = pgsim(*command, "--store", store, "--study", "wider", "--budget", 700, check_rc=2)
        assert out.stderr.strip() == ("error: budget 700 steps: study 'wider' has no replay episodes there; it has "
                                      "512 and 1,024 steps (pass one of them to --budget)")
    figures = pgsim("figures", "--out", tmp_path / "figs", "--only", "learning", "--store", store, "--study",
                    "wider", "--budget", 512, check_rc=0)
    assert "learning_curves.png" in figures.stdout
