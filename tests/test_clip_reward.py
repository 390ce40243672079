"""The CLIP-reward baseline (Table XXII): a visual cost in the PPO reward, measured against a manifold an audit cell of
the study fits first. Toy task, frame_diff encoder, 32 px frames, one 512-step segment per run."""

from __future__ import annotations

import hashlib
import json

import pytest
import yaml
from conftest import result_rows, run_in_process, tiny_spec
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app
from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import expand_cells
from pgsim.schema.registry import LIGHT_MESH_DIGEST
from pgsim.schema.spec import ResolvedMethod, load_spec
from pgsim.workers.run import CellError
from pgsim.workers.visual_reward import load_visual_inputs

pytestmark = [pytest.mark.slow]

MANIFOLD = "manifold: {method: vanilla, budget: 512}"
METHODS = (f"[vanilla, {{method: clip_reward, name: cr, lambda: 0.5, stride: 5, {MANIFOLD}}}, "
           f"{{method: clip_reward, name: cr-off, lambda: 0, stride: 5, {MANIFOLD}}}]")
AUDIT = """
audit:
  encoder: frame_diff
  size: 32
  every: 5
"""
# A learning rate at which vanilla's 512-step checkpoint already reaches the goal band: the manifold needs
# successful nominal episodes.
def spec_text(methods: list) -> str:
    return tiny_spec("visual", methods=methods, seeds=[0], budgets=[512],
                     replay={"families": ["nominal"]}, ppo={"learning_rate": 0.003, "gamma": 0.99})


def visual_spec(folder, methods: str = METHODS, extra: str = AUDIT):
    path = folder / "visual.yaml"
    path.write_text(spec_text(yaml.safe_load(methods)) + extra)
    return path


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def test_visual_train_cells_depend_on_the_manifold_audit_of_the_named_method(tmp_path):
    cells = expand_cells(load_spec(visual_spec(tmp_path)))
    by_id = {cell.cell_id: cell for cell in cells}
    vanilla_nominal = sorted(cell.cell_id for cell in cells if cell.kind == "replay"
                             and cell.parent["method"]["name"] == "vanilla" and cell.identity["family"] == "nominal")
    for cell in cells:
        if cell.kind == "train" and cell.identity["method"]["cost"] == "visual":
            visual = cell.identity["method"]["visual"]
            manifold = by_id[visual["manifold_cell_id"]]
            assert cell.deps == (manifold.cell_id,)  # the first (only) segment: no previous one
            assert manifold.kind == "audit" and manifold.identity["fit"] == manifold.identity["scored"] == \
                vanilla_nominal
            assert visual == {"stride": 5, "encoder": "frame_diff", "weights": None, "size": 32, "batch": 32,
                              "manifold_cell_id": manifold.cell_id, "meshes": f"light:{LIGHT_MESH_DIGEST}"}
            assert list(by_id).index(manifold.cell_id) < list(by_id).index(cell.cell_id)  # dependency order
    plain = ResolvedMethod.model_validate({"name": "pg", "cost": "norm", "lambda": 0.05, "dr": None})
    assert "visual" not in plain.model_dump(by_alias=True)  # other methods' canonical form is unchanged


def test_the_visual_term_changes_training_and_a_rerun_gives_the_same_bits(tmp_path):
    spec = load_spec(visual_spec(tmp_path))
    checkpoints, visual_logs = {}, {}
    for name in ("first", "rerun"):
        cells, manifests = run_in_process(spec, tmp_path / name)
        for cell in cells:
            if cell.kind == "train":
                manifest = manifests[cell.cell_id]
                checkpoints[name, cell.identity["method"]["name"]] = (
                    next(iter(manifest.checkpoints.values())), manifest.resume)
                visual_logs[name, cell.identity["method"]["name"]] = [
                    {key: value for key, value in row.items() if key not in ("visual_s", "visual_render_s")}
                    for row in manifest.visual or []]
    vanilla, scored, zero = (checkpoints["first", name] for name in ("vanilla", "cr", "cr-off"))
    assert scored != vanilla  # lambda 0.5 x the visual cost moved the policy
    assert zero == vanilla  # lambda 0: rendering and scoring frames leave the simulation and the draws untouched
    for name in ("vanilla", "cr", "cr-off"):
        assert checkpoints["first", name] == checkpoints["rerun", name]
        assert visual_logs["first", name] == visual_logs["rerun", name]
    assert result_rows(tmp_path / "first", "train_log") == result_rows(tmp_path / "rerun", "train_log")
    log = visual_logs["first", "cr"]
    assert [row["iteration"] for row in log] == [1, 2] and visual_logs["first", "vanilla"] == []
    # 8 envs: reset frames unscored; steps 5, 10, ... of 50-step episodes scored: 6 per env in 32 steps, 4 after
    assert [row["visual_frames"] for row in log] == [48, 40]
    assert log[0]["visual_cost"] is None and log[1]["visual_cost"] > 0  # no episode ends in the first 32 steps
    # the visual methods' replays are audited like any other
    replays = [row for row in map(dict, result_rows(tmp_path / "first", "episodes")) if row["method"] == "cr"]
    assert replays and all(row["cost"] == "visual" and row["cost_return"] == 0.0 for row in replays)


