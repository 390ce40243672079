"""The committed result store (results/paper) is what its cells' ids say: three of its cells, rerun here from the
study spec the store recorded, give the committed bytes again (one train segment: its checkpoint and resume state
digests and train_log rows; two replays of committed checkpoints: their episodes rows). ManiSkill CPU sim, ~1 min.

Bits are per numeric environment (docs/architecture.md, "Determinism"): the cells were computed on an Intel AVX-512
Xeon, and an AMD EPYC (AVX2) gives other bits for the same ids (training from the first PPO update on, in the 7th digit
of policy_loss; replays of one checkpoint in every episode). So the reference of each environment is recorded in
tests/committed_reruns.json, the store's own environment's entry being the store's bytes (checked here); on a machine
whose environment has no entry the test fails and says how to add one (`.venv/bin/python tests/test_committed_store.py
--record`, after checking why it differs).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest
from conftest import read_part, rows_without_timing

from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import parse_spec
from pgsim.store.files import Store
from pgsim.workers.run import run_cell

pytestmark = [pytest.mark.sim]

PAPER = Path(__file__).resolve().parents[1] / "results" / "paper"
STUDY = "paper-131k"
REFERENCE = Path(__file__).with_name("committed_reruns.json")
TRAIN = ("PushCube-v1", "energy", 0, 32768)  # a run's first segment: no resume state needed
REPLAYS = [("PushCube-v1", "pg", 0, "nominal"), ("PushCube-v1", "vanilla", 1, "friction_proxy")]


@pytest.fixture(scope="module")
def committed():
    import yaml

    store = Store(str(PAPER))
    text, _ = store.study_spec(STUDY)
    cells = expand_cells(parse_spec(yaml.safe_load(text)))
    return store, {cell.cell_id: cell for cell in cells}


def pick(cells, kind: str, task: str, method: str, seed: int, **identity):
    """The one cell of the recorded study with these settings (train: `budget`; replay: `family`)."""
    found = [c for c in cells.values() if c.kind == kind and c.train["task"] == task
             and c.train["method"]["name"] == method and c.train["seed"] == seed
             and all(c.identity[key] == value for key, value in identity.items())]
    assert len(found) == 1, (kind, task, method, seed, identity, len(found))
    return found[0]


def committed_rows(store: Store, manifest: Manifest, table: str) -> list[tuple]:
    """The rows of a manifest's parts of `table`: parts are named inside the store (manifests written before that
    name the absolute path the store had then: the part of it from the table's folder on is the same)."""
    inside = [p[p.index(f"{table}/"):] for p in manifest.parts if f"{table}/" in p]
    assert inside, (manifest.cell_id, table)
    return rows_without_timing((read_part(store.paths.join(p)) for p in inside), table, as_recorded=True)


def local_rows(root: Path, manifest: Manifest, table: str) -> list[tuple]:
    return committed_rows(Store(str(root)), manifest, table)


def digest(rows: list[tuple]) -> str:
    return hashlib.sha256(repr(rows).encode()).hexdigest()


def rerun_train(store: Store, cells, root: Path) -> tuple[str, dict]:
    task, method, seed, budget = TRAIN
    cell = pick(cells, "train", task, method, seed, budget=budget)
    assert store.read_manifest(cell.cell_id) is not None, "results/paper lacks the segment this test reruns"
    manifest = run_cell(cell.payload(), str(root), {})
    return cell.cell_id, {"checkpoint": manifest.checkpoint_at(budget), "resume": manifest.resume,
                          "train_log": digest(local_rows(root, manifest, "train_log"))}


def rerun_replay(store: Store, cells, root: Path, task, method, seed, family) -> tuple[str, dict]:
    cell = pick(cells, "replay", task, method, seed, family=family, budget=131072)
    recorded, train_manifest = store.read_manifest(cell.cell_id), store.read_manifest(cell.identity["train_cell_id"])
    assert recorded is not None and train_manifest is not None, "results/paper lacks the replay this test reruns"
    Store(str(root)).put_artifact(store.get_artifact(recorded.checkpoint))  # the committed checkpoint only
    manifest = run_cell(cell.payload(), str(root), {cell.identity["train_cell_id"]: train_manifest})
    assert manifest.checkpoint == recorded.checkpoint and manifest.rows == recorded.rows
    # The rerun writes episodes.cost_scale, which the committed parts predate (schema.tables.ADDED_COLUMNS): the
    # digest covers the recorded columns, and the new column holds the run's cost scale.
    parts = [part[part.index("episodes/"):] for part in manifest.parts if "episodes/" in part]
    scales = {scale for part in parts for scale in read_part(root / part).column("cost_scale").to_pylist()}
    assert scales == {cell.payload().train.method.cost_scale} == {"step"}
    return cell.cell_id, {"episodes": digest(local_rows(root, manifest, "episodes"))}


