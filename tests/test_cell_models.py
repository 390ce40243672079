"""Typed cells (schema/cell_models.py): every cell of every shipped spec types and emits exactly the identity its
id hashes; manifests read and write byte for byte; workers read cells by attribute."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest
from conftest import tiny_spec
from pydantic import ValidationError

from pgsim.schema.cell_models import (
    AuditIdentity,
    CellPayload,
    Manifest,
    ReplayIdentity,
    TrainIdentity,
    identity_model,
    manifest_json,
)
from pgsim.schema.cells import cell_id_of, expand_cells, noop_cell
from pgsim.schema.spec import load_spec, parse_spec_text

ROOT = Path(__file__).resolve().parents[1]
SPECS = sorted([*ROOT.glob("dags/*.yaml"), *ROOT.glob("examples/*.yaml")])


@pytest.mark.parametrize("path", SPECS, ids=lambda path: f"{path.parent.name}/{path.name}")
def test_every_cell_of_every_shipped_spec_types_to_its_own_id(path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "examples"))  # the custom method's term module
    cells = expand_cells(load_spec(path))
    kinds = {cell.kind for cell in cells}
    for cell in cells:
        typed = identity_model(cell.identity)
        assert typed.canonical() == cell.identity, cell.cell_id  # the same JSON data, key for key
        assert cell_id_of(typed.canonical()) == cell.cell_id
        payload = cell.payload()
        assert payload.identity == typed and payload.kind == cell.kind
        if cell.kind == "replay":
            assert payload.train.canonical() == cell.parent and cell_id_of(cell.parent) == typed.train_cell_id
    assert "train" in kinds and "replay" in kinds


def test_defaults_live_in_the_models_and_stay_out_of_the_identity():
    spec = parse_spec_text(tiny_spec(), "tiny.yaml")
    replay = next(cell for cell in expand_cells(spec) if cell.kind == "replay" and cell.identity["family"] != "nominal")
    typed = identity_model(replay.identity)
    assert isinstance(typed, ReplayIdentity)
    assert (typed.policy, typed.horizon, typed.trajectories, typed.paired_draws) == ("mean", "full", 0, False)
    assert not {"policy", "horizon", "trajectories", "paired_draws", "frames", "audit"} & set(typed.canonical())
    shifted = next(variant for variant in typed.variants if variant.scale != 1.0)
    assert shifted.physics == {} and shifted.noise == 0.0 and "linear_damping" not in shifted.model_dump()
    sampled = typed.model_copy(update={"policy": "sample", "paired_draws": True})
    assert sampled.canonical()["policy"] == "sample" and sampled.canonical()["paired_draws"] is True


def test_an_identity_that_is_not_a_cell_is_refused_by_name():
    spec = load_spec(ROOT / "dags" / "toy.yaml")
    train = next(cell for cell in expand_cells(spec) if cell.kind == "train")
    with pytest.raises(ValidationError, match="budget"):
        TrainIdentity.model_validate({**train.identity, "budget": "65536"})  # strict: a string is not a budget
    with pytest.raises(ValidationError, match="Extra inputs"):
        TrainIdentity.model_validate({**train.identity, "stepper": "lean"})  # how a cell runs is not its identity
    with pytest.raises(ValidationError):
        CellPayload.model_validate({"cell_id": "x", "kind": "train", "identity": {"kind": "nothing"}})
    assert isinstance(identity_model(noop_cell(3).identity), type(identity_model(noop_cell(4).identity)))


def test_committed_manifests_read_and_write_byte_for_byte():
    manifests = sorted((ROOT / "results" / "paper" / "manifests").glob("*.json"))
    assert manifests, "results/paper has no manifests"
    kinds = set()
    for path in manifests[:: max(1, len(manifests) // 300)] + manifests[-5:]:
        text = path.read_text()
        manifest = Manifest.model_validate_json(text)
        kinds.add(manifest.kind)
        assert manifest_json(manifest) == text
        assert manifest.cell_id == path.stem
        if manifest.kind == "train":
            assert manifest.resume is not None and len(manifest.checkpoints) == 1
            budget = next(iter(manifest.checkpoints))
            assert manifest.checkpoint_at(int(budget)) == manifest.checkpoints[budget]
            with pytest.raises(LookupError, match="no checkpoint at 1 steps"):
                manifest.checkpoint_at(1)
    assert {"train", "replay"} <= kinds


def test_a_manifest_keeps_only_what_it_was_given():
    manifest = Manifest(cell_id="c", kind="replay", parts=["episodes/x.parquet"], rows=3)
    assert json.loads(manifest_json(manifest)) == {"cell_id": "c", "kind": "replay", "parts": ["episodes/x.parquet"],
                                                   "rows": 3}
    assert manifest.notes == [] and manifest.resume is None  # read defaults, never written


CELL_NAMES = {"identity", "payload", "cell", "train", "train_identity", "segment", "variant", "audit", "manifest",
              "train_manifest", "frames"}


def test_workers_read_cells_by_attribute_not_by_string_key():
    """No worker module subscripts (or .get()s) a cell, identity, variant or manifest by a string key: they are
    typed, so a default is stated once, in schema/cell_models.py."""
    found = []
    for path in sorted((ROOT / "workers").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            target, key = None, None
            if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant):
                target, key = node.value, node.slice.value
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
                  and node.args and isinstance(node.args[0], ast.Constant)):
                target, key = node.func.value, node.args[0].value
            if isinstance(target, ast.Name) and target.id in CELL_NAMES and isinstance(key, str):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} {target.id}[{key!r}]")
    assert not found, found


def test_the_audit_and_replay_models_name_what_the_workers_use():
    spec = load_spec(ROOT / "dags" / "selection-65k.yaml")
    cells = expand_cells(spec)
    audited = next(identity_model(c.identity) for c in cells if c.kind == "replay" and "audit" in c.identity)
    assert isinstance(audited, ReplayIdentity) and audited.audit is not None
    assert audited.render_size == audited.audit.size
    audit = next(identity_model(c.identity) for c in cells if c.kind == "audit")
    assert isinstance(audit, AuditIdentity) and set(audit.fit) <= set(audit.scored)
