import subprocess
import sys

import pytest
import yaml

from pgsim.schema.cells import _object_from_fragments, canonical_json, cell_id_of, count_by_kind, expand_cells
from pgsim.schema.spec import SpecError, load_spec, parse_spec

BASE = {
    "study": "s",
    "tasks": ["PointMass1D-v0"],
    "methods": ["vanilla", "pg"],
    "seeds": [0, 1],
    "budgets": [1024],
    "ppo": {"num_envs": 8, "checkpoint_every": 512},  # batch 8 x 64 = 512 = one segment
}


def with_change(path: str, value):
    data = yaml.safe_load(yaml.safe_dump(BASE))
    node = data
    keys = path.split(".")
    for key in keys[:-1]:
        node = node.setdefault(key, {})
    if value is _DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return data


_DELETE = object()

# (change, field the line must name, words it must contain)
MALFORMED = [
    (("colour", "blue"), "colour", "unknown key 'colour'; expected one of study, tasks"),
    (("ppo.lr", 0.1), "ppo.lr", "unknown key 'lr'; expected one of num_envs"),
    (("replay.episode", 3), "replay.episode", "unknown key 'episode'"),
    (("seeds", [0, 0, 1]), "seeds", "duplicate seeds: 0"),
    (("seeds", []), "seeds", "expected at least one seed"),
    (("seeds", ["1"]), "seeds[0]", "valid integer, got '1'"),
    (("seeds", [-1]), "seeds[0]", "greater than or equal to 0"),
    (("tasks", ["PushCubeX-v1"]), "tasks", "unknown task 'PushCubeX-v1'; expected one of PointMass1D-v0"),
    (("tasks", []), "tasks", "expected at least one task"),
    (("tasks", "PointMass1D-v0"), "tasks", "valid list"),
    (("methods", ["vanilla", "ppo-magic"]), "methods", "unknown method 'ppo-magic'; expected one of vanilla"),
    (("methods", []), "methods", "expected at least one method"),
    (("methods", [{"method": "pg", "lambda": -0.1}]), "methods[0].lambda", "greater than or equal to 0, got -0.1"),
    (("methods", [{"method": "pg", "cost": "torque"}]), "methods[0].cost", "unknown cost form 'torque'"),
    (("methods", [{"name": "mine"}]), "methods[0]", "needs both 'name' and 'cost'"),
    (("methods", [{"method": "pg", "lambda": "0.05"}]), "methods[0].lambda", "valid number, got '0.05'"),
    (("methods", ["pg", "pg"]), "methods", "method names repeat: pg"),
    (("methods", [{"method": "dr", "dr": {"scale": [1.4, 0.6]}}]), "methods[0].dr.scale", "0 < low <= high"),
    (("budgets", [1000]), "budgets", "not a checkpoint boundary of the run: budgets must be multiples of "
                                     "ppo.checkpoint_every = 512 (e.g. 512 or 1024)"),
    (("ppo.checkpoint_every", 1000), "ppo.checkpoint_every", "not a multiple of the PPO batch num_envs * num_steps "
                                                             "= 512"),
    (("env.sim_backend", "physx_cuda"), "env.sim_backend", "not supported: pgsim's ManiSkill worker steps one CPU"),
    (("env.sim_backend", "auto"), "env.sim_backend", "use cpu"),
    (("budgets", [0]), "budgets[0]", "greater than 0"),
    (("budgets", [1024, 1024]), "budgets", "duplicate budgets: 1024"),
    (("replay.families", ["nominal", "wind"]), "replay.families", "unknown family 'wind'; expected one of nominal"),
    (("replay.families", ["stable"]), "replay.families", "recorded on every episode"),
    (("replay.families", ["true_friction"]), "replay.families", "does not apply to task 'PointMass1D-v0'"),
    (("replay.families", []), "replay.families", "at least one replay family"),
    (("replay.episodes", 0), "replay.episodes", "greater than 0"),
    (("replay.trajectories", -1), "replay.trajectories", "greater than or equal to 0"),
    (("replay.trajectories", 99), "replay.trajectories", "at most replay.episodes"),
    (("ppo.num_envs", 2.5), "ppo.num_envs", "valid integer, got 2.5"),
    (("ppo.num_minibatches", 3), "ppo", "must divide num_envs * num_steps"),
    (("ppo.gamma", 1.5), "ppo.gamma", "less than or equal to 1"),
    (("study", "my study!"), "study", "letters, digits"),
    (("study", _DELETE), "study", "required field is missing"),
    (("budgets", _DELETE), "budgets", "required field is missing"),
]


