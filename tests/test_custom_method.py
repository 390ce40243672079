"""Your own method: `{method: custom, name: N, term: "module:callable", lambda: L}` (schema/custom_term.py).

Toy task, one 512-step segment per run. Term modules are written into tmp folders under names of their own, so no
test sees another's module in sys.modules.
"""

from __future__ import annotations

import hashlib
import uuid
from pathlib import Path

import pytest
from conftest import result_rows, run_in_process, write_spec
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.workers.run import CellError, run_cell

pytestmark = [pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "plausibility_terms.py"
EXAMPLE_TERM = "examples.plausibility_terms:plausibility"
TERM_SOURCE = """\
import numpy as np


def cost(actions, previous_actions, observations):
    return {body}
"""


def term_module(folder: Path, body: str = "np.abs(actions).sum(axis=1)", source: str = TERM_SOURCE) -> str:
    """A module file of its own name in `folder` (which the caller puts on sys.path); returns that name."""
    name = f"pgsim_test_term_{uuid.uuid4().hex[:10]}"
    (folder / f"{name}.py").write_text(source.format(body=body))
    return name


def custom_spec(folder: Path, term: str, lam: float = 0.05, study: str = "custom") -> Path:
    return write_spec(folder, study, seeds="[0]", budgets="[512]",
                      methods=f"[vanilla, {{method: custom, name: mine, term: '{term}', lambda: {lam}}}]")


def train_cells(spec) -> dict[str, object]:
    return {cell.identity["method"]["name"]: cell for cell in expand_cells(spec) if cell.kind == "train"}


def test_the_example_term_changes_training_and_a_rerun_gives_the_same_bits(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))
    spec = load_spec(custom_spec(tmp_path, EXAMPLE_TERM))
    bits = {}
    for run in ("first", "rerun"):
        cells, manifests = run_in_process(spec, tmp_path / run)
        for cell in cells:
            if cell.kind == "train":
                manifest = manifests[cell.cell_id]
                bits[run, cell.identity["method"]["name"]] = (manifest.checkpoints["512"], manifest.resume)
    assert bits["first", "mine"] != bits["first", "vanilla"]  # the plausibility cost moved the policy
    assert bits["first", "mine"] == bits["rerun", "mine"] and bits["first", "vanilla"] == bits["rerun", "vanilla"]
    assert result_rows(tmp_path / "first", "train_log") == result_rows(tmp_path / "rerun", "train_log")
    replayed = [dict(row) for row in result_rows(tmp_path / "first", "episodes") if dict(row)["method"] == "mine"]
    assert replayed and all(row["cost"] == "custom" and row["cost_return"] == 0.0 for row in replayed)


