"""The visual audit's tables (paper Tables XVIII-XX) from the DuckDB views: the inputs are read by
`pgsim.analysis.audit_data` (which defines them), the selectors, regret, bootstrap and scorer metrics are the pure
functions of `pgsim.analysis.selection`.

Per (study, budget, task) the candidates are the methods of the study spec's audit.selection.pool (None: every
method), one checkpoint per seed. A method's score is the mean over the seeds every candidate has (paired seeds);
a method without a visual cost is no candidate (a note says so), so every selector chooses from the same methods.
Tables XVIII and XIX select at the study's smallest budget unless given one (the paper's early-budget 65k). The
selectors see the nominal replay; the nominal and stable targets are scored on the nominal_heldout replay (other
episode draws of the same conditions) where every candidate has one, else on the selectors' own episodes (a note
says which: then source-only's nominal regret is 0 by construction).

Table XX scores clips: the audited nominal episodes (visual_costs rows), each encoder's cost against an exploit
label: episodes.exploit where the task measures it (the toy), else a source success that did not hold the goal.

Every title names the encoder, the pool and alpha.
"""

from __future__ import annotations

from dataclasses import dataclass

import duckdb
import numpy as np

from pgsim.analysis.aggregates import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, grid_scope, query_rows
from pgsim.analysis.audit_data import (
    AUDIT_HINT,
    HELD_OUT_FAMILY,
    HELD_OUT_TARGETS,
    MAIN_COSTS_SQL,
    SELECTOR_HEADINGS,
    STABLE_TARGET,
    AuditSettings,
    Checkpoint,
    attach_audit_settings,
    audit_settings,
    checkpoints,
    selection_budget,
    target_label,
)
from pgsim.analysis.evidence import Evidence, GridTask, MissingEvidence
from pgsim.analysis.formatting import at_budget, join_and, of_study, seed_ranges
from pgsim.analysis.render import TableResult
from pgsim.analysis.selection import SELECTORS, bootstrap_selection, resample_means, scorer_ablation, select
from pgsim.analysis.vocabulary import STRICT_FAMILIES, encoder_label, method_order, short_label, task_rank

__all__ = ["AUDIT_TABLES", "MissingEvidence", "attach_audit_settings", "audit_settings", "bootstrap_cells",
           "selection_cells", "table_xix", "table_xviii", "table_xx"]


# -- the candidates of one (study, budget, task) ----------------------------------------------------------------
@dataclass
class SelectionCell:
    """Seed-aligned inputs of the selectors for one task: arrays (num_methods, num_seeds)."""

    slot: GridTask
    settings: AuditSettings
    methods: list[str]
    seeds: list[int]
    source: np.ndarray
    costs: np.ndarray
    targets: dict[str, np.ndarray]
    """target name -> rates, in STRICT_FAMILIES order, then 'stable'"""
    held_out: bool = False
    """the nominal and stable targets come from the nominal_heldout replay (else from the source draws)"""

    def means(self, values: np.ndarray) -> np.ndarray:
        """Per-method means over the seeds, summed in seed order (as the bootstrap sums its resamples)."""
        return resample_means(values, np.arange(len(self.seeds))[None, :])[:, 0]


def selection_cells(con: duckdb.DuckDBPyConnection, table: str, study: str | None,
                    budget: int | None) -> tuple[Evidence, list[SelectionCell]]:
    """The candidates of every task in scope at the selection budget, and the Evidence of those left out."""
    budget = selection_budget(con, study, budget)
    settings = audit_settings(con, study)
    evidence = Evidence(table, "audited nominal episodes (a visual_cost) of at least two candidate methods",
                        grid_scope(con, study, budget), study, budget)
    points = checkpoints(con, study, budget)
    cells = []
    for slot in evidence.scope:
        audit = settings.get(slot.study)
        if audit is None:
            evidence.note(slot, f"no visual audit for {evidence.where(slot)} ({AUDIT_HINT})", touch=False)
            continue
        cell = _candidates(slot, audit, points.get(slot, {}), evidence)
        if cell is not None:
            evidence.accept(slot, touch=True)
            cells.append(cell)
    evidence.raise_if_empty(AUDIT_HINT)
    return evidence, cells


