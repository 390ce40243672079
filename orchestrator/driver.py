"""The driver loop: skip what is committed, claim and submit what is ready, record what finishes.

State lives in files and the ledger, never only in this process: a cell is done when its manifest is in the
store (written last by the worker) and the ledger says so. After a crash, `run_cells` first adopts every cell
whose manifest exists but whose ledger row never heard of it, then reruns the rest; part names derive from cell
ids, so a rerun replaces rather than duplicates.

Several drivers may run one study on one ledger at once (two `pgsim run`s, a `pgsim submit` beside a `resume`):
a driver runs only the cells it claimed in the ledger, keeps its claims alive with a heartbeat thread, and waits
for the cells other drivers hold by polling the ledger for their results, whose manifests unblock its own
replays. Claims of a driver that died expire after the lease TTL, and whoever polls next takes them over.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pgsim.errors import ClusterError, LedgerError
from pgsim.orchestrator.ledger import CellResult, Claimed, Ledger
from pgsim.orchestrator.planner import CellDag
from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import Cell
from pgsim.schema.ledger_models import CellRecord
from pgsim.schema.spec import CellKind, ResourceRequest
from pgsim.store.files import Store

if TYPE_CHECKING:  # the driver only calls the interface; importing it would pull in the workers
    from pgsim.orchestrator.executors import Executor

MAX_IN_FLIGHT = 1024  # enough to keep any cluster busy without handing Ray a 100,000-task queue at once
# In flight at once: what the cluster runs now, twice, and two more, so a worker that finishes finds its next cell
# queued while the driver records the last one; the rest wait in the driver's depth-first order (CellDag.finished)
# rather than in the cluster's first-in-first-out queue. Re-read every WINDOW_REFRESH_S (an autoscaled cluster).
WINDOW_PER_SLOT, WINDOW_EXTRA, WINDOW_REFRESH_S = 2, 2, 30.0
BATCH_WAIT_S = 0.25  # how long one wait gathers finished cells before the ledger is written in one transaction
LEASE_TTL_S = 30.0  # a killed driver's cells wait this long for another driver; PGSIM_LEASE_TTL_S overrides it
log = logging.getLogger(__name__)


@dataclass
class RunSummary:
    total: int
    skipped: int = 0
    adopted: int = 0
    done: int = 0
    by_others: int = 0
    """Cells that other drivers on the same ledger finished while this one ran."""
    failed: list[dict[str, Any]] = field(default_factory=list)
    blocked: int = 0
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked


ProgressCallback = Callable[[dict[str, int]], None]


def lease_ttl(seconds: float | None = None) -> float:
    """The lease TTL: the argument, else $PGSIM_LEASE_TTL_S, else LEASE_TTL_S."""
    if seconds is None:
        setting = os.environ.get("PGSIM_LEASE_TTL_S", str(LEASE_TTL_S))
        try:
            seconds = float(setting)
        except ValueError:
            raise ValueError(f"PGSIM_LEASE_TTL_S={setting!r}: expected the lease TTL in seconds, e.g. 30") from None
    if not seconds > 0:
        raise ValueError(f"the lease TTL must be a positive number of seconds, not {seconds}")
    return seconds


def new_driver_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(4)}"


class LeaseKeeper:
    """Renews a driver's leases every third of the TTL from a thread; releases what is left when it stops."""

    def __init__(self, ledger: Ledger, driver: str, ttl_s: float):
        self.ledger, self.driver, self.ttl_s = ledger, driver, ttl_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"lease-keeper {driver}", daemon=True)

    def __enter__(self) -> LeaseKeeper:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()
        try:
            self.ledger.release(self.driver)
        except LedgerError as exc:  # they expire by themselves; the error that got us here matters more
            log.warning("could not release the claims of %s: %s", self.driver, exc)

    def _beat(self) -> None:
        while not self._stop.wait(self.ttl_s / 3):
            try:
                self.ledger.renew(self.driver, self.ttl_s)
            except LedgerError as exc:  # keep trying: the server may come back before the leases lapse
                log.warning("lease heartbeat of %s failed: %s", self.driver, exc)


def _attempt_facts(store: Store, cell: Cell) -> tuple[int, str | None, float | None]:
    records = store.attempts(cell.cell_id)
    if not records:
        return 0, None, None
    return len(records), records[-1].get("worker"), records[-1].get("started_at")


