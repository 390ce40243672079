"""`pgsim plan`: the paper's five studies share one cell pool, a study given after another pays only for what it
adds, and a store's committed cells and measured rates go into what is left to train and its core-hours."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import duckdb
import pytest
from conftest import write_spec
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app
from pgsim.orchestrator.estimate import (
    DEFAULT_AUDIT_S_PER_REPLAY,
    DEFAULT_LEAN_SPEEDUP,
    DEFAULT_TRAIN_START_S,
    DEFAULT_TRAIN_STEPS_PER_S,
    default_rates,
    estimate_studies,
)
from pgsim.schema.cells import canonical_json, expand_cells
from pgsim.schema.spec import load_spec

DAGS = Path(__file__).resolve().parents[1] / "dags"
PAPER_STUDIES = ["paper-131k", "budget-262k", "selection-65k", "energy-sweep", "dr-tuning"]


def paper_specs(*names: str):
    return [load_spec(DAGS / f"{name}.yaml") for name in names or PAPER_STUDIES]


def invoke(*args) -> object:
    return CliRunner().invoke(app, ["plan", *map(str, args)])


def longest_budget_per_run(specs) -> dict[str, int]:
    """Each distinct training run (task, resolved method, seed, PPO and env settings) -> the largest budget any of
    the specs asks of it: an account of the pool by runs, independent of cells and segments."""
    runs: dict[str, int] = {}
    for spec in specs:
        for task in spec.tasks:
            for method in spec.resolved_methods():
                for seed in spec.seeds:
                    key = canonical_json([task, method, seed, spec.ppo.model_dump(), spec.env.model_dump()])
                    runs[key] = max(runs.get(key, 0), max(spec.budgets))
    return runs


# -- the paper's studies -------------------------------------------------------------------------------------------
def test_the_paper_studies_train_each_run_once():
    specs = paper_specs()
    result = estimate_studies(specs, committed=set())
    summed = sum(len(spec.tasks) * len(spec.methods) * len(spec.seeds) * max(spec.budgets) for spec in specs)
    distinct = sum(longest_budget_per_run(specs).values())
    assert result.separately.train_steps == summed == 61_931_520
    assert result.distinct.train_steps == distinct == 35_389_440  # 105 runs to 262k, 60 (sweep, DR) to 131k
    assert result.steps_ratio == pytest.approx(distinct / summed) and result.steps_ratio <= 0.65  # 0.571
    assert result.distinct.total == len({c.cell_id for s in specs for c in expand_cells(s)})
    # cells are shared too, but the goal is on env steps: the cell ratio moves with checkpoint_every and the families
    assert result.cells_ratio < 1  # 2,985 / 4,620 = 0.646 at 32,768-step checkpoints
    # with nothing committed everything is still to train, and the new cells in order add up to the distinct ones
    assert result.distinct.steps_to_train == distinct and result.distinct.committed == 0
    assert sum(study.new for study in result.studies) == result.distinct.total
    by_name = {study.study: study for study in result.studies}
    assert by_name["paper-131k"].shared == by_name["paper-131k"].cost.total  # budget-262k holds all of it
    assert by_name["budget-262k"].new == by_name["budget-262k"].cost.total - by_name["paper-131k"].cost.total
    assert by_name["dr-tuning"].shared == 0  # its DR settings are neither the default's nor each other's


def test_energy_sweep_after_paper_131k_trains_only_the_new_lambdas():
    paper, sweep = paper_specs("paper-131k", "energy-sweep")
    result = estimate_studies([paper, sweep], committed=set())
    sweep_plan = result.studies[1]
    paper_ids = {cell.cell_id for cell in expand_cells(paper)}
    new_cells = [cell for cell in expand_cells(sweep) if cell.cell_id not in paper_ids]
    new_methods = {(cell.parent or cell.identity)["method"]["name"] for cell in new_cells}
    assert new_methods == {"energy@0.02", "energy@0.1"}
    # per run: its segments up to 131k and its nominal + action_shift replays at 131k; 3 tasks x 5 seeds of each
    per_run = max(sweep.budgets) // sweep.ppo.checkpoint_every + len(sweep.replay.families)
    assert sweep_plan.new == len(new_cells) == 2 * 15 * per_run
    assert sweep_plan.shared_with == {"paper-131k": 3 * 15 * per_run}
    # the shared cells are pg, l1 and energy at 0.05: every train segment, and the nominal/action_shift replays
    shared = [cell for cell in expand_cells(sweep) if cell.cell_id in paper_ids]
    assert {(cell.parent or cell.identity)["method"]["name"] for cell in shared} == {"pg", "l1", "energy"}
    # once paper-131k is in a store, the sweep's steps to train are the two new lambdas' runs only
    after_paper = estimate_studies([sweep], committed=paper_ids)
    assert after_paper.distinct.steps_to_train == 2 * 3 * 5 * 131072
    assert after_paper.distinct.committed == len(shared) == 3 * 15 * per_run


def test_plan_cli_on_the_paper_studies_text_and_json():
    paths = [DAGS / f"{name}.yaml" for name in PAPER_STUDIES]
    text = invoke(*paths)
    assert text.exit_code == 0, text.output
    assert "35,389,440" in text.stdout and "61,931,520" in text.stdout and "= 0.571" in text.stdout
    sweep = next(study for study in estimate_studies(paper_specs(), set()).studies if study.study == "energy-sweep")
    assert (f"energy-sweep shares {sweep.shared:,} of its {sweep.cost.total:,} cells: "
            f"{sweep.shared_with['paper-131k']:,} with paper-131k, ") in text.stdout
    assert "no --store: planned as if nothing were committed" in text.stdout
    (train, replay), start = default_rates("PushCube-v1", "lean"), DEFAULT_TRAIN_START_S["PushCube-v1"]
    assert (f"PushCube-v1 (ManiSkill CPU, lean stepper): train {train:,.0f} steps/s (default) + {start:g} s start-up "
            f"per cell (default); replay {replay:.3g} s per episode (default)") in text.stdout
    assert "defaults: measured once at main " in text.stdout
    document = json.loads(invoke(*paths, "--format", "json").stdout)
    assert [study["study"] for study in document["studies"]] == PAPER_STUDIES
    distinct = distinct_cells_of(paper_specs())
    assert document["distinct"]["train_steps"] == 35_389_440
    assert document["distinct"]["cells"] == {kind: sum(cell.kind == kind for cell in distinct)
                                             for kind in ("train", "replay", "audit")}
    push_rate = next(rate for rate in document["rates"] if rate["task"] == "PushCube-v1")
    assert push_rate["train_source"] == push_rate["replay_source"] == push_rate["train_start_source"] == "default"
    # core-hours are the defaults' arithmetic: every train step over the task's rate, every replay episode at its cost
    expected = sum(cell_cost(cell) for cell in distinct)
    assert document["distinct"]["core_hours"] == pytest.approx(expected / 3600)


def distinct_cells_of(specs):
    return list({cell.cell_id: cell for spec in specs for cell in expand_cells(spec)}.values())


def cell_cost(cell) -> float:
    stepper = (cell.runtime or {}).get("stepper")
    if cell.kind == "train":
        task = cell.identity["task"]
        return DEFAULT_TRAIN_START_S[task] + cell.identity["ppo"]["checkpoint_every"] / default_rates(task, stepper)[0]
    if cell.kind == "audit":
        return len(cell.identity["scored"]) * DEFAULT_AUDIT_S_PER_REPLAY
    episodes = len(cell.identity["variants"]) * cell.identity["episodes"]
    return episodes * default_rates(cell.parent["task"], stepper)[1]


def test_plan_rates_follow_the_stepper():
    """The same cells (the stepper is not in an id), planned at the lean stepper's rates or ManiSkill's."""
    def plan(stepper: str | None):
        spec = paper_specs()[0]
        if stepper:
            spec = spec.model_copy(update={"env": spec.env.model_copy(update={"stepper": stepper})})
        return estimate_studies([spec], set())

    lean, maniskill, default = plan("lean"), plan("maniskill"), plan(None)
    assert lean.distinct.total == maniskill.distinct.total
    assert default.distinct.core_seconds == lean.distinct.core_seconds
    assert lean.distinct.core_seconds < maniskill.distinct.core_seconds / 1.5
    push = {rate.stepper: rate for rate in lean.rates + maniskill.rates if rate.task == "PushCube-v1"}
    assert push["maniskill"].train_steps_per_s == DEFAULT_TRAIN_STEPS_PER_S["PushCube-v1"]
    assert push["lean"].train_steps_per_s == pytest.approx(DEFAULT_TRAIN_STEPS_PER_S["PushCube-v1"]
                                                           * DEFAULT_LEAN_SPEEDUP["PushCube-v1"][0])
    assert push["lean"].label == "PushCube-v1 (ManiSkill CPU, lean stepper)"


# -- against a store -----------------------------------------------------------------------------------------------
def tiny_spec(folder: Path, study: str, budgets: str) -> Path:
    """A conftest tiny toy spec with one method and seed, cut into 512-step checkpoints (two PPO batches)."""
    path = write_spec(folder, study=study, methods="[pg]", seeds="[0]", budgets=budgets)
    text = path.read_text()
    if "checkpoint_every" not in text:
        path.write_text(text.replace("ppo:\n", "ppo:\n  checkpoint_every: 512\n", 1))
    return path


def test_a_store_with_committed_cells_and_its_measured_rates(tmp_path):
    store = tmp_path / "store with 'quotes'"
    short, longer = tiny_spec(tmp_path, "tiny-512", "[512]"), tiny_spec(tmp_path, "tiny-1536", "[512, 1536]")
    ran = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(short), "--store", str(store),
                          "--executor", "inprocess", "--no-progress"], capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stdout + ran.stderr
    short_cells, longer_cells = expand_cells(load_spec(short)), expand_cells(load_spec(longer))
    committed = {path.stem for path in (store / "manifests").glob("*.json")}
    assert committed == {cell.cell_id for cell in short_cells}

    document = json.loads(invoke(short, longer, "--store", store, "--format", "json").stdout)
    assert document["store"] == {"root": str(store), "exists": True, "committed_cells": len(committed)}
    short_plan, longer_plan = document["studies"]
    assert short_plan["committed"] == len(short_cells) and short_plan["steps_to_train"] == 0
    # the longer run continues the committed 512-step prefix: only its two later segments are still to train
    to_train = [cell for cell in longer_cells if cell.cell_id not in committed]
    assert longer_plan["committed"] == len(longer_cells) - len(to_train) == len(short_cells)
    assert longer_plan["steps_to_train"] == sum(cell.steps for cell in to_train) == 1024
    assert longer_plan["shared_with"] == {"tiny-512": len(short_cells)}

    # the rates are the store's own medians, read here with DuckDB straight from the parts
    con = duckdb.connect()
    steps_per_s = con.execute("SELECT median(steps_per_s), count(*) FROM read_parquet(?)",
                              [str(store / "train_log" / "**" / "*.parquet")]).fetchone()
    wall_s = con.execute("SELECT median(wall_s), count(*) FROM read_parquet(?)",
                         [str(store / "episodes" / "**" / "*.parquet")]).fetchone()
    (rate,) = document["rates"]
    assert rate["task"] == "PointMass1D-v0"
    assert rate["train_steps_per_s"] == pytest.approx(steps_per_s[0])
    assert rate["train_source"] == f"measured in the store (median of {steps_per_s[1]} PPO iterations of 1 cell)"
    assert rate["replay_s_per_episode"] == pytest.approx(wall_s[0])
    assert rate["replay_source"].startswith(f"measured in the store (median of {wall_s[1]} episodes of 2 cells")
    episodes = sum(len(cell.identity["variants"]) * cell.identity["episodes"] for cell in to_train
                   if cell.kind == "replay")
    trains = sum(cell.kind == "train" for cell in to_train)
    expected = trains * DEFAULT_TRAIN_START_S["PointMass1D-v0"] + 1024 / steps_per_s[0] + episodes * wall_s[0]
    assert longer_plan["core_hours"] == pytest.approx(expected / 3600)

    text = invoke(short, longer, "--store", store)
    assert text.exit_code == 0, text.output
    assert f"{len(committed)} committed cells, {len(committed)} of them in these studies" in text.stdout
    assert f"PointMass1D-v0 (the toy): train {steps_per_s[0]:,.0f} steps/s (measured in the store" in text.stdout
    assert "would refuse" not in text.stdout and document["refused_by_run"] == []

    # another spec under a name the store holds with other cells: planned, and said to be refused by `pgsim run`
    renamed = tmp_path / "other" / "tiny-512.yaml"
    renamed.parent.mkdir()
    renamed.write_text(longer.read_text().replace("study: tiny-1536", "study: tiny-512"))
    text = invoke(renamed, "--store", store)
    assert text.exit_code == 0, text.output
    assert (f"pgsim run would refuse {renamed}: study 'tiny-512' is in the store with other cells (recorded from "
            f"{short}: {len(short_cells)} cells, {len(short_cells)} of them in this spec's {len(longer_cells)})"
            in text.stdout)


def test_a_missing_store_plans_as_empty(tmp_path):
    spec = tiny_spec(tmp_path, "tiny", "[512, 1024]")
    missing = tmp_path / "not there"
    result = invoke(spec, "--store", missing)
    assert result.exit_code == 0, result.output
    assert f"store {missing} does not exist or holds nothing yet: planned as if empty" in result.stdout
    assert not missing.exists()  # planning writes nothing
    toy = DEFAULT_TRAIN_STEPS_PER_S["PointMass1D-v0"]
    assert f"PointMass1D-v0 (the toy): train {toy:,.0f} steps/s (default)" in result.stdout


# -- bad input -----------------------------------------------------------------------------------------------------
def test_bad_input_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("study: bad\ntasks: [PushCube-v1]\nmethods: [vanilla]\nseeds: [0]\nbudgets: [1000]\n")
    result = invoke(DAGS / "toy.yaml", bad)
    assert result.exit_code == 2 and "budgets" in result.stderr and "checkpoint" in result.stderr
    assert result.stdout == ""

    one, other = tiny_spec(tmp_path, "same", "[512]"), tmp_path / "copy.yaml"
    other.write_text(one.read_text().replace("budgets: [512]", "budgets: [1024]"))
    result = invoke(one, other)
    assert result.exit_code == 2 and f"{one} and {other} both name study 'same'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1

    result = invoke(one, "--format", "yaml")
    assert result.exit_code == 2 and "--format 'yaml': expected text or json" in result.stderr

    old_store = tmp_path / "old store"
    (old_store / "manifests").mkdir(parents=True)
    (old_store / "manifests" / "0123456789abcdef0123.json").write_text("{}")
    result = invoke(one, "--store", old_store)
    assert result.exit_code == 2 and "older pgsim" in result.stderr, result.output
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.output

    a_file = tmp_path / "a file"
    a_file.write_text("x")
    result = invoke(one, "--store", a_file)
    assert result.exit_code == 2 and "is a file, not a directory" in result.stderr


def test_plan_and_validate_of_an_audited_study_do_not_import_torch():
    """`pgsim plan` must answer in well under its 2 s goal: checking the audit's shipped EfficientNet weights once
    imported torch (1.3 s) through the architecture module. A fresh interpreter plans and validates the audited
    selection study and has not loaded torch."""
    script = f"""
