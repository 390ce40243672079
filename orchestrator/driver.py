"""The driver loop: skip what is committed, submit what is ready, record what finishes.

State lives in files and the ledger, never only in this process: a cell is done when its manifest is in the
store (written last by the worker) and the ledger says so. After a crash, `run_cells` first adopts every cell
whose manifest exists but whose ledger row never heard of it, then reruns the rest; part names derive from cell
ids, so a rerun replaces rather than duplicates.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from pgsim.orchestrator.ledger import Ledger
from pgsim.orchestrator.planner import Plan
from pgsim.schema.cells import Cell
from pgsim.store.files import Store

MAX_IN_FLIGHT = 1024  # enough to keep any cluster busy without handing Ray a 100,000-task queue at once
BATCH_WAIT_S = 0.25  # how long one wait gathers finished cells before the ledger is written in one transaction


@dataclass
class RunSummary:
    total: int
    skipped: int = 0
    adopted: int = 0
    done: int = 0
    failed: list[dict] = field(default_factory=list)
    blocked: int = 0
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.blocked


ProgressCallback = Callable[[dict], None]


def _attempt_facts(store: Store, cell: Cell) -> tuple[int, str | None, float | None]:
    records = store.attempts(cell.cell_id)
    if not records:
        return 0, None, None
    return len(records), records[-1].get("worker"), records[-1].get("started_at")


def run_cells(cells: list[Cell], store: Store, ledger: Ledger, executor, resources: dict,
              on_progress: ProgressCallback | None = None) -> RunSummary:
    started = time.time()
    records = ledger.ensure_cells(cells)
    summary = RunSummary(total=len(cells))
    done = {cell_id for cell_id, record in records.items() if record.status == "done"}
    summary.skipped = len(done)

    # Adopt cells committed by a driver that died before it could record them.
    adopted = []
    for cell in cells:
        if cell.cell_id not in done and cell.kind != "noop":
            manifest = store.read_manifest(cell.cell_id)
            if manifest is not None:
                attempts, worker, _ = _attempt_facts(store, cell)
                adopted.append({"cell_id": cell.cell_id, "status": "done", "attempts": max(attempts, 1),
                                "error": None, "worker": manifest.get("worker", worker),
                                "started_at": manifest.get("started_at"), "finished_at": manifest.get("finished_at"),
                                "manifest": manifest})
                done.add(cell.cell_id)
    ledger.mark_finished(adopted)
    summary.adopted = len(adopted)

    plan = Plan.build(cells, done)
    needed = {dep for cell in cells if cell.cell_id not in done for dep in cell.deps if dep in done}
    manifests = ledger.manifests(needed)
    in_flight: dict = {}  # executor handle -> cell
    counts = {"total": len(cells), "done": len(done), "failed": 0, "running": 0}

    def report() -> None:
        if on_progress is not None:
            counts["running"] = len(in_flight)
            on_progress(dict(counts))

    report()
    while plan.remaining:
        # -- submit what is ready ----------------------------------------------------------------------------
        ready = plan.take_ready(MAX_IN_FLIGHT - len(in_flight))
        for cell in ready:
            inputs = {dep: manifests[dep] for dep in cell.deps}
            in_flight[executor.submit(cell.payload(), inputs, resources)] = cell
        if ready:
            ledger.mark_running([cell.cell_id for cell in ready], time.time())
            report()
        if not in_flight:
            break  # nothing runnable: everything left is blocked behind failures
        # -- record what finished ----------------------------------------------------------------------------
        results = []
        for handle, outcome in executor.wait(list(in_flight), BATCH_WAIT_S):
            cell = in_flight.pop(handle)
            attempts, worker, attempt_started = _attempt_facts(store, cell)
            if outcome.ok:
                manifest = outcome.manifest
                manifests[cell.cell_id] = manifest
                plan.finished(cell.cell_id)
                counts["done"] += 1
                summary.done += 1
                results.append({"cell_id": cell.cell_id, "status": "done", "attempts": max(attempts, 1),
                                "error": None, "worker": manifest.get("worker"),
                                "started_at": manifest.get("started_at"), "finished_at": manifest.get("finished_at"),
                                "manifest": manifest})
            else:
                counts["failed"] += 1
                summary.failed.append({"cell_id": cell.cell_id, "kind": cell.kind, "error": outcome.error})
                results.append({"cell_id": cell.cell_id, "status": "failed", "attempts": max(attempts, 1),
                                "error": outcome.error, "worker": worker, "started_at": attempt_started,
                                "finished_at": time.time(), "manifest": None})
                for blocked_id in plan.failed(cell.cell_id):
                    summary.blocked += 1
                    counts["failed"] += 1
                    results.append({"cell_id": blocked_id, "status": "failed", "attempts": 0,
                                    "error": f"not run: it depends on cell {cell.cell_id}, which failed",
                                    "worker": None, "started_at": None, "finished_at": None, "manifest": None})
        ledger.mark_finished(results)
        if results:
            report()
    summary.wall_s = time.time() - started
    return summary
