"""A training run is a prefix that can be extended: budgets are checkpoints along one run, and a run extended
study by study, killed and resumed, or resumed past a corrupt resume state, commits the same bytes as one
uninterrupted run (timing columns aside)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import result_rows, write_spec

from pgsim.orchestrator.ledger import Ledger, sqlite_url
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec

pytestmark = [pytest.mark.cluster]


def pgsim(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pgsim.orchestrator", *args], capture_output=True, text=True,
                          timeout=600, env={**os.environ, **(env or {})})


def run_study(spec: Path, store: Path, **env: str) -> str:
    out = pgsim("run", str(spec), "--store", str(store), "--executor", "inprocess", "--no-progress", env=env)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def manifests(store: Path) -> dict[str, dict]:
    return {path.stem: json.loads(path.read_text()) for path in (store / "manifests").glob("*.json")}


def train_outputs(store: Path, spec: Path) -> dict[str, tuple]:
    """(checkpoint digests, resume digest) of every train cell of the spec, by cell id."""
    found = manifests(store)
    return {cell.cell_id: (found[cell.cell_id]["checkpoints"], found[cell.cell_id]["resume"])
            for cell in expand_cells(load_spec(spec)) if cell.kind == "train"}


def rows_of(store: Path, table: str, cell_ids: set[str]) -> list[tuple]:
    return [row for row in result_rows(store, table) if dict(row)["cell_id"] in cell_ids]


def test_extending_a_run_study_by_study_equals_one_uninterrupted_run(tmp_path):
    specs = {budget: write_spec(tmp_path, study=f"to-{budget}", methods="[pg]", seeds="[0]", budgets=f"[{budget}]")
             for budget in (512, 1024, 1536)}
    extended, fresh = tmp_path / "extended", tmp_path / "fresh"
    outputs = [run_study(specs[budget], extended) for budget in (512, 1024, 1536)]
    # each study trains one new 512-step segment and finds the earlier ones done
    assert "to-1024: 4 cells — 1 already done" in outputs[1], outputs[1]
    assert "to-1536: 5 cells — 2 already done" in outputs[2], outputs[2]
    run_study(specs[1536], fresh)

    assert train_outputs(extended, specs[1536]) == train_outputs(fresh, specs[1536])
    cells = {cell.cell_id for cell in expand_cells(load_spec(specs[1536]))}
    for table in ("train_log", "episodes"):
        rows = rows_of(fresh, table, cells)
        assert rows and rows_of(extended, table, cells) == rows
    steps = sorted(dict(row)["step"] for row in rows_of(extended, "train_log", cells))
    assert steps == list(range(256, 1537, 256))  # six iterations of 256 steps, each logged once


def test_killed_train_cell_resumes_from_its_last_checkpoint(tmp_path):
    spec = write_spec(tmp_path, study="killed", methods="[vanilla]", seeds="[1]", budgets="[49152]",
                      extra="")
    spec.write_text(spec.read_text().replace("checkpoint_every: 512", "checkpoint_every: 16384"))
    train = [cell for cell in expand_cells(load_spec(spec)) if cell.kind == "train"]
    assert len(train) == 3
    store = tmp_path / "store"
    driver = subprocess.Popen([sys.executable, "-m", "pgsim.orchestrator", "run", str(spec), "--store", str(store),
                               "--executor", "inprocess", "--no-progress"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env={**os.environ, "PGSIM_LEASE_TTL_S": "2"})
    try:
        second = store / "attempts" / train[1].cell_id
        deadline = time.monotonic() + 300
        while not (second.is_dir() and any(second.iterdir())):
            assert driver.poll() is None and time.monotonic() < deadline, "the second segment never started"
            time.sleep(0.02)
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=30)
    finally:
        if driver.poll() is None:
            driver.kill()
    done = manifests(store)
    assert train[0].cell_id in done and train[1].cell_id not in done  # killed inside the second segment

    output = run_study(spec, store, PGSIM_LEASE_TTL_S="2")
    assert "1 already done" in output, output
    fresh = tmp_path / "fresh"
    run_study(spec, fresh)
    assert train_outputs(store, spec) == train_outputs(fresh, spec)
    ids = {cell.cell_id for cell in expand_cells(load_spec(spec))}
    for table in ("train_log", "episodes"):
        assert rows_of(store, table, ids) == rows_of(fresh, table, ids)


def test_corrupt_or_missing_resume_state_retrains_from_the_last_good_one(tmp_path):
    short = write_spec(tmp_path, study="short", methods="[energy]", seeds="[2]", budgets="[1536]")
    longer = write_spec(tmp_path, study="longer", methods="[energy]", seeds="[2]", budgets="[2048]")
    store, fresh = tmp_path / "store", tmp_path / "fresh"
    run_study(short, store)
    train = [cell for cell in expand_cells(load_spec(longer)) if cell.kind == "train"]
    done = manifests(store)
    # the resume state of the third segment is corrupt, the second's is lost
    third = done[train[2].cell_id]["resume"]
    third_path = store / "artifacts" / "sha256" / third[:2] / third
    original = third_path.read_bytes()
    third_path.write_bytes(original[:100] + bytes([original[100] ^ 0xFF]) + original[101:])
    second = done[train[1].cell_id]["resume"]
    (store / "artifacts" / "sha256" / second[:2] / second).unlink()

    run_study(longer, store)
    run_study(longer, fresh)
    assert train_outputs(store, longer) == train_outputs(fresh, longer)
    ids = {cell.cell_id for cell in expand_cells(load_spec(longer))}
    assert rows_of(store, "episodes", ids) == rows_of(fresh, "episodes", ids)
    # the ledger says what happened, and the corrupt state was put back as the bytes its cell committed
    notes = Ledger(sqlite_url(store / "ledger.sqlite")).manifests([train[3].cell_id])[train[3].cell_id].notes
    text = " | ".join(notes)
    assert f"resume state of train cell {train[2].cell_id} (step 1536) not used" in text and "corrupt" in text
    assert f"train cell {train[1].cell_id} (step 1024) not used" in text and "missing" in text
    assert f"recomputed step 1536 and restored the resume state of train cell {train[2].cell_id}" in text
    assert hashlib.sha256(third_path.read_bytes()).hexdigest() == third
    status = pgsim("status", "--store", str(store), "--study", "longer")
    assert status.returncode == 0 and f"note train {train[3].cell_id}:" in status.stdout, status.stdout
    assert f"recomputed step 1536 and restored the resume state of train cell {train[2].cell_id}" in status.stdout
