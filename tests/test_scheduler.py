"""The driver on a real Ray local cluster with a real SQLite ledger."""

import os
import signal
import threading
import time

from conftest import result_rows, write_spec

from pgsim.orchestrator.driver import run_cells
from pgsim.orchestrator.executors import InProcessExecutor, RayExecutor
from pgsim.orchestrator.ledger import Ledger, sqlite_url
from pgsim.orchestrator.planner import CellDag
from pgsim.schema.cells import expand_cells, noop_cell
from pgsim.schema.spec import ResourceRequest, load_spec
from pgsim.store.files import Store

# What run_cells takes: each cell kind's request to the executor.
RESOURCES = {kind: ResourceRequest(num_cpus=1, num_gpus=0, memory=None, max_retries=3)
             for kind in ("train", "replay", "noop")}


def ledger_for(root) -> Ledger:
    return Ledger(sqlite_url(os.path.join(root, "ledger.sqlite")))


def test_a_cell_that_raises_is_failed_with_traceback_and_the_rest_finish(ray_cluster, awkward_dir):
    store, ledger = Store(str(awkward_dir)), ledger_for(awkward_dir)
    cells = [noop_cell(i) for i in range(8)] + [noop_cell(99, fail=True)]
    summary = run_cells(cells, store, ledger, RayExecutor(store.paths.root), RESOURCES)
    assert summary.done == 8 and len(summary.failed) == 1
    rows = {row["cell_id"]: row for row in ledger.rows()}
    failed = rows[cells[-1].cell_id]
    assert failed["status"] == "failed" and failed["attempts"] == 1  # exceptions are not retried
    assert "Traceback" in failed["error"] and "was asked to fail" in failed["error"]
    assert failed["worker"] and ":" in failed["worker"]
    assert all(rows[c.cell_id]["status"] == "done" for c in cells[:-1])
    # a second run skips the finished cells and retries only the failed one
    again = run_cells(cells, store, ledger, RayExecutor(store.paths.root), RESOURCES)
    assert again.skipped == 8 and len(again.failed) == 1


def test_failed_train_cell_blocks_only_its_replays(tmp_path):
    spec = load_spec(write_spec(tmp_path, seeds="[0]", budgets="[512]"))
    cells = expand_cells(spec)
    plan = CellDag.build(cells, done=set())
    trains = [c for c in cells if c.kind == "train"]
    assert [c.cell_id for c in plan.take_ready(10)] == [c.cell_id for c in trains]
    blocked = plan.failed(trains[0].cell_id)
    assert sorted(blocked) == sorted(c.cell_id for c in cells if c.deps == (trains[0].cell_id,))
    plan.finished(trains[1].cell_id)
    assert {c.deps[0] for c in plan.take_ready(10)} == {trains[1].cell_id}


def test_killed_worker_is_retried_and_the_cell_finishes_once(ray_cluster, tmp_path):
    spec_path = write_spec(tmp_path, methods="[pg]", seeds="[0]", budgets="[16384]")
    spec_path.write_text(spec_path.read_text().replace("checkpoint_every: 512", "checkpoint_every: 16384"))
    train = [c for c in expand_cells(load_spec(spec_path)) if c.kind == "train"]  # one segment of 16384 steps
    store_root = tmp_path / "store"
    store, ledger = Store(str(store_root)), ledger_for(store_root)
    thread = threading.Thread(target=run_cells, args=(train, store, ledger, RayExecutor(store.paths.root),
                                                      RESOURCES))
    thread.start()
    deadline = time.time() + 60
    while not store.attempts(train[0].cell_id):
        assert time.time() < deadline, "the cell never started"
        time.sleep(0.05)
    time.sleep(0.5)  # well inside the cell: it trains for several seconds
    victim = store.attempts(train[0].cell_id)[0]["pid"]
    os.kill(victim, signal.SIGKILL)
    thread.join(timeout=120)
    assert not thread.is_alive()
    (row,) = ledger.rows()
    assert row["status"] == "done" and row["attempts"] == 2, row
    assert row["worker"].split(":")[1] != str(victim)
    # finished once: exactly the rows of an uninterrupted run, no duplicates
    clean_root = tmp_path / "clean"
    run_cells(train, Store(str(clean_root)), ledger_for(clean_root), InProcessExecutor(str(clean_root)), RESOURCES)
    killed_rows = result_rows(store_root, "train_log")
    assert len(killed_rows) == 16384 // 256
    assert killed_rows == result_rows(clean_root, "train_log")


def test_other_ledger_url_and_inprocess_executor_agree_with_ray(ray_cluster, tmp_path):
    spec = load_spec(write_spec(tmp_path, methods="[dr]", seeds="[1]", budgets="[512]"))
    cells = expand_cells(spec)
    elsewhere = Ledger(f"sqlite:///{tmp_path}/elsewhere.sqlite")
    ray_root, local_root = tmp_path / "ray", tmp_path / "local"
    assert run_cells(cells, Store(str(ray_root)), elsewhere, RayExecutor(str(ray_root)), RESOURCES).ok
    assert not (ray_root / "ledger.sqlite").exists() and elsewhere.counts() == {"done": len(cells)}
    assert run_cells(cells, Store(str(local_root)), ledger_for(local_root), InProcessExecutor(str(local_root)),
                     RESOURCES).ok
    for table in ("episodes", "train_log"):
        assert result_rows(ray_root, table) == result_rows(local_root, table)


