"""`pgsim plan`: what the given studies cost together before any cell runs, against what a store already holds.

The store is read in one listing of its manifests (a cell is committed when `manifests/<cell_id>.json` exists) and a
sample of its train_log and episodes parts (the measured rates); the arithmetic is orchestrator/estimate.py's.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq
import typer
from rich.console import Console
from rich.table import Table

from pgsim.orchestrator.cli_common import app, console, fail, load
from pgsim.orchestrator.estimate import (
    DEFAULT_AUDIT_S_PER_REPLAY,
    DEFAULTS_MEASURED_AT,
    Cost,
    Estimate,
    Measured,
    StudyEstimate,
    cpus_by_kind,
    median,
    plan_cells,
)
from pgsim.schema.cells import expand_cells
from pgsim.store.files import Store
from pgsim.store.paths import StoreError

# Parts read per task for a measured rate: enough for a stable median (a part holds a cell's PPO iterations or
# episodes), few enough that planning against a store of thousands of cells stays well under a second. They are
# spread evenly over the listing, which is in cell-id order, so they are an unbiased sample of the task's cells.
MAX_PARTS_PER_TASK = 24
TABLE_WIDTH = 120


@app.command()
def plan(specs: list[Path] = typer.Argument(..., help="Study specs (YAML), planned together."),
         store: str | None = typer.Option(None, "--store", help="Store to plan against (read only); none or a "
                                             "missing directory plans as if empty."),
         output_format: str = typer.Option("text", "--format", help="text or json")):
    """Cells, shared cells, cells already in the store, env steps to train and core-hours, before anything runs."""
    if output_format not in {"text", "json"}:
        fail(f"--format {output_format!r}: expected text or json")
    studies = [load(path) for path in specs]
    names = [study.study for study in studies]
    refuse_repeated_names(specs, names)
    expanded = [expand_cells(study) for study in studies]
    store_state = read_store(store, names) if store else StoreState()
    result = plan_cells(names, expanded, [cpus_by_kind(study) for study in studies], store_state.committed,
                        store_state.train_rates, store_state.replay_rates)
    conflicts = name_conflicts(specs, names, expanded, store_state)
    if output_format == "json":
        document = {"specs": [str(path) for path in specs], "store": store_state.as_dict(), **result.as_dict(),
                    "refused_by_run": conflicts}
        sys.stdout.write(json.dumps(document, indent=2) + "\n")
        return
    print_plan(result, store_state, conflicts)


def refuse_repeated_names(paths: list[Path], names: list[str]) -> None:
    """A store holds one selection per study name, so two specs of one name cannot be planned (or run) together."""
    first: dict[str, Path] = {}
    for path, name in zip(paths, names):
        if name in first:
            fail(f"{first[name]} and {path} both name study {name!r}; a store holds one spec per study name: "
                 "rename one (its `study:` field) or give it once")
        first[name] = path


# -- reading the store ---------------------------------------------------------------------------------------------
@dataclass
class StoreState:
    """What the plan needs of a store: whether it exists, its committed cell ids, its measured rates, and the
    cells it records for each given study name it already holds."""

    root: str | None = None
    exists: bool = False
    committed: set[str] = field(default_factory=set)
    train_rates: dict[str, Measured] = field(default_factory=dict)
    replay_rates: dict[str, Measured] = field(default_factory=dict)
    recorded: dict[str, tuple[set[str], str | None]] = field(default_factory=dict)  # name -> (cell ids, source)

    def as_dict(self) -> dict:
        return {"root": self.root, "exists": self.exists, "committed_cells": len(self.committed)}


def read_store(store_dir: str, names: list[str]) -> StoreState:
    """The store's committed ids, rates and recorded studies of `names`; a store that does not exist (or holds
    nothing) reads as empty. One line and exit 2 for a store that cannot be read or predates the shared pool."""
    try:
        the_store = Store(store_dir)
        root = the_store.paths.root
        if the_store.paths.is_local and not Path(root).exists():
            return StoreState(root)
        the_store.check_access(write=False)
        if the_store.is_empty():
            return StoreState(root)
        the_store.check_format()
        held = set(the_store.studies())
        recorded = {name: (the_store.study_cell_ids(name), the_store.study_source(name))
                    for name in names if name in held}
        return StoreState(root, True, committed_cell_ids(the_store), measured_medians(the_store, "train_log",
                          "steps_per_s"), measured_medians(the_store, "episodes", "wall_s"), recorded)
    except (StoreError, OSError) as exc:  # the CLI prints it as one line, exit 2
        raise StoreError(str(exc).splitlines()[0] if str(exc) else f"store {store_dir}: {type(exc).__name__}") \
            from None


def name_conflicts(paths: list[Path], names: list[str], expanded: list[list], store_state: StoreState) -> list[dict]:
    """Given studies whose name the store already holds with other cells: `pgsim run` would refuse them."""
    conflicts = []
    for path, name, cells in zip(paths, names, expanded):
        if name not in store_state.recorded:
            continue
        recorded, source = store_state.recorded[name]
        given = {cell.cell_id for cell in cells}
        if recorded != given:
            conflicts.append({"study": name, "spec": str(path), "recorded_from": source,
                              "recorded_cells": len(recorded), "given_cells": len(given),
                              "shared_cells": len(recorded & given)})
    return conflicts


def committed_cell_ids(store: Store) -> set[str]:
    """Ids of the cells whose manifest exists, from one listing of the manifests folder."""
    names = (path.rsplit("/", 1)[-1] for path in store.list_files(store.paths.join("manifests")))
    return {name[: -len(".json")] for name in names if name.endswith(".json")}


def partition_value(path: str, key: str) -> str | None:
    """The value of a hive partition folder `key=value` in a part's path."""
    for folder in path.split("/")[:-1]:
        if folder.startswith(f"{key}="):
            return folder[len(key) + 1:]
    return None