def _candidates(slot: GridTask, audit: AuditSettings, points: dict[tuple[str, int], Checkpoint],
                evidence: Evidence) -> SelectionCell | None:
    where = evidence.where(slot)
    present = method_order(method for method, _ in points)
    pool = present if audit.pool is None else method_order(audit.pool)
    absent = [m for m in pool if m not in present]
    if absent:
        evidence.note(slot, f"pool method(s) {join_and(absent)} have no checkpoints for {where}")
    seeds = {m: {s for (name, s), p in points.items() if name == m and p.cost is not None} for m in pool}
    unscored = [m for m in pool if m in present and not seeds[m]]
    if unscored:
        evidence.note(slot, f"{join_and(unscored)} on {where} have no visual cost ({audit.encoder}) and are no "
                            "candidates")
    methods = [m for m in pool if seeds.get(m)]
    shared = sorted(set.intersection(*(seeds[m] for m in methods))) if methods else []
    if len(methods) < 2 or not shared:
        evidence.note(slot, f"fewer than two methods with visual costs on shared seeds for {where}"
                            + (f" (only {join_and(methods)})" if methods else ""), touch=bool(methods))
        return None
    unpaired = sorted(set().union(*(seeds[m] for m in methods)) - set(shared))
    if unpaired:
        evidence.note(slot, f"{where}: seeds {seed_ranges(unpaired)} lack a visual cost of some candidate and are "
                            "left out")

    def grid(value) -> np.ndarray:
        return np.array([[value(points[(m, s)]) for s in shared] for m in methods], dtype=np.float64)

    # The nominal and stable targets are scored on the held-out nominal replay when every candidate has one, so
    # that they are not the source signal's own episodes (source-only's regret would be 0 there by construction).
    held_out = all(points[(m, s)].held_out for m in methods for s in shared)
    if not held_out and any(p.held_out for p in points.values()):
        lacking = [m for m in methods if any(not points[(m, s)].held_out for s in shared)]
        evidence.note(slot, f"{where}: no {HELD_OUT_FAMILY} replay of {join_and(lacking)}; the nominal and stable "
                            "targets are scored on the source draws")

    def rate(point: Checkpoint, target: str) -> float:
        return point.held_out[target] if held_out and target in HELD_OUT_TARGETS else point.targets[target]

    targets = {}
    for target in [f for f in STRICT_FAMILIES if any(f in p.targets for p in points.values())] + [STABLE_TARGET]:
        lacking = [m for m in methods if any(target not in points[(m, s)].targets for s in shared)]
        if lacking:
            evidence.note(slot, f"{where}: no {target} episodes of {join_and(lacking)}; not a target")
            continue
        targets[target] = grid(lambda p, target=target: rate(p, target))
    return SelectionCell(slot, audit, methods, shared, grid(lambda p: p.source), grid(lambda p: p.cost), targets,
                         held_out)


def target_draws_note(cells: list[SelectionCell]) -> str:
    """Which episodes the nominal and stable targets are scored on, for a table's notes."""
    held = [c.slot.task for c in cells if c.held_out]
    source = [c.slot.task for c in cells if not c.held_out]
    own = (f"nominal and stable targets from the held-out nominal replay ({HELD_OUT_FAMILY}: the nominal conditions "
           "on episode draws the source signal did not see)")
    same = ("the nominal target is the source criterion's own episodes, so source-only's nominal regret is 0 unless "
            f"tied (add the {HELD_OUT_FAMILY} family to score it on separate draws)")
    if not source:
        return own
    if not held:
        return same
    return f"{join_and(held)}: {own}; {join_and(source)}: {same}"


def _one_setting(cells: list[SelectionCell]) -> str:
    texts = sorted({cell.settings.describe() for cell in cells})
    return texts[0] if len(texts) == 1 else "settings per study: " + "; ".join(texts)


def _pick_text(method: str, tied: bool) -> str:
    return short_label(method) + (" (tie)" if tied else "")


def _signed_pp(value: float) -> str:
    return f"{round(value, 1) + 0.0:+.1f}"