def _committed(store: Store, cell: Cell) -> CellResult | None:
    """The cell's result if its manifest is in the store (a driver died before recording it), else None."""
    if cell.kind == "noop":  # no-op cells commit nothing
        return None
    manifest = store.read_manifest(cell.cell_id)
    if manifest is None:
        return None
    attempts, worker, _ = _attempt_facts(store, cell)
    return CellResult.done(cell.cell_id, manifest, attempts, worker)


@dataclass
class _Run:
    """One driver's walk over the plan: what it runs, what other drivers hold, what it has recorded."""

    plan: CellDag
    store: Store
    ledger: Ledger
    executor: Executor
    resources: Mapping[CellKind, ResourceRequest]
    driver: str
    ttl_s: float
    max_in_flight: int
    failed_before: dict[str, float | None]
    summary: RunSummary
    counts: dict[str, int]
    manifests: dict[str, Manifest | None]
    on_progress: ProgressCallback | None = None
    in_flight: dict[Hashable, Cell] = field(default_factory=dict)  # executor handle -> cell
    held: dict[str, Cell] = field(default_factory=dict)  # cells other live drivers hold
    next_poll: float = 0.0
    window: int = 0  # in flight at once (the_window); 0 until first read
    window_read: float = float("-inf")

    def the_window(self) -> int:
        """max_in_flight, or less: WINDOW_PER_SLOT x the cluster's slots + WINDOW_EXTRA (re-read now and then)."""
        if time.monotonic() - self.window_read >= WINDOW_REFRESH_S:
            self.window_read = time.monotonic()
            slots_of = getattr(self.executor, "slots", None)
            slots = slots_of(self.resources) if slots_of is not None else None
            self.window = (self.max_in_flight if not slots else
                           min(self.max_in_flight, WINDOW_PER_SLOT * slots + WINDOW_EXTRA))
        return self.window

    @property
    def poll_interval_s(self) -> float:
        return min(1.0, self.ttl_s / 3)

    def report(self) -> None:
        if self.on_progress is not None:
            self.counts["running"] = len(self.in_flight)
            self.on_progress(dict(self.counts))

    def claim_and_submit(self) -> None:
        """Claim ready cells until the in-flight window is full or nothing ready is left; submit what was won."""
        window = self.the_window()
        while self.plan.ready and len(self.in_flight) < window:
            room = window - len(self.in_flight)
            candidates = self.plan.take_ready(max(room, 64))  # a few extra: some may be held by another driver
            claimed = self.ledger.claim([cell.cell_id for cell in candidates], self.driver, self.ttl_s, room,
                                        self.failed_before)
            self.apply(claimed, {cell.cell_id: cell for cell in candidates})

    def poll_held(self) -> None:
        """Learn what other drivers finished; take over the cells whose drivers let go or died."""
        if not self.held or time.monotonic() < self.next_poll:
            return
        self.next_poll = time.monotonic() + self.poll_interval_s
        cells, self.held = self.held, {}
        room = max(self.the_window() - len(self.in_flight), 0)
        self.apply(self.ledger.claim(list(cells), self.driver, self.ttl_s, room, self.failed_before), cells)

    def apply(self, claimed: Claimed, cells: dict[str, Cell]) -> None:
        self.plan.put_back([cells[cell_id] for cell_id in claimed.spare])
        if claimed.held and not self.held:
            self.next_poll = time.monotonic() + self.poll_interval_s
        self.held.update({cell_id: cells[cell_id] for cell_id in claimed.held})
        results: list[CellResult] = []
        for cell_id, record in claimed.finished.items():
            self.learn(cells[cell_id], record, results)
        for cell_id in claimed.won:
            cell = cells[cell_id]
            committed = _committed(self.store, cell) if cell_id in claimed.taken_over else None
            if committed is not None:  # its dead driver's worker got as far as the manifest
                results.append(self.finish(cell, committed))
                self.summary.adopted += 1
                continue
            inputs = {dep: self.manifests[dep] for dep in cell.deps}
            self.in_flight[self.executor.submit(cell.payload(), inputs, self.resources[cell.kind])] = cell
        self.ledger.mark_finished(results, self.driver)
        if claimed.won or claimed.finished:
            self.report()

    def learn(self, cell: Cell, record: CellRecord, results: list[CellResult]) -> None:
        """Take in a result another driver recorded (its blocked dependents, if it failed, go to `results`)."""
        if record.status == "done":
            self.manifests[cell.cell_id] = (None if record.manifest is None
                                            else Manifest.model_validate_json(record.manifest))
            self.plan.finished(cell.cell_id)
            self.counts["done"] += 1
            self.summary.by_others += 1
        else:
            self.fail(cell, f"failed under another driver ({record.worker}): {record.error}", results)

    def finish(self, cell: Cell, result: CellResult) -> CellResult:
        self.manifests[cell.cell_id] = result.manifest
        self.plan.finished(cell.cell_id)
        self.counts["done"] += 1
        return result

    def fail(self, cell: Cell, error: str | None, results: list[CellResult]) -> None:
        """Count a failed cell; append a blocked result for everything downstream of it."""
        self.counts["failed"] += 1
        self.summary.failed.append({"cell_id": cell.cell_id, "kind": cell.kind, "error": error})
        for blocked_id in self.plan.failed(cell.cell_id):
            self.summary.blocked += 1
            self.counts["failed"] += 1
            results.append(CellResult.blocked(blocked_id, cell.cell_id))

    def record_finished(self) -> None:
        results: list[CellResult] = []
        for handle, outcome in self.executor.wait(list(self.in_flight), BATCH_WAIT_S):
            cell = self.in_flight.pop(handle)
            attempts, worker, attempt_started = _attempt_facts(self.store, cell)
            if outcome.ok:
                assert outcome.manifest is not None  # an ok outcome carries the cell's manifest
                results.append(self.finish(cell, CellResult.done(cell.cell_id, outcome.manifest, attempts)))
                self.summary.done += 1
            else:
                results.append(CellResult(cell.cell_id, "failed", max(attempts, 1), outcome.error, worker,
                                          attempt_started, time.time()))
                self.fail(cell, outcome.error, results)
        self.ledger.mark_finished(results, self.driver)
        if results:
            self.report()

    def wait_for_others(self) -> None:
        time.sleep(max(self.next_poll - time.monotonic(), 0.05))


