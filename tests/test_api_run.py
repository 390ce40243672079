"""`pgsim.validate / plan / run / resume`: a notebook runs a study through the same use cases as the CLI (the
service layer), with its results, its progress and its one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import tiny_spec

import pgsim
from pgsim.errors import PgsimError, SpecError
from pgsim.orchestrator.service import Study
from pgsim.schema.cells import expand_cells
from pgsim.store.paths import StoreError

pytestmark = pytest.mark.slow


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pgsim.orchestrator", *map(str, args)], capture_output=True,
                          text=True, timeout=600)


def test_validate_plan_run_and_resume_from_python(tmp_path, capsys):
    spec_path = tmp_path / "tiny.yaml"
    spec_path.write_text(tiny_spec("api-run", seeds=[0], budgets=[512]))
    study = pgsim.validate(spec_path)
    assert isinstance(study, Study) and study.name == "api-run"
    cells = expand_cells(study.spec)
    store = tmp_path / "store"

    before = pgsim.plan(spec_path, store=str(store))
    planned = cli("plan", spec_path, "--store", store, "--format", "json")
    assert planned.returncode == 0, planned.stderr
    assert json.loads(planned.stdout) == json.loads(json.dumps(before.as_dict()))  # the CLI's plan, as data
    assert before.estimate.distinct.total == len(cells) and before.estimate.distinct.committed == 0

    summary = pgsim.run(spec_path, store=str(store), executor="inprocess")
    assert summary.ok and summary.done == len(cells) and summary.skipped == 0
    assert "api-run" in capsys.readouterr().out  # the progress bar, labelled with the study
    after = pgsim.plan([spec_path], store=str(store))
    assert after.estimate.distinct.committed == len(cells) and after.estimate.distinct.core_seconds == 0

    again = pgsim.resume(str(store), executor="inprocess", progress=False)
    assert again.ok and again.skipped == len(cells) and again.done == 0
    with pgsim.open_store(str(store)) as opened:  # what ran reads as the CLI reads it
        (count,) = opened.sql("SELECT count(*) AS n FROM episodes").column("n").to_pylist()
    assert count == sum(c.identity["episodes"] * len(c.identity["variants"]) for c in cells if c.kind == "replay")


def test_errors_are_raised_as_one_line_pgsim_errors(tmp_path):
    with pytest.raises(SpecError) as missing:
        pgsim.validate(tmp_path / "missing.yaml")
    assert len(missing.value.lines) == 1 and "missing.yaml" in missing.value.lines[0]
    bad = tmp_path / "bad.yaml"
    bad.write_text(tiny_spec("bad", seeds=[0], budgets=[500]))
    with pytest.raises(SpecError, match="budgets"):
        pgsim.run(bad, store=str(tmp_path / "store"), executor="inprocess")
    assert not (tmp_path / "store").exists()  # refused before anything was written
    with pytest.raises(StoreError, match="does not exist"):
        pgsim.resume(str(tmp_path / "nothing"))
    good = tmp_path / "good.yaml"
    good.write_text(tiny_spec("good", seeds=[0], budgets=[512]))
    with pytest.raises(PgsimError, match="--executor 'slurm'"):
        pgsim.run(good, store=str(tmp_path / "store"), executor="slurm")