@pytest.mark.parametrize(("change", "field", "words"), MALFORMED,
                         ids=[c[0][0] + str(i) for i, c in enumerate(MALFORMED)])
def test_malformed_spec_gives_one_line_naming_file_and_field(tmp_path, change, field, words):
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(with_change(*change)))
    with pytest.raises(SpecError) as info:
        load_spec(path)
    lines = info.value.lines
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{path}: {field}: "), lines[0]
    assert words in lines[0], lines[0]


def test_at_least_twenty_malformed_cases():
    assert len(MALFORMED) >= 20


def test_not_yaml_and_not_a_mapping(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("study: [unclosed\n")
    with pytest.raises(SpecError) as info:
        load_spec(path)
    assert info.value.lines[0].startswith(f"{path}: line ") and "not valid YAML" in info.value.lines[0]
    path.write_text("- just\n- a list\n")
    with pytest.raises(SpecError, match="expected a mapping"):
        load_spec(path)
    with pytest.raises(SpecError, match="cannot read the spec"):
        load_spec(tmp_path / "missing.yaml")


def test_cli_validate_prints_counts_and_errors_without_traceback(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(BASE))
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "validate", str(good)], capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr
    assert "16 cells (8 train, 8 replay)" in out.stdout  # 4 runs x 2 segments; 4 checkpoints x 2 families
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(with_change("seeds", [3, 3])))
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "validate", str(bad)], capture_output=True,
                         text=True)
    assert out.returncode == 2
    assert out.stderr.strip() == f"{bad}: seeds: duplicate seeds: 3"
    assert "Traceback" not in out.stderr


def ids(data) -> list[str]:
    return [cell.cell_id for cell in expand_cells(parse_spec(data))]


def test_cosmetic_changes_keep_ids_and_result_changes_alter_them():
    base = ids(BASE)
    reordered = dict(reversed(list(BASE.items())))
    assert ids(reordered) == base
    spelled_out = {"num_envs": 8, "checkpoint_every": 512, "num_steps": 64, "gamma": 0.8}
    assert ids({**BASE, "ppo": spelled_out}) == base  # defaults spelled out or not
    assert ids({**BASE, "methods": ["vanilla", {"method": "pg", "lambda": 0.05}]}) == base
    assert ids({**BASE, "methods": ["vanilla", {"method": "pg", "lambda": 0.05}]}) == base
    int_lambda = ids({**BASE, "methods": [{"method": "vanilla", "lambda": 0}, "pg"]})
    assert int_lambda == base  # 0 and 0.0 are the same lambda
    for changed in ({**BASE, "methods": ["vanilla", {"method": "pg", "lambda": 0.1}]},
                    {**BASE, "ppo": {**BASE["ppo"], "learning_rate": 0.001}},
                    {**BASE, "ppo": {**BASE["ppo"], "checkpoint_every": 1024}},
                    {**BASE, "env": {"max_episode_steps": 40}},
                    {**BASE, "replay": {"episodes": 7}}):
        assert set(ids(changed)) != set(base)
    assert ids({**BASE, "study": "other"}) == base  # a study is a selection of cells, not part of their identity
    # a new seed adds cells and keeps the old ones
    assert set(base) < set(ids({**BASE, "seeds": [0, 1, 2]}))