def run_cells(cells: list[Cell], store: Store, ledger: Ledger, executor: Executor,
              resources: Mapping[CellKind, ResourceRequest], on_progress: ProgressCallback | None = None, *,
              lease_ttl_s: float | None = None, max_in_flight: int = MAX_IN_FLIGHT,
              driver: str | None = None) -> RunSummary:
    """Run every cell the ledger does not have as done, once the executor has confirmed that each kind left to run
    fits a node of its cluster (ExecutorError otherwise, before any cell). `resources` maps a cell kind (train,
    replay, noop) to what each of its cells asks the executor for (num_cpus, num_gpus, memory, max_retries).
    `max_in_flight` bounds both what is submitted at once and what this driver claims, so drivers sharing a ledger
    share the work; the executor's slots bound it further (WINDOW_PER_SLOT), so the cells wait in the driver's
    depth-first order: each run's next segment, then its replays, before a run not yet begun."""
    started = time.time()
    missing = sorted({cell.kind for cell in cells} - set(resources))
    if missing:
        raise ClusterError(f"no resources given for cell kind(s) {', '.join(missing)}")
    records = ledger.ensure_cells(cells)
    summary = RunSummary(total=len(cells))
    done = {cell_id for cell_id, record in records.items() if record.status == "done"}
    summary.skipped = len(done)

    # Adopt cells committed by a driver that died before it could record them.
    adopted = [result for cell in cells if cell.cell_id not in done
               for result in [_committed(store, cell)] if result is not None]
    ledger.mark_finished(adopted)
    done |= {result.cell_id for result in adopted}
    summary.adopted = len(adopted)

    needed = {dep for cell in cells if cell.cell_id not in done for dep in cell.deps if dep in done}
    manifests: dict[str, Manifest | None] = {**ledger.manifests(needed)}
    run = _Run(plan=CellDag.build(cells, done), store=store, ledger=ledger, executor=executor, resources=resources,
               driver=driver or new_driver_id(), ttl_s=lease_ttl(lease_ttl_s), max_in_flight=max_in_flight,
               failed_before={cell_id: record.finished_at for cell_id, record in records.items()
                              if record.status == "failed"},
               summary=summary, counts={"total": len(cells), "done": len(done), "failed": 0, "running": 0},
               manifests=manifests, on_progress=on_progress)
    if run.plan.remaining:  # only then is a cluster needed (RayExecutor starts or joins one here)
        left = {run.plan.cells[cell_id].kind for cell_id in run.plan.waiting_on}
        executor.check_resources({kind: resources[kind] for kind in sorted(left)})
    run.report()
    with LeaseKeeper(ledger, run.driver, run.ttl_s):
        while run.plan.remaining:
            run.claim_and_submit()
            run.poll_held()
            if run.in_flight:
                run.record_finished()
            elif run.held:
                run.wait_for_others()
            elif not run.plan.ready:
                break  # nothing runnable: everything left is blocked behind failures
    summary.wall_s = time.time() - started
    return summary
