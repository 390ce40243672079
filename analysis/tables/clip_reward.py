"""Table XXII: the CLIP-reward stress baseline, the frozen visual prior moved into the PPO reward (r_t - alpha x the
per-step visual cost; method `clip_reward`, cost form `visual`), against PG-SimRL and the cheap controls.

Rows, per (study, budget, task): PG-SimRL, each visual-cost method (by alpha, its lambda), then Domain rand.,
Smoothness and Vanilla PPO where the store has them. Source, shift avg. and shift worst are the per-seed values of
`seed_summary` (as Tables VII and XXI), % mean ± sd over seeds; "vs. PG-SimRL" is the paired-seed bootstrap of the
shift average, visual method − pg, on the seeds both have (`pgsim.analysis.tables`, "Definitions").

The visual methods' encoder is the study's audit encoder (schema/cells.py gives every visual train cell the study's
`audit.encoder`), read from the stored spec (`audit_data.audit_settings`). A note under the table gives what the
visual term cost per training step in this store: seconds per 1,000 env steps of the visual runs and of the pg
runs, from train_log's `steps_per_s` (each PPO iteration's wall time: the rollout, with its rendering and scoring,
and the update), with their ratio.
"""

from __future__ import annotations

from typing import Any

import duckdb

from pgsim.analysis.aggregates import (
    BOOTSTRAP_RESAMPLES,
    SHIFT_NEEDS,
    grid_scope,
    per_seed_groups,
    query_rows,
    seed_bootstrap,
    shift_rows,
    shift_values,
)
from pgsim.analysis.audit_data import audit_settings
from pgsim.analysis.evidence import Evidence, GridTask, MissingEvidence
from pgsim.analysis.formatting import at_budget, delta_text, join_and, of_study, pct, pct_pm, pm, seed_ranges
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import SeedPairs, mean_and_sd
from pgsim.analysis.vocabulary import (
    CLIP_REWARD_BASELINES,
    CLIP_REWARD_TABLE_LABELS,
    LEARNED_SAFETY_METHOD,
    encoder_label,
)
from pgsim.schema.registry import VISUAL_METHODS

VISUAL_COST = VISUAL_METHODS["clip_reward"]["cost"]
"""The cost form that marks a method as a CLIP-reward one (whatever its name)."""
PG = LEARNED_SAFETY_METHOD
CLIP_REWARD_HINT = "run dags/clip-reward.yaml"
NEEDS = f"{PG} and a clip_reward method (cost form {VISUAL_COST}) {SHIFT_NEEDS}"

# One value per training run: its mean seconds per 1k env steps over its PPO iterations up to the budget. A run's
# iterations all hold the same batch, so the mean of 1000 / steps_per_s is its total time over its total steps.
COST_SQL = """
SELECT method, run_id, count(*) AS iterations,
       list_avg(list(1000.0 / steps_per_s ORDER BY iteration)) AS seconds_per_1k
FROM train_log
WHERE steps_per_s > 0 AND study = $study AND task = $task AND step <= $budget AND list_contains($methods, method)
GROUP BY method, run_id
ORDER BY method, run_id"""


