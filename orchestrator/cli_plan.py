"""`pgsim plan`: what the given studies cost together before any cell runs, against what a store already holds.

Printing only: the plan is service.plan_studies (the store read in one listing of its manifests and a sample of its
train_log and episodes parts, the arithmetic orchestrator/estimate.py's).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from pgsim.orchestrator.cli_common import app, console, fail, load_source
from pgsim.orchestrator.estimate import (
    DEFAULT_AUDIT_S_PER_REPLAY,
    DEFAULTS_MEASURED_AT,
    Cost,
    Estimate,
    StudyEstimate,
)
from pgsim.orchestrator.service import StoreState, StudyPlan, plan_studies

TABLE_WIDTH = 120


@app.command()
def plan(specs: list[Path] = typer.Argument(..., help="Study specs (YAML), planned together."),
         store: str | None = typer.Option(None, "--store", help="Store to plan against (read only); none or a "
                                             "missing directory plans as if empty."),
         output_format: str = typer.Option("text", "--format", help="text or json")) -> None:
    """Cells, shared cells, cells already in the store, env steps to train and core-hours, before anything runs."""
    if output_format not in {"text", "json"}:
        fail(f"--format {output_format!r}: expected text or json")
    result = plan_studies([load_source(path) for path in specs], store)  # a spec's problems as every command prints
    if output_format == "json":
        sys.stdout.write(json.dumps(result.as_dict(), indent=2) + "\n")
        return
    print_plan(result)


# -- printing ------------------------------------------------------------------------------------------------------
def print_plan(plan_: StudyPlan) -> None:
    result, store_state, conflicts = plan_.estimate, plan_.store, plan_.conflicts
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
    if result.distinct.retrained_cells:
        say(f"{result.distinct.retrained_cells:,} cells follow a resume state or checkpoint the store no longer "
            f"holds (pgsim prune): each retrains its run from an earlier step first, "
            f"{result.distinct.retrained_steps:,} env steps in all, counted above")
    for conflict in conflicts:
        say(f"pgsim run would refuse {conflict.spec}: study {conflict.study!r} is in the store with other cells "
            f"(recorded from {conflict.recorded_from or 'an unrecorded spec'}: {conflict.recorded_cells:,} cells, "
            f"{conflict.shared_cells:,} of them in this spec's {conflict.given_cells:,}); rename it")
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