def test_the_private_ray_switch_that_keeps_the_local_cluster_on_loopback_is_there():
    """pgsim's one use of a private Ray name (executors.loopback_switch): a Ray release that renames it must
    fail here and in one line at start-up, not quietly bind the local cluster to the outside address."""
    from ray._private import ray_constants

    from pgsim.orchestrator.executors import ExecutorError, loopback_switch

    assert loopback_switch() is ray_constants
    saved = ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR
    try:
        ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR = "SOMETHING_ELSE"  # as a release that renamed it would have it
        try:
            loopback_switch()
        except ExecutorError as exc:
            assert "127.0.0.1" in str(exc) and "\n" not in str(exc)
        else:
            raise AssertionError("a renamed switch was not noticed")
    finally:
        ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR = saved


def test_the_dag_walks_a_study_depth_first(tmp_path):
    """What a finished segment unblocks goes first: the run's next segment, then its replays, then the runs not yet
    begun (in the spec's order)."""
    spec = load_spec(write_spec(tmp_path, methods="[pg]", seeds="[0, 1, 2]", budgets="[512, 1024]"))
    cells = expand_cells(spec)
    plan = CellDag.build(cells, done=set())
    first = plan.take_ready(1)[0]
    assert first.kind == "train" and first.identity["seed"] == 0
    plan.finished(first.cell_id)
    order = plan.take_ready(100)
    assert order[0].kind == "train" and order[0].deps == (first.cell_id,)  # the run's next segment
    assert [cell.kind for cell in order[1:3]] == ["replay", "replay"] and all(
        cell.deps == (first.cell_id,) for cell in order[1:3])  # its replays at 512
    assert [(cell.kind, cell.identity["seed"]) for cell in order[3:]] == [("train", 1), ("train", 2)]


def test_a_resumed_dag_finishes_the_runs_under_way_before_beginning_the_others(tmp_path):
    """A study stopped with seed 1's first segment done (seeds 0 and 2 not begun) resumes with seed 1's next
    segment and its 512 replays, then the first segments of seeds 0 and 2: the runs nearest whole go first."""
    spec = load_spec(write_spec(tmp_path, methods="[pg]", seeds="[0, 1, 2]", budgets="[512, 1024]"))
    cells = expand_cells(spec)
    begun = next(c for c in cells if c.kind == "train" and c.identity["seed"] == 1 and not c.deps)
    order = CellDag.build(cells, done={begun.cell_id}).take_ready(100)
    assert order[0].kind == "train" and order[0].deps == (begun.cell_id,), order[0]  # seed 1's next segment
    assert [cell.kind for cell in order[1:3]] == ["replay", "replay"] and all(
        cell.deps == (begun.cell_id,) for cell in order[1:3])  # its replays at 512
    assert [(cell.kind, cell.identity["seed"], cell.deps) for cell in order[3:]] == [("train", 0, ()),
                                                                                      ("train", 2, ())]


def test_the_driver_runs_each_run_on_before_starting_the_last(ray_cluster, tmp_path):
    """Ten runs of three segments on two CPUs: the window (2 x 2 slots + 2) keeps the rest in the driver's
    depth-first order, so the first run's last segment starts before the last run's first one (breadth-first,
    Ray's queue would start every first segment before any second)."""
    spec = load_spec(write_spec(tmp_path, methods="[pg]", seeds=str(list(range(10))), budgets="[1536]"))
    cells = expand_cells(spec)
    store_root = tmp_path / "store"
    store = Store(str(store_root))
    summary = run_cells(cells, store, ledger_for(store_root), RayExecutor(store.paths.root), RESOURCES)
    assert summary.ok and summary.done == len(cells)
    started = {cell.cell_id: store.attempts(cell.cell_id)[0]["started_at"] for cell in cells}
    trains = [cell for cell in cells if cell.kind == "train"]
    segment = {cell.cell_id: int(cell.identity["ppo"]["checkpoint_every"]) for cell in trains}
    assert set(segment.values()) == {512}
    by_run: dict = {}
    for cell in trains:
        by_run.setdefault(cell.run_id, []).append(cell)
    ordered = sorted(by_run.values(), key=lambda run: min(started[cell.cell_id] for cell in run))
    assert all(len(run) == 3 for run in ordered)
    first_run_last_start = max(started[cell.cell_id] for cell in ordered[0])
    last_run_first_start = min(started[cell.cell_id] for cell in ordered[-1])
    assert first_run_last_start < last_run_first_start, (first_run_last_start, last_run_first_start)