def test_fast_ids_equal_reference_hash_of_canonical_cell():
    cells = expand_cells(parse_spec({**BASE, "budgets": [1024, 2048],
                                     "replay": {"families": ["nominal", "action_shift", "action_ood"]}}))
    assert count_by_kind(cells) == {"train": 16, "replay": 24}  # 4 runs x 4 segments of 512 steps
    for cell in cells:
        assert cell.cell_id == cell_id_of(cell.identity)
    assert len({cell.cell_id for cell in cells}) == len(cells)
    fragments = {"b": canonical_json([1, 2]), "a": canonical_json({"y": 1, "x": "q\"uote"})}
    assert _object_from_fragments(fragments) == canonical_json({"b": [1, 2], "a": {"y": 1, "x": "q\"uote"}})


def test_replay_cells_depend_on_their_train_cell():
    cells = expand_cells(parse_spec(BASE))
    train = {cell.cell_id: cell for cell in cells if cell.kind == "train"}
    for cell in cells:
        if cell.kind == "replay":
            (dep,) = cell.deps
            assert train[dep].identity == cell.parent  # the worker checks this hash too
            assert train[dep].identity["budget"] == cell.identity["budget"]
            assert cell.run_id == train[dep].run_id


def test_train_cells_are_segments_chained_along_their_run():
    cells = expand_cells(parse_spec({**BASE, "budgets": [512, 1536]}))
    train = [cell for cell in cells if cell.kind == "train"]
    by_run: dict[str, list] = {}
    for cell in train:
        by_run.setdefault(cell.run_id, []).append(cell)
    assert len(by_run) == 4  # 2 methods x 2 seeds
    for segments in by_run.values():
        assert [cell.identity["budget"] for cell in segments] == [512, 1024, 1536]
        assert segments[0].deps == ()
        assert [cell.deps for cell in segments[1:]] == [(segments[0].cell_id,), (segments[1].cell_id,)]
        assert all(cell.steps == 512 for cell in segments)
    replayed = sorted({cell.identity["budget"] for cell in cells if cell.kind == "replay"})
    assert replayed == [512, 1536]  # 1024 is trained through, not replayed


def test_studies_share_cells_by_content():
    """A smaller budget's cells are a prefix of a larger budget's; another study name changes nothing."""
    short = {cell.cell_id for cell in expand_cells(parse_spec({**BASE, "budgets": [1024]}))}
    long = {cell.cell_id for cell in expand_cells(parse_spec({**BASE, "study": "longer", "budgets": [1024, 2048]}))}
    assert short < long
    grown_methods = expand_cells(parse_spec({**BASE, "methods": ["vanilla", "pg", "l1"]}))
    assert short < {cell.cell_id for cell in grown_methods}


def test_method_resolution_fills_defaults():
    spec = parse_spec({**BASE, "methods": ["dr", {"method": "energy", "lambda": 0.02},
                                           {"method": "dr", "dr": {"scale": [0.6, 1.4], "noise": 0.1}},
                                           {"name": "torque-ish", "cost": "l1", "lambda": 0.1}]})
    resolved = spec.resolved_methods()
    assert resolved[0] == {"name": "dr", "cost": "none", "lambda": 0.0, "dr": {"scale": [0.8, 1.2], "noise": 0.05}}
    assert resolved[1]["name"] == "energy@0.02" and resolved[1]["cost"] == "energy"
    assert resolved[2]["name"] == "dr(dr=0.6-1.4,n=0.1)"
    assert resolved[3] == {"name": "torque-ish", "cost": "l1", "lambda": 0.1, "dr": None}


def test_every_packaged_study_validates():
    from pathlib import Path

    dags = sorted((Path(__file__).resolve().parents[1] / "dags").glob("*.yaml"))
    assert {path.stem for path in dags} >= {"toy", "smoke", "paper-131k", "energy-sweep", "dr-tuning",
                                            "budget-262k", "selection-65k"}
    for path in dags:
        assert expand_cells(load_spec(path))
