"""Planner: cells -> a DAG the driver walks (train -> replay). Pure: no I/O, no knowledge of executors."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from pgsim.schema.cells import Cell


def _depth_first(cell: Cell) -> tuple[bool, bool]:
    """The ready queue's order among cells that become ready together (a stable sort: the spec's order otherwise):
    what continues a run (a cell with a dependency done) before what begins one, a train segment before a replay."""
    return not cell.deps, cell.kind != "train"


@dataclass
class CellDag:
    """Cells still to run, with their dependency bookkeeping; `done` holds ids already committed."""

    cells: dict[str, Cell]
    done: set[str]
    waiting_on: dict[str, int] = field(default_factory=dict)
    dependents: dict[str, list[str]] = field(default_factory=dict)
    ready: deque[str] = field(default_factory=deque)

    @classmethod
    def build(cls, cells: list[Cell], done: set[str]) -> CellDag:
        """The DAG of the cells not in `done`. Depth-first from the start too: what is ready because a cell it
        depends on is done (a run under way when an earlier run of the study stopped: its next segment, then its
        replays) goes before what depends on nothing (the first segment of a run not begun), so a resumed study
        finishes the runs it has begun first; the spec's order otherwise."""
        plan = cls({cell.cell_id: cell for cell in cells}, set(done))
        ready = []
        for cell in cells:
            if cell.cell_id in plan.done:
                continue
            unmet = [dep for dep in cell.deps if dep not in plan.done]
            for dep in unmet:
                if dep not in plan.cells:
                    raise ValueError(f"cell {cell.cell_id} depends on {dep}, which is not in the plan")
                plan.dependents.setdefault(dep, []).append(cell.cell_id)
            plan.waiting_on[cell.cell_id] = len(unmet)
            if not unmet:
                ready.append(cell)
        plan.ready.extend(cell.cell_id for cell in sorted(ready, key=_depth_first))
        return plan

    @property
    def remaining(self) -> int:
        return len(self.waiting_on)

    def take_ready(self, limit: int) -> list[Cell]:
        taken: list[Cell] = []
        while self.ready and len(taken) < limit:
            taken.append(self.cells[self.ready.popleft()])
        return taken

    def put_back(self, cells: list[Cell]) -> None:
        """Return taken cells that were not run after all (another driver may hold them), first in line again."""
        self.ready.extendleft(cell.cell_id for cell in reversed(cells))

    def finished(self, cell_id: str) -> None:
        """Record a finished cell. What it unblocks goes to the front of the ready queue, a run's next train segment
        before its replays: the driver then walks the study depth-first, each run on to its last budget and its
        replays before a run not yet begun, so a study stopped mid-way has whole runs to show (breadth-first, every
        run's first segment would go before any run's second, and every replay would wait for the last segments)."""
        self.done.add(cell_id)
        self.waiting_on.pop(cell_id, None)
        unblocked = []
        for child in self.dependents.pop(cell_id, []):
            self.waiting_on[child] -= 1
            if self.waiting_on[child] == 0:
                unblocked.append(self.cells[child])
        self.ready.extendleft(child.cell_id for child in reversed(sorted(unblocked, key=_depth_first)))

    def failed(self, cell_id: str) -> list[str]:
        """Drop a failed cell; returns the ids of everything downstream that can no longer run."""
        self.waiting_on.pop(cell_id, None)
        blocked, stack = [], list(self.dependents.pop(cell_id, []))
        while stack:
            child = stack.pop()
            if child in self.waiting_on:
                self.waiting_on.pop(child)
                blocked.append(child)
                stack.extend(self.dependents.pop(child, []))
        return blocked