def test_a_manifold_the_audit_could_not_fit_stops_the_train_cell_in_one_line(tmp_path):
    cell = next(c for c in expand_cells(load_spec(visual_spec(tmp_path))) if c.identity.get("method", {}).get("name")
                == "cr")
    method = ResolvedMethod.model_validate(cell.identity["method"])
    audit_id = method.visual.manifold_cell_id
    from pgsim.store.files import Store

    store = Store(str(tmp_path / "store"))
    with pytest.raises(CellError) as missing:
        load_visual_inputs(method, cell.payload(), store, {})
    assert f"audit cell {audit_id} has no committed manifest" in str(missing.value)
    empty = {audit_id: Manifest(cell_id=audit_id, kind="audit", manifold=None,
                                notes=["no successful nominal episode to fit"])}
    with pytest.raises(CellError) as unfit:
        load_visual_inputs(method, cell.payload(), store, empty)
    message = str(unfit.value)
    assert "\n" not in message and "fit no manifold (no successful nominal episode to fit)" in message
    assert "manifold: {method, budget}" in message


@pytest.mark.parametrize("methods, extra, expected", [
    (METHODS, "", "methods[1].manifold: method 'cr' scores frames against a manifold the audit fits: add an audit: "
                  "section"),
    ("[vanilla, {method: clip_reward, manifold: {method: pg, budget: 512}}]", AUDIT,
     "methods[1].manifold.method: 'pg' is not among the study's methods without a visual cost (vanilla)"),
    ("[vanilla, {method: clip_reward, manifold: {method: vanilla, budget: 1024}}]", AUDIT,
     "methods[1].manifold.budget: 1024 is not among the study's budgets (512)"),
    ("[vanilla, {method: clip_reward}]", AUDIT, "methods[1]: a visual cost is measured against a manifold"),
    ("[vanilla, clip_reward]", AUDIT, "methods: method 'clip_reward' needs a manifold"),
    ("[vanilla, {method: pg, stride: 5}]", AUDIT, "methods[1]: stride and manifold belong to a visual cost"),
])
def test_validate_names_what_a_visual_method_lacks_in_one_line(tmp_path, methods, extra, expected):
    path = visual_spec(tmp_path, methods=methods, extra=extra)
    result = CliRunner().invoke(app, ["validate", str(path)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{path}: {expected}"), lines
    assert "Traceback" not in result.output


def test_the_packaged_clip_reward_study_holds_table_xxii():
    from pathlib import Path

    spec = load_spec(Path(__file__).resolve().parents[1] / "dags" / "clip-reward.yaml")
    methods = {m["name"]: m for m in spec.resolved_methods()}
    assert {"vanilla", "smooth", "dr", "pg"} < set(methods) and spec.seeds == [0, 1, 2]
    assert [(m["lambda"], m["visual"]) for name, m in methods.items() if "visual" in m] == [
        (alpha, {"stride": 10, "manifold": {"method": "pg", "budget": 131072}}) for alpha in (0.05, 0.1, 0.5)]
    cells = expand_cells(spec)
    manifold_ids = {json.dumps(c.identity["method"]["visual"]["manifold_cell_id"]) for c in cells
                    if c.kind == "train" and "visual" in c.identity["method"]}
    assert len(manifold_ids) == 1  # one manifold (pg at 131k) for all three alphas and seeds


def test_a_clip_visual_method_carries_the_weights_digest_and_where_the_file_is(tmp_path):
    weights = tmp_path / "clip weights.pt"
    weights.write_bytes(b"stand-in bytes: expansion hashes the file, it does not load it")
    spec = load_spec(visual_spec(tmp_path, extra=f"\naudit: {{encoder: clip, clip_checkpoint: '{weights}'}}\n"))
    train = [c for c in expand_cells(spec) if c.kind == "train" and "visual" in c.identity["method"]]
    assert train and all(c.locations == {"clip_checkpoint": str(weights)} for c in train)
    expected = f"ViT-B-32:{digest(weights.read_bytes())}"
    assert all(c.identity["method"]["visual"]["weights"] == expected for c in train)
    plain = [c for c in expand_cells(spec) if c.kind == "train" and "visual" not in c.identity["method"]]
    assert plain and all(c.locations is None for c in plain)