def measured_medians(store: Store, table: str, column: str) -> dict[str, Measured]:
    """Task -> the median of `column` over a sample of the task's parts of `table` (at most MAX_PARTS_PER_TASK,
    spread evenly over the listing); tasks with no rows are left out."""
    parts_by_task: dict[str, list[str]] = defaultdict(list)
    for info in store.table_parts(table):
        task = partition_value(info.path, "task")
        if task is not None:
            parts_by_task[task].append(info.path)
    measured = {}
    for task, parts in parts_by_task.items():
        sample = evenly_spaced(parts, MAX_PARTS_PER_TASK)
        values = [value for path in sample for value in read_column(store, path, column)
                  if value is not None and value > 0]
        if values:
            measured[task] = Measured(median(values), len(values), len(sample), len(parts))
    return measured


def read_column(store: Store, path: str, column: str) -> list:
    """One column of one part (a path as the filesystem wants it), read on the calling thread with no I/O pool
    (see tests/conftest.py read_part) and without pyarrow.dataset, whose import pulls in pandas (~0.5 s on every
    `pgsim` command, since cli.py imports this module to register `plan`)."""
    with store.fs.open_input_file(path) as source:
        return pq.ParquetFile(source).read(columns=[column], use_threads=False).column(column).to_pylist()


def evenly_spaced(items: list[str], count: int) -> list[str]:
    if len(items) <= count:
        return items
    step = len(items) / count
    return [items[int(index * step)] for index in range(count)]