import sys
from typer.testing import CliRunner
from pgsim.orchestrator.cli import app
for args in (["plan", {str(DAGS / "selection-65k.yaml")!r}], ["validate", {str(DAGS / "selection-65k.yaml")!r}]):
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, (args, result.output)
assert "torch" not in sys.modules, "torch was imported"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stdout[-1500:] + out.stderr[-1500:]


# -- the committed store -------------------------------------------------------------------------------------------
def test_a_replay_family_added_to_paper_131k_trains_nothing_on_the_committed_store(tmp_path):
    """Issue 19's promise of results/paper, pruned or not: paper-131k plus a held-out nominal replay family plans
    only the 105 new replay cells, against the committed 131k checkpoints, with nothing to train or retrain."""
    text = (DAGS / "paper-131k.yaml").read_text()
    grown = text.replace("study: paper-131k", "study: paper-131k-heldout").replace(
        "families: [nominal,", "families: [nominal, nominal_heldout,")
    assert grown.count("nominal_heldout") == 1
    spec = tmp_path / "paper-131k-heldout.yaml"
    spec.write_text(grown)
    result = invoke(spec, "--store", DAGS.parent / "results" / "paper", "--format", "json")
    assert result.exit_code == 0, result.output
    planned = json.loads(result.stdout)["distinct"]
    assert planned["cells"] == {"train": 420, "replay": 840} and planned["committed"] == 1155, planned
    assert (planned["steps_to_train"], planned["retrained_cells"], planned["retrained_steps"]) == (0, 0, 0), planned
    assert planned["episodes_to_replay"] == 105 * 32, planned  # one nominal variant per run, 32 episodes