def committed_digests(store: Store, cell_id: str) -> tuple[str, dict]:
    """(the environment label the cell was computed in, its committed bytes' digests)."""
    from pgsim.arithmetic import environment_label

    manifest = store.read_manifest(cell_id)
    assert manifest is not None, f"results/paper lacks cell {cell_id}"
    if manifest.kind == "train":
        (checkpoint,) = manifest.checkpoints.values()
        found = {"checkpoint": checkpoint, "resume": manifest.resume,
                 "train_log": digest(committed_rows(store, manifest, "train_log"))}
    else:
        found = {"episodes": digest(committed_rows(store, manifest, "episodes"))}
    return environment_label(manifest.numeric_env), found


def reference() -> dict[str, dict[str, dict]]:
    return json.loads(REFERENCE.read_text())["environments"] if REFERENCE.exists() else {}


def test_the_reference_of_the_stores_own_environment_is_the_store(committed):
    store, cells = committed
    recorded = reference()
    ids = [pick(cells, "train", *TRAIN[:3], budget=TRAIN[3]).cell_id]
    ids += [pick(cells, "replay", t, m, s, family=f, budget=131072).cell_id for t, m, s, f in REPLAYS]
    for cell_id in ids:
        label, found = committed_digests(store, cell_id)
        assert recorded.get(label, {}).get(cell_id) == found, (
            f"{REFERENCE.name} has no entry equal to the committed bytes of cell {cell_id} ({label})")


def _this_environment() -> tuple[str, dict[str, dict]]:
    from pgsim.arithmetic import environment_label, numeric_environment

    label = environment_label(numeric_environment())
    entry = reference().get(label)
    assert entry is not None, (
        f"no committed rerun reference for this machine's numeric environment ({label}); the environments "
        f"recorded are: {'; '.join(reference())}. Rerunning committed cells here cannot be checked bit for bit: "
        "find out what differs (scripts/arith_fingerprint.py), then record it with "
        "`.venv/bin/python tests/test_committed_store.py --record`")
    return label, entry


def test_a_committed_train_segment_reruns_to_its_environments_bytes(committed, tmp_path):
    label, entry = _this_environment()
    cell_id, got = rerun_train(*committed, tmp_path)
    assert got == entry[cell_id], f"train cell {cell_id} on {label}"


@pytest.mark.parametrize("replay", REPLAYS, ids=["-".join(map(str, r)) for r in REPLAYS])
def test_a_committed_replay_reruns_to_its_environments_rows(committed, tmp_path, replay):
    label, entry = _this_environment()
    cell_id, got = rerun_replay(*committed, tmp_path, *replay)
    assert got == entry[cell_id], f"replay cell {cell_id} on {label}"


def record() -> None:
    """Add this machine's environment (the reruns' digests) and the store's own environments to the reference."""
    import tempfile

    import yaml

    from pgsim.arithmetic import environment_label, numeric_environment

    store = Store(str(PAPER))
    text, _ = store.study_spec(STUDY)
    cells = {cell.cell_id: cell for cell in expand_cells(parse_spec(yaml.safe_load(text)))}
    environments = reference()
    mine = environments.setdefault(environment_label(numeric_environment()), {})
    with tempfile.TemporaryDirectory() as folder:
        cell_id, found = rerun_train(store, cells, Path(folder, "train"))
        mine[cell_id] = found
        for index, replay in enumerate(REPLAYS):
            cell_id, found = rerun_replay(store, cells, Path(folder, f"replay{index}"), *replay)
            mine[cell_id] = found
    for cell_id in list(mine):
        label, found = committed_digests(store, cell_id)
        environments.setdefault(label, {})[cell_id] = found
    REFERENCE.write_text(json.dumps({"environments": environments}, indent=1, sort_keys=True) + "\n")
    print(f"{REFERENCE}: {len(environments)} environments")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).parent))
    if sys.argv[1:] != ["--record"]:
        sys.exit("usage: tests/test_committed_store.py --record")
    record()
