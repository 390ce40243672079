"""`pgsim prune`: a store without its resume states reads the same numbers, and a later budget of a pruned run
retrains it from step 0 to the very bytes an unpruned store continues to (the toy, in process)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import result_rows, write_spec
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app
from pgsim.store.files import Store

pytestmark = [pytest.mark.slow]  # toy training, in process: ~20 s


def pgsim(*args: str):
    result = CliRunner().invoke(app, list(args))
    return result


def run(spec, store) -> None:
    result = pgsim("run", str(spec), "--store", str(store), "--executor", "inprocess", "--no-progress")
    assert result.exit_code == 0, result.output


def train_manifests(store) -> dict:
    return {m.cell_id: m for m in Store(str(store)).manifests() if m.kind == "train"}


def test_a_pruned_store_reads_the_same_and_retrains_a_longer_budget_to_the_same_bytes(tmp_path):
    short = write_spec(tmp_path, "short", methods="[pg]", seeds="[0, 1]", budgets="[512]")
    longer = write_spec(tmp_path, "longer", methods="[pg]", seeds="[0, 1]", budgets="[512, 1024]")
    pruned, kept = tmp_path / "pruned", tmp_path / "kept"
    run(short, pruned)
    shutil.copytree(pruned, kept)
    before = pgsim("tables", "--store", str(pruned), "--only", "VII", "--format", "csv")
    assert before.exit_code == 0, before.output

    states = {m.resume for m in train_manifests(pruned).values()}
    assert len(states) == 2 and all(Store(str(pruned)).artifact_size(d) for d in states)
    dry = pgsim("prune", "--store", str(pruned), "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert "would remove 2 resume states" in dry.output and "of 2 train cells" in dry.output
    assert all(Store(str(pruned)).artifact_size(d) for d in states)  # a dry run removes nothing

    done = pgsim("prune", "--store", str(pruned))
    assert done.exit_code == 0, done.output
    assert "removed 2 resume states" in done.output, done.output
    store = Store(str(pruned))
    assert all(store.artifact_size(d) is None for d in states)
    checkpoints = {d for m in train_manifests(pruned).values() for d in m.checkpoints.values()}
    assert len(checkpoints) == 2 and all(store.artifact_size(d) for d in checkpoints)  # what replays load stays
    after = pgsim("tables", "--store", str(pruned), "--only", "VII", "--format", "csv")
    assert after.exit_code == 0 and after.stdout == before.stdout
    again = pgsim("prune", "--store", str(pruned))
    assert "removed 0 resume states" in again.output and "2 already absent" in again.output, again.output

    # The 1024 segment of each run: the pruned store retrains 0 -> 512 first, the kept one resumes at 512, and the
    # plan says so in its env steps.
    planned = {name: json.loads(pgsim("plan", str(longer), "--store", str(store), "--format", "json").stdout)
               ["distinct"] for name, store in (("pruned", pruned), ("kept", kept))}
    assert (planned["kept"]["steps_to_train"], planned["kept"]["retrained_cells"]) == (2 * 512, 0)
    assert (planned["pruned"]["steps_to_train"], planned["pruned"]["retrained_cells"],
            planned["pruned"]["retrained_steps"]) == (2 * 1024, 2, 2 * 512)
    assert planned["pruned"]["core_hours"] > planned["kept"]["core_hours"]
    text = pgsim("plan", str(longer), "--store", str(pruned)).stdout
    assert "2 cells follow a resume state or checkpoint the store no longer holds" in " ".join(text.split())
    run(longer, pruned)
    run(longer, kept)
    grown, continued = train_manifests(pruned), train_manifests(kept)
    assert set(grown) == set(continued) and len(grown) == 4
    for cell_id, manifest in grown.items():
        assert manifest.checkpoints == continued[cell_id].checkpoints and manifest.resume == continued[cell_id].resume
    retrained = [m for m in grown.values() if "1024" in m.checkpoints]
    assert len(retrained) == 2 and all(any("retrained the run from step 0" in n for n in m.notes) for m in retrained)
    assert not any(m.notes for m in continued.values())
    assert result_rows(pruned, "episodes") == result_rows(kept, "episodes")
    status = pgsim("status", "--store", str(pruned), "--study", "longer")
    assert status.exit_code == 0 and "retrained the run from step 0" in status.output


def test_pruning_a_missing_store_is_one_line(tmp_path):
    result = pgsim("prune", "--store", str(tmp_path / "nowhere"))
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"error: store {str(tmp_path / 'nowhere')!r} does not exist; run `pgsim run SPEC --store "
        f"{tmp_path / 'nowhere'}` first"], result.stderr


def test_a_run_holding_live_leases_on_the_store_is_not_pruned_under(tmp_path):
    from pgsim.orchestrator.ledger import Ledger, sqlite_url
    from pgsim.schema.cells import Cell

    store = tmp_path / "store"
    run(write_spec(tmp_path, "short", methods="[pg]", seeds="[0]", budgets="[512]"), store)
    ledger = Ledger(sqlite_url(Store(str(store)).paths.ledger_path))
    ledger.ensure_cells([Cell("a-cell-running-now", "train", {})])
    claimed = ledger.claim(["a-cell-running-now"], "another-driver", ttl_s=600, limit=1, failed_before={})
    assert claimed.won == ["a-cell-running-now"] and ledger.active_leases() == 1
    refused = pgsim("prune", "--store", str(store))
    assert refused.exit_code == 2
    assert refused.stderr.strip().splitlines() == [
        f"error: store {store}: a run holds 1 cells under live leases (pgsim status); prune once it has stopped: "
        "its next segments would retrain from step 0"], refused.stderr
    assert pgsim("prune", "--store", str(store), "--dry-run").exit_code == 0  # saying what would go is fine
    import pgsim as api
    from pgsim.errors import StoreError

    with pytest.raises(StoreError, match="live leases"):  # the Python API: the same check, raised
        api.prune(str(store))
    assert api.prune(str(store), dry_run=True).states == 1
    ledger.release("another-driver")
    assert ledger.active_leases() == 0
    assert "removed 1 resume states" in pgsim("prune", "--store", str(store)).output


def test_pruned_checkpoints_are_retrained_for_a_later_replay_to_the_same_bytes_once_each(tmp_path):
    """`pgsim prune --checkpoints` keeps only the checkpoints replays loaded; a spec that later replays a run's
    intermediate budget retrains that checkpoint first (once per checkpoint), puts it back under the digest its
    train cell committed, and writes the rows an unpruned store writes."""
    end = write_spec(tmp_path, "end", methods="[pg]", seeds="[0, 1]", budgets="[1024]")  # segments at 512, 1024
    both = write_spec(tmp_path, "both", methods="[pg]", seeds="[0, 1]", budgets="[512, 1024]")
    pruned, kept = tmp_path / "pruned", tmp_path / "kept"
    run(end, pruned)
    shutil.copytree(pruned, kept)
    before = pgsim("tables", "--store", str(pruned), "--only", "VII", "--format", "csv")
    trains = train_manifests(pruned)
    intermediate = {m.checkpoints["512"] for m in trains.values() if "512" in m.checkpoints}
    loaded = {m.checkpoints["1024"] for m in trains.values() if "1024" in m.checkpoints}
    assert len(intermediate) == len(loaded) == 2

    dry = pgsim("prune", "--store", str(pruned), "--checkpoints", "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert "would remove 4 resume states" in dry.output and "2 checkpoints no replay loaded" in dry.output, dry.output
    done = pgsim("prune", "--store", str(pruned), "--checkpoints")
    assert done.exit_code == 0 and "removed 4 resume states" in done.output, done.output
    store = Store(str(pruned))
    assert all(store.artifact_size(d) is None for d in intermediate)
    assert all(store.artifact_size(d) for d in loaded)  # what the tables read stays
    after = pgsim("tables", "--store", str(pruned), "--only", "VII", "--format", "csv")
    assert after.exit_code == 0 and after.stdout == before.stdout

    planned = {name: json.loads(pgsim("plan", str(both), "--store", str(where), "--format", "json").stdout)
               ["distinct"] for name, where in (("pruned", pruned), ("kept", kept))}
    assert (planned["kept"]["steps_to_train"], planned["kept"]["retrained_cells"]) == (0, 0)
    # one replay per checkpoint retrains 0 -> 512 (its run's resume states are gone too); the other finds it back
    assert (planned["pruned"]["steps_to_train"], planned["pruned"]["retrained_cells"],
            planned["pruned"]["retrained_steps"]) == (2 * 512, 2, 2 * 512)
    run(both, pruned)
    run(both, kept)
    assert all(store.artifact_size(d) for d in intermediate)  # put back, under the digests the train cells named
    assert result_rows(pruned, "episodes") == result_rows(kept, "episodes")
    replays = [m for m in Store(str(pruned)).manifests() if m.kind == "replay" and m.checkpoint in intermediate]
    noted = [m for m in replays if any("recomputed the checkpoint of train cell" in n for n in m.notes)]
    assert len(replays) == 4 and len(noted) == 2 and {m.checkpoint for m in noted} == intermediate


def test_a_retrained_checkpoint_of_another_digest_fails_its_replay_in_one_line(tmp_path):
    """The retrained bytes must hash to what the train cell committed: a manifest naming other bytes (here a
    made-up digest) fails the replay with one line instead of replaying a substitute."""
    from pgsim.schema.cells import expand_cells
    from pgsim.schema.spec import load_spec
    from pgsim.workers.errors import CellError
    from pgsim.workers.run import run_cell

    spec = load_spec(write_spec(tmp_path, "one", methods="[pg]", seeds="[0]", budgets="[512]"))
    cells, manifests = expand_cells(spec), {}
    train = next(cell for cell in cells if cell.kind == "train")
    manifests[train.cell_id] = run_cell(train.payload(), str(tmp_path / "store"), {})
    replay = next(cell for cell in cells if cell.kind == "replay")
    claimed = manifests[train.cell_id].model_copy(update={"checkpoints": {"512": "0" * 64}})
    with pytest.raises(CellError, match="was retrained to sha256 .* not the 000000000000... it committed"):
        run_cell(replay.payload(), str(tmp_path / "store"), {train.cell_id: claimed})


def record_only(spec, store) -> None:
    """Record a study in the store and its ledger as `pgsim run` does first, without running a cell: a study
    whose run stopped before any of its new cells (the state a session's end leaves a long study in)."""
    from pgsim.orchestrator.service import load_study, open_ledger, record_study

    study = load_study(spec)
    the_store = Store(str(store))
    record_study(study, study.cells, the_store, open_ledger(the_store, None))


def test_pruning_mid_study_keeps_what_the_unfinished_studies_continue_from_or_load(tmp_path):
    """A store holds a whole 1024 study; two more are recorded but not run: one replays the runs' 512 checkpoints
    (which no replay loaded yet), one trains them on to 1536. `prune --checkpoints` keeps the two resume states
    at 1024 and the two 512 checkpoints, removes the rest, and both studies then run without retraining."""
    store = tmp_path / "store"
    run(write_spec(tmp_path, "end", methods="[pg]", seeds="[0, 1]", budgets="[1024]"), store)
    at_512 = write_spec(tmp_path, "at512", methods="[pg]", seeds="[0, 1]", budgets="[512]")
    on_to_1536 = write_spec(tmp_path, "onward", methods="[pg]", seeds="[0, 1]", budgets="[1536]")
    record_only(at_512, store)
    record_only(on_to_1536, store)
    trains = train_manifests(store)
    continued = {m.resume for m in trains.values() if "1024" in m.checkpoints}
    loaded_later = {m.checkpoints["512"] for m in trains.values() if "512" in m.checkpoints}
    assert len(continued) == len(loaded_later) == 2

    done = pgsim("prune", "--store", str(store), "--checkpoints")
    assert done.exit_code == 0, done.output
    lines = " ".join(done.output.split())
    assert "removed 2 resume states" in lines and "and 0 checkpoints no replay loaded" in lines, done.output
    assert ("kept 2 resume states and 2 checkpoints that the store's unfinished studies still continue from or "
            "load") in lines, done.output
    the_store = Store(str(store))
    assert all(the_store.artifact_size(digest) for digest in continued | loaded_later)
    for spec in (at_512, on_to_1536):
        planned = json.loads(pgsim("plan", str(spec), "--store", str(store), "--format", "json").stdout)
        assert planned["distinct"]["retrained_cells"] == 0, planned
        run(spec, store)
    assert not [m.notes for m in Store(str(store)).manifests() if m.notes]  # nothing retrained or recomputed
    again = pgsim("prune", "--store", str(store), "--checkpoints")  # every study whole: nothing is kept
    assert again.exit_code == 0 and "kept" not in again.output.replace("are kept", ""), again.output


def test_a_recorded_spec_that_no_longer_expands_is_named(tmp_path):
    store = tmp_path / "store"
    run(write_spec(tmp_path, "short", methods="[pg]", seeds="[0]", budgets="[512]"), store)
    the_store = Store(str(store))
    path = Path(the_store.paths.root) / the_store.paths.study_spec("short")
    path.write_text(path.read_text().replace("methods: [pg]", "methods: [no-such-method]"))
    done = pgsim("prune", "--store", str(store), "--dry-run")
    assert done.exit_code == 0, done.output
    assert ("study short: its recorded spec does not expand with this pgsim, so nothing it may still need was "
            "kept for it") in " ".join(done.output.split()), done.output


def test_pruning_named_studies_removes_only_their_train_cells_artifacts(tmp_path):
    """Two whole studies of one run each (pg to 1024 in two segments, seed 0 and seed 1; the 512 checkpoint no
    replay loads) and a third of both runs' cells. `prune --study one --checkpoints` removes seed 0's resume
    states and 512 checkpoint and leaves seed 1's; `--study both` then prunes seed 1's states too; an unknown name
    is one line naming the recorded studies, and removes nothing."""
    store = tmp_path / "store"
    for name, seeds in (("one", "[0]"), ("two", "[1]"), ("both", "[0, 1]")):
        run(write_spec(tmp_path, name, methods="[pg]", seeds=seeds, budgets="[1024]"), store)
    the_store = Store(str(store))
    trains = train_manifests(store)
    ones = the_store.study_cell_ids("one")
    assert len(trains) == 4 and len(ones & set(trains)) == 2  # "both" ran nothing new
    mine = [m for m in trains.values() if m.cell_id in ones]
    others = [m for m in trains.values() if m.cell_id not in ones]

    def held(manifests, what: str) -> list[bool]:
        found = [m.resume for m in manifests] if what == "states" else [m.checkpoints.get("512") for m in manifests]
        return [bool(the_store.artifact_size(digest)) for digest in found if digest]

    assert held(mine + others, "states") == [True] * 4 and held(mine + others, "512") == [True] * 2

    wrong = pgsim("prune", "--store", str(store), "--study", "three")
    assert wrong.exit_code != 0
    assert "no recorded study 'three' to prune (it records both, one, two): name one of them with --study" in \
        " ".join(wrong.output.split()), wrong.output
    assert held(mine + others, "states") == [True] * 4

    done = pgsim("prune", "--store", str(store), "--study", "one", "--checkpoints")
    assert done.exit_code == 0, done.output
    lines = " ".join(done.output.split())
    assert "removed 2 resume states" in lines and "of 2 train cells of study one" in lines, done.output
    assert "and 1 checkpoints no replay loaded" in lines, done.output  # the 512 one: the replays loaded 1024's
    assert held(mine, "states") == [False] * 2 and held(mine, "512") == [False]
    assert held(others, "states") == [True] * 2 and held(others, "512") == [True]

    rest = pgsim("prune", "--store", str(store), "--study", "both", "--study", "one")
    assert rest.exit_code == 0, rest.output
    lines = " ".join(rest.output.split())
    assert "removed 2 resume states" in lines and "of study both, one; 2 already absent" in lines, rest.output
    assert held(others, "states") == [False] * 2 and held(others, "512") == [True]  # no --checkpoints: they stay
