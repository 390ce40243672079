"""What a table found for each (study, budget, task) in its scope: the complete tasks it shows, and a note on each
other one. A table with no complete task raises MissingEvidence naming what is missing, never a row of zeros.

A table asks its Evidence, never edits its lists: `check` (are the required keys there?), `pair_seeds` (do two
methods share seeds?), `accept` and `drop` (a task the table decided on itself), `note` (why a task, or part of
it, is not shown), `complete_where_shown` (for tables that check a task once per family).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass
from typing import Any

from pgsim.analysis.formatting import at_budget, join_and, of_study, seed_ranges
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import SeedPairs, pair_seeds
from pgsim.errors import AnalysisError


class MissingEvidence(AnalysisError):
    """A table's inputs are not in the store; the message names what is missing."""


@dataclass(frozen=True)
class GridTask:
    """Where a table row's evidence comes from: one task of one study at one training budget."""

    study: str
    budget: int
    task: str


class Evidence:
    """What a table found for each (study, budget, task) in scope: complete ones, and a message for each other.

    A grid (study, budget) holding none of a table's inputs is left out of its notes: a store with several studies
    would otherwise list every study that never meant to feed the table. When no task is complete, the error
    names them all.
    """

    def __init__(self, table: str, needs: str, scope: list[GridTask], study: str | None,
                 budget: int | None = None):
        self.table, self.needs, self.scope, self.study, self.budget = table, needs, scope, study, budget
        self.many_grids = len({(g.study, g.budget) for g in scope}) > 1
        self.complete: list[GridTask] = []
        self.missing: list[tuple[GridTask, str]] = []
        self.touched: set[tuple[str, int]] = set()

    def where(self, slot: GridTask) -> str:
        return f"{slot.task} ({slot.study}, {slot.budget:,} steps)" if self.many_grids else slot.task

    # -- deciding what is shown ---------------------------------------------------------------------------------
    def check(self, slot: GridTask, found: dict, required: list, label: Callable[[Any], str] = str,
              subject: str | None = None, by_family: bool = False) -> bool:
        """Whether `found` ({key: {seed: ...}}) has seeds of every `required` key; if not, remember why.

        Keys are methods (named by `label`), or with `by_family` (method, family) pairs, described per method.
        """
        if any(found.get(key) for key in required):
            self.touched.add((slot.study, slot.budget))
        absent = [key for key in required if not found.get(key)]
        if not absent:
            self.complete.append(slot)
            return True
        subject = subject or self.where(slot)
        if by_family:
            message, seeds = self._family_gaps(found, required, absent, subject)
            there = ", ".join(f"seeds {seed_ranges(seeds[key])} of {key}" for key in seeds)
        else:
            present = [key for key in required if found.get(key)]
            message = f"no {join_and([label(key) for key in absent], 'or')} episodes for {subject}"
            there = ", ".join(f"seeds {seed_ranges(found[key])} of {label(key)}" for key in present)
        self.missing.append((slot, message + (f" ({there} are there)" if there else "")))
        return False

    @staticmethod
    def _family_gaps(found: dict, required: list, absent: list, subject: str) -> tuple[str, dict]:
        """The message for missing (method, family) keys, one phrase per set of methods with the same gap, and the
        seeds of each method that has every family."""
        methods = list(dict.fromkeys(key[0] for key in required))
        gaps = {m: [key[1] for key in absent if key[0] == m] for m in methods}
        whole = [m for m in methods if len(gaps[m]) == len([k for k in required if k[0] == m])]
        parts = ([f"no {join_and(whole, 'or')} episodes for {subject}"] if whole else [])
        same_gap: dict[tuple, list[str]] = {}
        for m in methods:
            if gaps[m] and m not in whole:
                same_gap.setdefault(tuple(gaps[m]), []).append(m)
        parts += [f"no {join_and(list(gap), 'or')} episodes of {join_and(names)} for {subject}"
                  for gap, names in same_gap.items()]
        present = [m for m in methods if not gaps[m]]
        seeds = {m: set().union(*(found[k] for k in required if k[0] == m)) for m in present}
        return ", ".join(parts), seeds

    def pair_seeds(self, slot: GridTask, found: dict, a: Hashable, b: Hashable,
                   label: Callable[[Any], str] = str, subject: str | None = None) -> SeedPairs | None:
        """`found[a]` and `found[b]` ({seed: value}) aligned on their shared seeds; None when they share none, and
        then `slot` (checked complete) is dropped with a note naming both seed sets."""
        pairs = pair_seeds(found[a], found[b])
        if not pairs.seeds:
            self.drop(slot, f"no seed of {label(a)} pairs with {label(b)} for {subject or self.where(slot)} "
                            f"({label(a)} seeds {seed_ranges(found[a])}, {label(b)} seeds {seed_ranges(found[b])})")
            return None
        return pairs

    def accept(self, slot: GridTask, touch: bool = False) -> None:
        """Count `slot` complete on the table's own test; `touch`: its grid's notes are shown (as `check` does for
        a task with some of the inputs)."""
        if touch:
            self.touched.add((slot.study, slot.budget))
        self.complete.append(slot)

    def drop(self, slot: GridTask, message: str) -> None:
        """`slot` passed `check` but cannot be shown after all (e.g. no seed pairs): no longer complete, and why."""
        self.complete.remove(slot)
        self.note(slot, message)

    def complete_where_shown(self, body_rows: Iterable[tuple[GridTask, list]]) -> None:
        """The complete tasks are those with a row: for tables that `check` a task once per family, where one
        complete family does not make the task complete."""
        self.complete = [slot for slot, _ in body_rows]

    def note(self, slot: GridTask, message: str, touch: bool = True) -> None:
        """Remember why `slot` is not shown; `touch`: the slot has some of the table's inputs."""
        if touch:
            self.touched.add((slot.study, slot.budget))
        self.missing.append((slot, message))

    # -- what the table says ------------------------------------------------------------------------------------
    def notes(self) -> list[str]:
        return [f"not shown: {message}" for slot, message in self.missing
                if (slot.study, slot.budget) in self.touched]

    def raise_if_empty(self, hint: str = "") -> None:
        """MissingEvidence unless some task is complete; `hint` (the study to run) is added when the store has no
        episodes in scope at all."""
        if self.complete:
            return
        if not self.scope:
            raise MissingEvidence(f"Table {self.table} needs {self.needs}; the store has no episodes"
                                  f"{of_study(self.study)}{at_budget(self.budget)}"
                                  + (f" ({hint})" if hint else ""))
        tasks = list(dict.fromkeys(self.where(slot) for slot, _ in self.missing))
        raise MissingEvidence(f"Table {self.table} needs {self.needs} on {join_and(tasks)}: the store has "
                              + "; ".join(message for _, message in self.missing))

    def grid_columns(self, slots: list[GridTask]) -> tuple[list[str], Callable[[GridTask], list]]:
        """Study / Budget columns when the shown rows span several; the title says them otherwise."""
        studies, budgets = {s.study for s in slots}, {s.budget for s in slots}
        columns = (["Study"] if len(studies) > 1 else []) + (["Budget"] if len(budgets) > 1 else [])

        def cells(slot: GridTask) -> list:
            return ([slot.study] if len(studies) > 1 else []) + ([slot.budget] if len(budgets) > 1 else [])

        return columns, cells

    def result(self, title: str, columns: list[str], body_rows: list[tuple[GridTask, list]],
               extra_notes: Iterable[str] = (), leading: int = 1) -> TableResult:
        """The table of the complete tasks' rows: Study / Budget columns after the first `leading` columns when
        the rows span several (the title names them otherwise), and the notes on what was left out."""
        slots = [slot for slot, _ in body_rows]
        grid, cells = self.grid_columns(slots)
        return TableResult(title + self.title_suffix(slots), [*columns[:leading], *grid, *columns[leading:]],
                           [[*row[:leading], *cells(slot), *row[leading:]] for slot, row in body_rows],
                           self.notes() + list(extra_notes))

    def title_suffix(self, slots: list[GridTask]) -> str:
        studies, budgets = sorted({s.study for s in slots}), sorted({s.budget for s in slots})
        parts = [studies[0]] if len(studies) == 1 else []
        parts += [f"{budgets[0]:,} steps"] if len(budgets) == 1 else []
        return f" ({', '.join(parts)})" if parts else ""