def test_the_cell_id_holds_the_module_source_digest(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    name = term_module(tmp_path)
    path = custom_spec(tmp_path, f"{name}:cost")
    before = train_cells(load_spec(path))
    source = tmp_path / f"{name}.py"
    assert before["mine"].identity["method"]["term"] == {
        "path": f"{name}:cost", "sha256": hashlib.sha256(source.read_bytes()).hexdigest()}
    assert "term" not in before["vanilla"].identity["method"]
    original = source.read_text()
    source.write_text(original + "# a comment is a change of source\n")
    edited = train_cells(load_spec(path))
    assert edited["mine"].cell_id != before["mine"].cell_id and edited["vanilla"].cell_id == before["vanilla"].cell_id
    source.write_text(original)
    assert train_cells(load_spec(path))["mine"].cell_id == before["mine"].cell_id  # content, not history


def test_a_worker_whose_term_code_differs_refuses_the_cell_in_one_line(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    name = term_module(tmp_path)
    cell = train_cells(load_spec(custom_spec(tmp_path, f"{name}:cost")))["mine"]
    (tmp_path / f"{name}.py").write_text(TERM_SOURCE.format(body="2 * np.abs(actions).sum(axis=1)"))
    store = tmp_path / "store"
    with pytest.raises(CellError) as refused:
        run_cell(cell.payload(), str(store))
    message = str(refused.value)
    assert "\n" not in message and message.startswith(f"train cell {cell.cell_id}: term '{name}:cost': the code here")
    assert "is not the code the cell id names" in message
    assert not (store / "manifests").exists() or not list((store / "manifests").rglob("*.json"))


def test_ray_workers_import_the_term_from_their_path_and_check_it(tmp_path, monkeypatch, ray_cluster):
    """A Ray worker imports the term from its own path (here PYTHONPATH in the task's runtime_env; on a cluster the
    image or the job's py_modules) and runs the cell where the file is the driver's, refuses it where it is not."""
    from pgsim.orchestrator.executors import _remote_run_cell

    same, other = tmp_path / "same", tmp_path / "other"
    same.mkdir(), other.mkdir()
    monkeypatch.syspath_prepend(str(same))
    name = term_module(same)
    (other / f"{name}.py").write_text(TERM_SOURCE.format(body="np.square(actions).sum(axis=1)"))
    cell = train_cells(load_spec(custom_spec(tmp_path, f"{name}:cost")))["mine"]
    remote = ray_cluster.remote(_remote_run_cell)
    outcomes = {}
    for folder in (same, other):
        task = remote.options(num_cpus=1, runtime_env={"env_vars": {"PYTHONPATH": str(folder)}})
        outcomes[folder.name] = ray_cluster.get(task.remote(cell.payload(), str(tmp_path / "store"), {}), timeout=300)
    assert outcomes["same"]["manifest"].checkpoints["512"]
    error = outcomes["other"]["error"]
    assert "\n" not in error and "is not the code the cell id names" in error and str(other) in error


def test_a_term_whose_result_is_not_one_cost_per_env_stops_the_cell_in_one_line(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    name = term_module(tmp_path, body="np.abs(actions)[:, [0, 0]]")
    cell = train_cells(load_spec(custom_spec(tmp_path, f"{name}:cost")))["mine"]
    with pytest.raises(CellError) as refused:
        run_cell(cell.payload(), str(tmp_path / "store"))
    assert str(refused.value) == (f"train cell {cell.cell_id}: term '{name}:cost' returned shape (8, 2); expected "
                                  "(8,): one cost per env")


@pytest.mark.parametrize("case, expected", [
    ("missing module", "cannot import module 'pgsim_test_no_such_module' (ModuleNotFoundError: No module named "
                       "'pgsim_test_no_such_module'); install it"),
    ("failing import", "cannot import module '{name}' (ZeroDivisionError: division by zero)"),
    ("missing attribute", "'{name}:nothing': module '{name}' has no attribute 'nothing'"),
    ("not callable", "'{name}:LIMIT' is a float, not a callable; a term is called as term(actions, "
                     "previous_actions, observations) -> (N,) costs"),
    ("two arguments", "'{name}:two' has the signature (actions, previous_actions) (too many positional arguments); "
                      "a term is called as term(actions, previous_actions, observations) -> (N,) costs"),
    ("no colon", "expected 'module:callable' (e.g. 'examples.plausibility_terms:plausibility'), got '{name}'"),
])
def test_validate_refuses_a_term_it_cannot_call_in_one_line(tmp_path, monkeypatch, case, expected):
    monkeypatch.syspath_prepend(str(tmp_path))
    source = TERM_SOURCE + "\nLIMIT = 0.5\n\n\ndef two(actions, previous_actions):\n    return actions[:, 0]\n"
    if case == "failing import":
        source += "\n1 / 0\n"
    name = term_module(tmp_path, source=source)
    term = {"missing module": "pgsim_test_no_such_module:cost", "failing import": f"{name}:cost",
            "missing attribute": f"{name}:nothing", "not callable": f"{name}:LIMIT", "two arguments": f"{name}:two",
            "no colon": name}[case]
    path = custom_spec(tmp_path, term)
    result = CliRunner().invoke(app, ["validate", str(path)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{path}: methods[1].term: {expected.format(name=name)}"), lines
    assert "Traceback" not in result.output


def test_the_worked_example_study_puts_the_term_beside_vanilla_and_the_cheap_controls(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))
    spec = load_spec(REPO / "examples" / "custom-method.yaml")
    methods = {m["name"]: m for m in spec.resolved_methods()}
    assert list(methods) == ["vanilla", "pg", "l1", "energy", "plausibility"] and spec.tasks == ["PushCube-v1"]
    assert methods["plausibility"]["term"] == {"path": EXAMPLE_TERM,
                                               "sha256": hashlib.sha256(EXAMPLE.read_bytes()).hexdigest()}
    assert spec.seeds == [0, 1, 2, 3, 4] and spec.budgets == [131072]