def table_xxii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XXII: source, shift avg. and worst shift of pg, every visual-cost method and the cheap controls, each
    visual method's shift avg. against pg by paired-seed bootstrap, and the visual term's measured cost per step."""
    rows = shift_rows(con, study, budget)
    visual = {(GridTask(r["study"], r["budget"], r["task"]), r["method"]): float(r["lambda"])
              for r in rows if r["cost"] == VISUAL_COST}
    shown = {PG, *CLIP_REWARD_BASELINES} | {method for _, method in visual}
    groups = per_seed_groups(rows, lambda r: r["method"] if r["method"] in shown else None, shift_values)
    evidence = Evidence("XXII", NEEDS, grid_scope(con, study, budget), study, budget)
    if not evidence.scope:
        evidence.raise_if_empty(CLIP_REWARD_HINT)
    if not visual:
        raise MissingEvidence(f"Table XXII needs {NEEDS}; the store has no clip_reward method{of_study(study)}"
                              f"{at_budget(budget)} ({CLIP_REWARD_HINT})")
    encoders = {name: settings.encoder for name, settings in audit_settings(con, study).items()}
    body_rows: list[tuple[GridTask, list[Any]]] = []
    table_notes: list[str] = []
    for slot in evidence.scope:
        methods = sorted((m for s, m in visual if s == slot), key=lambda m: (visual[slot, m], m))
        found = groups.get(slot, {})
        if not methods:
            evidence.note(slot, f"no clip_reward (cost form {VISUAL_COST}) episodes for {evidence.where(slot)}",
                          touch=False)
            continue
        if not evidence.check(slot, found, [PG, *methods]):
            continue
        rows_of_slot = slot_rows(evidence, slot, found, {m: visual[slot, m] for m in methods}, table_notes)
        if rows_of_slot is None:
            continue
        body_rows += [(slot, row) for row in rows_of_slot]
        table_notes.append(step_cost_note(con, evidence, slot, methods))
    evidence.raise_if_empty(CLIP_REWARD_HINT)
    shown_slots = list(dict.fromkeys(slot for slot, _ in body_rows))
    return evidence.result(
        "Table XXII. Limited trained CLIP-reward baseline: the frozen prior in the PPO reward (r − α × per-step "
        f"visual cost), {encoder_text(shown_slots, encoders)}{budget_text(shown_slots)}; source, shift avg., shift "
        f"worst, % mean ± sd over seeds; vs. PG-SimRL: paired-seed bootstrap ({BOOTSTRAP_RESAMPLES:,} resamples) "
        "of the shift avg., pp [95% CI]",
        ["Task", "Method", "Seeds", "Source (%)", "Shift avg. (%)", "Shift worst (%)", "vs. PG-SimRL (pp)",
         "P(Δ > 0)"], body_rows, extra_notes=table_notes)


def slot_rows(evidence: Evidence, slot: GridTask, found: dict, lambdas: dict[str, float],
              notes: list[str]) -> list[list] | None:
    """The task's rows: pg, the visual methods with their bootstrap against pg, the cheap controls it has; None
    (the task dropped, with a note) when a visual method shares no seed with pg. Seeds one side of a pair lacks
    are named in `notes`."""
    shift_avg = {method: {seed: values[1] for seed, values in found[method].items()} for method in [PG, *lambdas]}
    paired: dict[str, SeedPairs] = {}
    for method in lambdas:
        method_pairs = evidence.pair_seeds(slot, shift_avg, method, PG)
        if method_pairs is None:
            return None
        paired[method] = method_pairs
    rows = [method_row(slot, CLIP_REWARD_TABLE_LABELS[PG], found[PG])]
    for method, lam in lambdas.items():
        pairs = paired[method]
        if pairs.unpaired:
            notes.append(f"{evidence.where(slot)}: the Δ of {method} pairs seeds {seed_ranges(pairs.seeds)} with "
                         f"{PG}; seeds {seed_ranges(pairs.unpaired)} have no pair and are left out of it")
        rows.append(method_row(slot, visual_label(method, lam), found[method], pairs))
    absent = [method for method in CLIP_REWARD_BASELINES if not found.get(method)]
    if absent:
        evidence.note(slot, f"no {join_and(absent, 'or')} episodes for {evidence.where(slot)}: "
                            f"{'that row is' if len(absent) == 1 else 'those rows are'} left out")
    rows += [method_row(slot, CLIP_REWARD_TABLE_LABELS[method], found[method])
             for method in CLIP_REWARD_BASELINES if found.get(method)]
    return rows


def method_row(slot: GridTask, label: str, per_seed: dict[int, tuple[float, float, float]],
               pairs: SeedPairs | None = None) -> list:
    """Task, method, seed count, source / shift avg. / worst shift (% mean ± sd), and against pg when `pairs`."""
    source, shift, worst = zip(*per_seed.values())
    against: list[str | None] = [None, None]
    if pairs is not None:
        delta = seed_bootstrap(pairs)
        against = [delta_text(delta), pct(delta.prob_positive)]
    return [slot.task, label, len(per_seed), pct_pm(source), pct_pm(shift), pct_pm(worst), *against]


def visual_label(method: str, lam: float) -> str:
    """'CLIP-reward (α=0.05)', with the method's own name where it is not clip_reward's default for that alpha."""
    alpha = f"{lam:g}"
    default = lam == VISUAL_METHODS["clip_reward"]["lambda"] and method == "clip_reward"
    own = "" if default or method == f"clip_reward@{lam:g}" else f"; {method}"
    return f"CLIP-reward (α={alpha}{own})"


def encoder_text(slots: list[GridTask], encoders: dict[str, str]) -> str:
    """'encoder EfficientNet-Lite0 (ImageNet)', or the encoder of each study when the shown studies differ."""
    named = {slot.study: encoders.get(slot.study) for slot in slots}
    if len(set(named.values())) == 1:
        (encoder,) = set(named.values())
        return f"encoder {encoder_label(encoder)}" if encoder else "encoder not recorded (no audit in the store)"
    return "encoders " + ", ".join(f"{name}: {encoder_label(encoder) if encoder else 'not recorded'}"
                                   for name, encoder in sorted(named.items()))


def budget_text(slots: list[GridTask]) -> str:
    """Nothing for one budget (the title's suffix names it), else the budgets the Budget column holds."""
    budgets = sorted({slot.budget for slot in slots})
    return "" if len(budgets) == 1 else f", at {join_and([f'{b:,}' for b in budgets])} steps"


def step_cost_note(con: duckdb.DuckDBPyConnection, evidence: Evidence, slot: GridTask, visual: list[str]) -> str:
    """What the visual term cost per training step on this task: seconds per 1k env steps of the visual runs and
    of the pg runs (mean ± sd over runs), and their ratio; or what train_log lacks to say it."""
    rows = query_rows(con, COST_SQL, {"study": slot.study, "task": slot.task, "budget": slot.budget,
                                      "methods": [PG, *visual]})
    runs = {"visual": [r["seconds_per_1k"] for r in rows if r["method"] in visual],
            PG: [r["seconds_per_1k"] for r in rows if r["method"] == PG]}
    where = f"cost per training step, {evidence.where(slot)}"
    lacking = [name for name, values in (("clip_reward", runs["visual"]), (PG, runs[PG])) if not values]
    if lacking:
        return (f"{where}: train_log has no iterations of the {join_and(lacking)} runs up to {slot.budget:,} steps "
                "(no steps_per_s to compare)")
    (visual_mean, visual_sd), (pg_mean, pg_sd) = mean_and_sd(runs["visual"]), mean_and_sd(runs[PG])
    return (f"{where}: {runs_text(runs['visual'], 'clip_reward')} took {pm(visual_mean, visual_sd, 2)} s per 1k "
            f"env steps, {runs_text(runs[PG], PG)} {pm(pg_mean, pg_sd, 2)} s: {visual_mean / pg_mean:.1f}× pg "
            f"(train_log: a run's mean 1000 / steps_per_s over its PPO iterations up to {slot.budget:,} steps, "
            "each timing its rollout, with the visual term's rendering and scoring, and its update; ± is the sd "
            "over runs; wall time on whichever machine ran each cell)")


def runs_text(values: list[float], method: str) -> str:
    return f"the {method} run" if len(values) == 1 else f"the {len(values)} {method} runs"