# -- printing ------------------------------------------------------------------------------------------------------
def print_plan(result: Estimate, store_state: StoreState, conflicts: list[dict]) -> None:
    table = Table(title="pgsim plan", title_justify="left")
    for header in ("study", "train", "replay", "audit", "cells", "shared", "new", "in store", "env steps to train",
                   "core-hours"):
        table.add_column(header, justify="left" if header == "study" else "right")
    for study in result.studies:
        table.add_row(study.study, *cost_cells(study.cost), f"{study.shared:,}", f"{study.new:,}",
                      f"{study.cost.committed:,}", f"{study.cost.steps_to_train:,}", hours(study.cost.core_seconds))
    table.add_section()
    table.add_row("all, distinct", *cost_cells(result.distinct), "", f"{result.distinct.total:,}",
                  f"{result.distinct.committed:,}", f"{result.distinct.steps_to_train:,}",
                  hours(result.distinct.core_seconds), style="bold")
    table.add_row("sum if run apart", *cost_cells(result.separately), "", "", f"{result.separately.committed:,}",
                  f"{result.separately.steps_to_train:,}", hours(result.separately.core_seconds))
    # Into a pipe rich assumes 80 columns, which would cut every number; a terminal keeps its own width.
    wide = console if console.is_terminal else Console(soft_wrap=True, width=TABLE_WIDTH)
    wide.print(table)
    say("shared: a cell another given study also has; new: a cell no study given before it has (what it adds "
        "when the studies run in this order)")
    if result.separately.train_steps:
        say(f"distinct / summed: env steps {result.distinct.train_steps:,} / {result.separately.train_steps:,} = "
            f"{result.steps_ratio:.3f}; cells {result.distinct.total:,} / {result.separately.total:,} = "
            f"{result.cells_ratio:.3f}")
    for study in result.studies:
        if study.shared_with:
            say(f"{study.study} shares {study.shared:,} of its {study.cost.total:,} cells: " + shared_list(study))
    say(store_line(result, store_state))
    for conflict in conflicts:
        say(f"pgsim run would refuse {conflict['spec']}: study {conflict['study']!r} is in the store with other "
            f"cells (recorded from {conflict['recorded_from'] or 'an unrecorded spec'}: {conflict['recorded_cells']:,}"
            f" cells, {conflict['shared_cells']:,} of them in this spec's {conflict['given_cells']:,}); rename it")
    for rate in result.rates:
        say(f"{rate.label}: train {number(rate.train_steps_per_s)} steps/s "
            f"({rate.train_source}) + {rate.train_start_s:g} s start-up per cell ({rate.train_start_source}); replay "
            f"{number(rate.replay_s_per_episode)} s per episode ({rate.replay_source})")
    if any("default" in (rate.train_source, rate.replay_source, rate.train_start_source) for rate in result.rates):
        say(f"defaults: {DEFAULTS_MEASURED_AT}; a store's own rows replace them per task")
    if result.distinct.unestimated_cells:
        say(f"{result.distinct.unestimated_cells:,} cells to run have no rate and are not in the core-hours")
    say("core-hours: per train cell its env steps over the rate plus start-up, per replay cell its episodes times "
        f"the time per episode, per audit cell {DEFAULT_AUDIT_S_PER_REPLAY:g} s per replay it scores (a default), "
        "times the CPUs the study declares per cell; compute only, no waiting")


def cost_cells(cost: Cost) -> tuple[str, ...]:
    return (*(f"{cost.cells.get(kind, 0):,}" for kind in ("train", "replay", "audit")), f"{cost.total:,}")


def shared_list(study: StudyEstimate) -> str:
    ordered = sorted(study.shared_with.items(), key=lambda item: -item[1])
    return ", ".join(f"{count:,} with {name}" for name, count in ordered)


def store_line(result: Estimate, store_state: StoreState) -> str:
    if store_state.root is None:
        return "no --store: planned as if nothing were committed"
    if not store_state.exists:
        return f"store {store_state.root} does not exist or holds nothing yet: planned as if empty"
    return (f"store {store_state.root}: {len(store_state.committed):,} committed cells, "
            f"{result.distinct.committed:,} of them in these studies")


def hours(seconds: float) -> str:
    return f"{seconds / 3600:,.1f}" if seconds >= 360 else f"{seconds / 3600:,.3f}"


def number(value: float | None) -> str:
    if value is None:
        return "?"
    return f"{value:,.0f}" if value >= 100 else f"{value:.3g}"


def say(text: str) -> None:
    console.print(text, highlight=False, markup=False)