# -- Table XVIII ------------------------------------------------------------------------------------------------
def table_xviii(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XVIII: per task and target, the source-only, combined and visual-cost-only picks and their regret
    (oracle target % - picked target %, pp), at the selection budget (the study's smallest unless given)."""
    evidence, cells = selection_cells(con, "XVIII", study, budget)
    body, tied = [], False
    for cell in cells:
        source, costs = cell.means(cell.source), cell.means(cell.costs)
        for target, values in cell.targets.items():
            chosen = select(source, costs, cell.means(values), cell.settings.alpha)
            tied |= any(chosen.tied.values())
            row = [cell.slot.task, target_label(target, cell.held_out)]
            for name in SELECTORS:
                row += [_pick_text(cell.methods[chosen.picks[name]], chosen.tied[name]),
                        _signed_pp(chosen.regrets[name])]
            body.append((cell.slot, row + [f"{chosen.oracle_value:.1f}"]))
    notes = [f"source = nominal success_once; combined = source − α × the within-task min-max normalized mean "
             f"visual cost; visual-cost = the lowest mean cost; regret = oracle − picked target, pp; means over "
             f"seeds {join_and(sorted({seed_ranges(c.seeds) for c in cells}))}",
             target_draws_note(cells) + "; stable = nominal stable_success (the goal held over the final 5 steps)"]
    if tied:
        notes.append("(tie): two or more candidates share the top score; the first in method order is taken")
    return evidence.result(
        "Table XVIII. Strict-target checkpoint selection: source-only vs combined (source − α × normalized visual "
        f"cost) vs visual-cost-only picks, regret = oracle − picked (pp); {_one_setting(cells)}",
        ["Task", "Target", *[f"{SELECTOR_HEADINGS[n]} {what}" for n in SELECTORS for what in ("pick", "reg. pp")],
         "Oracle %"], body, extra_notes=notes)


# -- Table XIX --------------------------------------------------------------------------------------------------
def bootstrap_cells(cells: list[SelectionCell]):
    """(cell, target, SelectionBootstrap) for every non-stable target: BOOTSTRAP_RESAMPLES paired-seed resamples,
    each from a fresh generator seeded BOOTSTRAP_SEED (the same draws for every target of a task)."""
    for cell in cells:
        for target, values in cell.targets.items():
            if target != STABLE_TARGET:
                yield cell, target, bootstrap_selection(cell.source, cell.costs, values, cell.settings.alpha,
                                                        BOOTSTRAP_RESAMPLES,
                                                        rng=np.random.default_rng(BOOTSTRAP_SEED))


def table_xix(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XIX: paired-seed bootstrap of source-only vs combined selection per task and non-stable target."""
    evidence, cells = selection_cells(con, "XIX", study, budget)
    body = [(cell.slot, [cell.slot.task, target_label(target, cell.held_out), f"{b.p_source_oracle:.2f}",
                         f"{b.p_combined_oracle:.2f}",
                         f"{_signed_pp(b.delta_mean)} [{_signed_pp(b.low)}, {_signed_pp(b.high)}]",
                         f"{b.p_combined_better:.2f}"])
            for cell, target, b in bootstrap_cells(cells)]
    single = [cell.slot.task for cell in cells if len(cell.seeds) == 1]
    notes = [f"each resample draws seeds with replacement, the same draw for every method "
             f"({BOOTSTRAP_RESAMPLES:,} resamples); P(· = or.): share of resamples whose pick has zero regret; "
             "Δ regret = source-only − combined regret, pp, mean over resamples [95% percentile interval] "
             "(positive: combined better); P(comb > src): share where combined's regret is lower",
             target_draws_note(cells)]
    if single:
        notes.append(f"{join_and(single)}: one paired seed, so every resample is the sample itself")
    return evidence.result(
        f"Table XIX. Paired-seed bootstrap of source-only vs combined selection; {_one_setting(cells)}",
        ["Task", "Target", "P(src = or.)", "P(comb = or.)", "Δ regret pp [95% CI]", "P(comb > src)"], body,
        extra_notes=notes)


# -- Table XX ---------------------------------------------------------------------------------------------------
CLIPS_SQL = f"""
SELECT v.study, v.budget, v.task, v.encoder, v.visual_cost,
       coalesce(e.exploit, e.success_once AND NOT e.stable_success) AS exploit
FROM ({MAIN_COSTS_SQL}) v JOIN episodes e ON e.study = v.study AND e.cell_id = v.replay_cell_id
     AND e.variant = v.variant AND e.episode = v.episode
WHERE v.family = 'nominal' AND ($study IS NULL OR v.study = $study) AND ($budget IS NULL OR v.budget = $budget)
ORDER BY v.study, v.budget, v.task, v.encoder, v.replay_cell_id, v.variant, v.episode"""
POOLED = "All tasks"


def table_xx(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> TableResult:
    """Table XX: per task (and pooled) and encoder, the mean cost of exploit vs non-exploit clips, the AUC and
    the tie-aware top-10 precision of the cost as an exploit detector."""
    settings = audit_settings(con, study)
    clips: dict[tuple[GridTask, str], list[tuple[float, bool]]] = {}
    unscored: dict[tuple[GridTask, str], int] = {}
    for row in query_rows(con, CLIPS_SQL, {"study": study, "budget": budget}):
        key = (GridTask(row["study"], row["budget"], row["task"]), row["encoder"])
        if row["visual_cost"] is None:
            unscored[key] = unscored.get(key, 0) + 1
        else:
            clips.setdefault(key, []).append((row["visual_cost"], bool(row["exploit"])))
    slots = sorted({slot for slot, _ in clips}, key=lambda g: (g.study, g.budget, task_rank(g.task)))
    if not slots:
        raise MissingEvidence(f"Table XX needs audited nominal episodes with a visual cost{of_study(study)}"
                              f"{at_budget(budget)}; the store has no visual_costs rows there ({AUDIT_HINT})")
    evidence = Evidence("XX", "audited nominal episodes", slots, study, budget)
    body, notes = [], []
    gaps: dict[str, list[str]] = {"no exploit clip": [], "no non-exploit clip": [], "fewer": []}
    for grid in sorted({(s.study, s.budget) for s in slots}):
        tasks = [s for s in slots if (s.study, s.budget) == grid]
        audit = settings.get(grid[0])
        encoders = ordered_encoders({encoder for (slot, encoder) in clips if slot in tasks}, audit)
        for slot in tasks + ([GridTask(grid[0], grid[1], POOLED)] if len(tasks) > 1 else []):
            evidence.accept(slot)
            for encoder in encoders:
                pairs = [c for s in tasks if slot.task in (POOLED, s.task) for c in clips.get((s, encoder), [])]
                if pairs:
                    body.append((slot, _ablation_row(slot.task, encoder, pairs, gaps)))
    for (slot, encoder), count in sorted(unscored.items(), key=lambda item: (item[0][0].task, item[0][1])):
        notes.append(f"{slot.task} / {encoder}: {count} audited episode(s) without a cost (no manifold) left out")
    notes = _gap_notes(gaps) + notes
    notes.insert(0, "clips: audited nominal episodes; exploit: the episode's exploit column where the task measures "
                    "it (the toy), else a source success that did not hold the goal (success_once and not "
                    "stable_success); AUC: P(an exploit clip costs more than a non-exploit one), ties 1/2; top-10: "
                    "expected exploit share among the 10 costliest clips, ties broken at random")
    encoders = list(dict.fromkeys(row[1] for _, row in body))
    return evidence.result(
        f"Table XX. Scorer ablation of the visual channel on the audited nominal clips: {join_and(encoders)} cost "
        "as an exploit detector (tie-aware top-10 precision)",
        ["Task", "Encoder", "Clips", "Exploit clips", "Exploit cost", "Non-exploit cost", "AUC", "Top-10 precision"],
        body, extra_notes=notes)


def ordered_encoders(present: set[str], audit: AuditSettings | None) -> list[str]:
    """The encoders present, the study's primary first, then its compared ones, then any other by name."""
    first = [e for e in (audit.encoders if audit else ()) if e in present]
    return first + sorted(present - set(first))


def _ablation_row(task: str, encoder: str, pairs: list[tuple[float, bool]], gaps: dict[str, list[str]]) -> list:
    """A Table XX row; `gaps` collects the rows whose AUC is undefined or whose top-10 is over fewer clips."""
    costs, exploit = np.array([c for c, _ in pairs]), np.array([x for _, x in pairs], dtype=bool)
    result = scorer_ablation(costs, exploit)
    undefined = result.exploit_clips in (0, result.clips)
    if undefined:
        gaps["no exploit clip" if result.exploit_clips == 0 else "no non-exploit clip"].append(f"{task} / {encoder}")
    elif result.k < 10:
        gaps["fewer"].append(f"{task} / {encoder} (top {result.k})")

    def number(value: float) -> str | None:
        return None if np.isnan(value) else f"{value:.3f}"

    return [task, encoder_label(encoder), result.clips, result.exploit_clips, number(result.exploit_cost),
            number(result.other_cost), None if undefined else number(result.auc),
            None if undefined else number(result.top_k)]


def _gap_notes(gaps: dict[str, list[str]]) -> list[str]:
    notes = [f"{which}: {join_and(rows)} — AUC and top-10 precision undefined (—), not estimated"
             for which, rows in gaps.items() if which != "fewer" and rows]
    if gaps["fewer"]:
        notes.append(f"fewer than 10 clips, top-k over all of them: {join_and(gaps['fewer'])}")
    return notes


# -- the checklist's "audit signals" row -------------------------------------------------------------------------
def audit_signal(con: duckdb.DuckDBPyConnection, study: str | None, budget: int, task: str) -> str | None:
    """What the audit says about `task` at `budget`, in one line for the verdict's and report's checklist row: the
    encoder, how the combined selector's regret compares with source-only's on the strict targets (Table XVIII)
    and how well the cost separates exploit clips (Table XX AUC); None when the task has no audit there."""
    count_row = con.execute("SELECT count(visual_cost) FROM visual_costs WHERE task = $task AND budget = $budget "
                            "AND ($study IS NULL OR study = $study)",
                            {"task": task, "budget": budget, "study": study}).fetchone()
    assert count_row is not None  # count() gives one row
    (scored,) = count_row
    if not scored:  # no audit here: answer without reading the episodes
        return None
    settings = audit_settings(con, study)
    parts = []
    try:
        _, cells = selection_cells(con, "XVIII", study, budget)
    except MissingEvidence:
        cells = []
    for cell in (c for c in cells if c.slot.task == task):
        source, costs = cell.means(cell.source), cell.means(cell.costs)
        outcome = {"better": 0, "tied": 0, "worse": 0}
        for target, values in cell.targets.items():
            if target != STABLE_TARGET:
                regrets = select(source, costs, cell.means(values), cell.settings.alpha).regrets
                delta = regrets["source"] - regrets["combined"]
                outcome["better" if delta > 0 else "worse" if delta < 0 else "tied"] += 1
        parts.append(f"selection over {cell.settings.pool_text()} (α = {cell.settings.alpha:g}): combined regret "
                     f"below source-only's on {outcome['better']}, equal on {outcome['tied']}, above on "
                     f"{outcome['worse']} of {sum(outcome.values())} strict targets (Table XVIII)")
    aucs = []
    for row in query_rows(con, CLIPS_SQL, {"study": study, "budget": budget}):
        if row["task"] == task and row["visual_cost"] is not None:
            aucs.append((row["encoder"], row["visual_cost"], bool(row["exploit"])))
    primary = [s for name, s in settings.items() if study is None or name == study]
    for encoder in ordered_encoders({e for e, _, _ in aucs}, primary[0] if primary else None):
        mine = [(c, x) for e, c, x in aucs if e == encoder]
        result = scorer_ablation(np.array([c for c, _ in mine]), np.array([x for _, x in mine], dtype=bool))
        if 0 < result.exploit_clips < result.clips:
            parts.append(f"{encoder_label(encoder)} exploit AUC {result.auc:.2f} on {result.clips} clips (Table XX)")
    if not parts:
        return None
    return f"encoder {encoder_label(primary[0].encoder)}: " + "; ".join(parts) if primary else "; ".join(parts)


AUDIT_TABLES = {"XVIII": table_xviii, "XIX": table_xix, "XX": table_xx}
"""The audit's tables by paper number, each (connection, study=None, budget=None)."""
