"""The gate itself: per task, the method's paired-seed comparisons against every cheap-control baseline on the
shifted and worst-shift success, the checklist beside them, the strict-family win counts, the audit signal."""

from __future__ import annotations

import dataclasses
import math

import duckdb

from pgsim.analysis.aggregates import TIE_TOLERANCE
from pgsim.analysis.formatting import pct
from pgsim.analysis.paired import SeedValues, paired_delta, seed_metrics
from pgsim.analysis.stats import mean_and_sd, pair_seeds
from pgsim.analysis.tables.audit import audit_signal
from pgsim.analysis.verdict.model import (
    CI_WIDTH_THRESHOLD_PP,
    DEFAULT_BASELINES,
    DEFAULT_METRIC,
    METRICS,
    SEED_SD_THRESHOLD_PP,
    ChecklistRow,
    Comparison,
    StrictWins,
    TaskVerdict,
    Verdict,
    VerdictError,
    pm_text,
)
from pgsim.analysis.verdict.stability import (
    PairedSeries,
    assess,
)
from pgsim.analysis.vocabulary import STRICT_FAMILIES, STRICT_SHIFT_FAMILIES
from pgsim.schema.registry import STABLE_WINDOW, task_info

INVENTORY_SQL = "SELECT DISTINCT study, method FROM episodes ORDER BY study, method"

EVIDENCE_SQL = """
SELECT task, method, budget, family,
       count(*) AS episodes,
       count(stable_success) AS stable_rows,
       count(*) FILTER (WHERE stable_success) AS stable,
       count(visual_cost) AS visual
FROM episodes
WHERE ($study IS NULL OR study = $study) AND list_contains($methods, method)
GROUP BY task, method, budget, family
"""

# Mean over seeds of each strict family's rate (Tables III and IX), per task, method and budget.
STRICT_SQL = """
SELECT task, method, budget, family, 100 * avg(rate)
FROM (SELECT task, method, budget, family, seed, study, avg({rate}) AS rate FROM variant_success
      WHERE ($study IS NULL OR study = $study) AND list_contains($methods, method)
        AND list_contains($families, family)
      GROUP BY task, method, budget, family, seed, study)
GROUP BY task, method, budget, family
"""


def judge(con: duckdb.DuckDBPyConnection, method: str, baselines: list[str] | None = None, *,
          study: str | None = None, budget: int | None = None, seed: int = 0, n_resamples: int = 10_000,
          confidence: float = 0.95, metric: str = DEFAULT_METRIC) -> Verdict:
    """Judge `method` on every task the store has it on (at `budget`, or each task's largest budget with
    action_shift evidence), on `metric` (METRICS). `baselines` None means DEFAULT_BASELINES minus the method; named
    baselines must exist in the store (a typo is an error, not missing evidence)."""
    if metric not in METRICS:
        raise VerdictError(f"--metric {metric!r}: expected {' or '.join(METRICS)}")
    inventory = con.execute(INVENTORY_SQL).fetchall()
    studies = sorted({row[0] for row in inventory})
    if study is not None and study not in studies:
        raise VerdictError(f"no study {study!r} in the store; it has: {', '.join(studies) or 'no episodes at all'}")
    known = sorted({name for study_name, name in inventory if study is None or study_name == study})
    where = f" in study {study!r}" if study else ""
    if method not in known:
        raise VerdictError(f"the store has no episodes of method {method!r}{where}; it has: "
                           f"{', '.join(known) or 'no episodes at all'} (pass one of them to --method)")
    if baselines is None:
        requested = [name for name in DEFAULT_BASELINES if name != method]
    else:
        requested = list(dict.fromkeys(name.strip() for name in baselines if name.strip()))
        if not requested:
            raise VerdictError("--baselines names no method; give a comma-separated list such as vanilla,energy")
        if method in requested:
            raise VerdictError(f"--baselines names the judged method {method!r} itself; leave it out")
        unknown = [name for name in requested if name not in known]
        if unknown:
            raise VerdictError(f"baseline(s) {', '.join(unknown)} unknown to the store{where}; it has: "
                               f"{', '.join(known)}")
    names = [method, *requested]
    evidence: dict[tuple, dict] = {}
    for task, name, run_budget, family, episodes, stable_rows, stable, visual in con.execute(
            EVIDENCE_SQL, {"study": study, "methods": names}).fetchall():
        evidence.setdefault((task, name, run_budget), {})[family] = (episodes, stable_rows, stable, visual)
    metrics = seed_metrics(con, names, study=study, success=metric)
    per_seed, seed_studies = metrics.values, metrics.studies
    for task, name, run_budget, seed_number in metrics.ambiguous()[:1]:
        # Two train cells for one seed: pairing on seed would be ambiguous.
        cell_studies = seed_studies[(task, name, run_budget, seed_number)]
        raise VerdictError(f"{name} seed {seed_number} on {task} at budget {run_budget} comes from several train "
                           f"cells (studies {', '.join(cell_studies)}); pass --study to judge one")

    tasks, not_at_budget = [], {}
    method_tasks = sorted({task for task, name, _ in evidence if name == method})
    for task in method_tasks:
        budgets = sorted(b for t, name, b in evidence if t == task and name == method)
        if budget is not None:
            if budget not in budgets:
                not_at_budget[task] = tuple(budgets)
                continue
            chosen = budget
        else:
            with_shift = [b for b in budgets if "action_shift" in evidence[(task, method, b)]]
            chosen = max(with_shift or budgets)
        tasks.append(_judge_task(task, chosen, method, requested, evidence, per_seed, seed_studies, seed,
                                 n_resamples, confidence, metric))
    tasks = [_with_audit_signal(con, study, task) for task in tasks]
    strict: dict[tuple, dict[str, float]] = {}
    for task, name, run_budget, family, rate in con.execute(
            STRICT_SQL.format(rate=METRICS[metric][0]),
            {"study": study, "methods": names, "families": list(STRICT_FAMILIES)}).fetchall():
        strict.setdefault((task, name, run_budget), {})[family] = rate
    tasks = [dataclasses.replace(task, strict_wins=_strict_wins(task, method, strict)) for task in tasks]
    if not tasks:
        all_budgets = sorted({b for _, name, b in evidence if name == method})
        raise VerdictError(f"method {method!r} has no episodes at budget {budget}{where}; its budgets: "
                           f"{', '.join(map(str, all_budgets))}")
    return Verdict(method, tuple(requested), study, seed, n_resamples, confidence, tuple(tasks), not_at_budget,
                   metric)


AUDIT_ROW = "audit signals (visual_cost)"


def _with_audit_signal(con: duckdb.DuckDBPyConnection, study: str | None, task: TaskVerdict) -> TaskVerdict:
    """The checklist's audit row with what the visual audit says of the task at its budget: the encoder, the
    combined selector against source-only (Table XVIII), the exploit AUC (Table XX)."""
    signal = audit_signal(con, task.studies[0] if len(task.studies) == 1 else study, task.budget, task.task)
    if signal is None:
        return task
    rows = tuple(dataclasses.replace(row, detail=f"{row.detail}; {signal}") if row.item == AUDIT_ROW else row
                 for row in task.checklist)
    return dataclasses.replace(task, checklist=rows)


def _strict_wins(task: TaskVerdict, method: str, strict: dict[tuple, dict[str, float]]) -> tuple[StrictWins, ...]:
    mine = strict.get((task.task, method, task.budget), {})
    out = []
    for comparison in task.comparisons:
        theirs = strict.get((task.task, comparison.baseline, task.budget), {})
        families = tuple(f for f in STRICT_FAMILIES if f in mine and f in theirs)
        won = tuple(f for f in families if mine[f] > theirs[f] + TIE_TOLERANCE)
        lost = tuple(f for f in families if theirs[f] > mine[f] + TIE_TOLERANCE)
        tied = tuple(f for f in families if f not in won and f not in lost)
        out.append(StrictWins(comparison.baseline, families, won, tied, lost))
    return tuple(out)


def _values(seeds: dict[int, SeedValues], field: str) -> dict[int, float]:
    return {s: getattr(v, field) for s, v in seeds.items() if getattr(v, field) is not None}


def _stats(values: dict[int, float]) -> tuple[float, float] | None:
    return mean_and_sd(list(values.values())) if values else None


def _compare(baseline: str, mine: dict[int, SeedValues], theirs: dict[int, SeedValues], seed: int,
             n_resamples: int, confidence: float) -> Comparison:
    # The worst shift is the minimum over the same action_shift variants as the shift average, so its seeds are
    # the same ones.
    shift, worst = (paired_delta(_values(mine, field), _values(theirs, field), seed=seed, n_resamples=n_resamples,
                                 confidence=confidence) for field in ("shift", "worst"))
    shared = shift.seeds
    if not shared:
        return Comparison(baseline, (), None, None, None, False, "no shared seed with action_shift evidence")
    if not shift.decidable:
        return Comparison(baseline, shared, shift.b_mean, shift.delta, worst.delta, False, shift.note())
    # decidable: shift has >= 2 shared seeds, and worst pairs on the same seeds (the comment above)
    assert shift.delta is not None and worst.delta is not None
    bootstraps = (shift.delta, worst.delta)
    beaten = [result.low > 0 for result in bootstraps]
    note = "; ".join(f"{metric} {'CI includes 0' if result.high >= 0 else 'baseline better'}"
                     for metric, result, ok in zip(("shift", "worst"), bootstraps, beaten) if not ok)
    return Comparison(baseline, shared, shift.b_mean, *bootstraps, all(beaten), note)


def _judge_task(task, budget, method, requested, evidence, per_seed, seed_studies, seed, n_resamples,
                confidence, metric) -> TaskVerdict:
    mine = per_seed.get((task, method, budget), {})
    families = evidence[(task, method, budget)]
    comparisons, missing, paired = [], {}, []
    for baseline in requested:
        theirs = per_seed.get((task, baseline, budget), {})
        if (task, baseline, budget) not in evidence:
            elsewhere = sorted(b for t, name, b in evidence if t == task and name == baseline)
            missing[baseline] = (f"only at budget {', '.join(map(str, elsewhere))}" if elsewhere
                                 else "not in the store for this task")
        elif not _values(theirs, "shift"):
            missing[baseline] = "no action_shift episodes"
        else:
            comparisons.append(_compare(baseline, mine, theirs, seed, n_resamples, confidence))
            paired.append(_paired_series(baseline, mine, theirs))
    # The strongest baseline relative to M first; baselines without a shared seed last.
    explaining = sorted((c for c in comparisons if not c.ruled_out),
                        key=lambda c: (c.shift is None, c.shift.mean_delta if c.shift else 0.0, c.baseline))
    shift, worst, source = (_stats(_values(mine, f)) for f in ("shift", "worst", "source"))
    if shift is None:
        reason = f"no action_shift evidence for {method} at budget {budget}"
    elif not comparisons:
        reason = (f"no cheap-control baseline on this task to rule out (missing: {', '.join(requested)}); a method "
                  "cannot be credited against nothing")
    else:
        reason = "explained by " + ", ".join(c.explanation() for c in explaining)
    credited = shift is not None and bool(comparisons) and not explaining

    # The flag's "source success overstates" compares with event success: under the stable metric source is not it.
    flags = _flags(method, source if metric == DEFAULT_METRIC else None, shift, comparisons, families)
    checklist = _checklist(task, method, mine, source, shift, worst, comparisons, missing, requested, families,
                           n_resamples, confidence, METRICS[metric][1])
    studies = sorted({s for key, names in seed_studies.items() if key[:3] == (task, method, budget) for s in names})
    stability = assess(sorted(_values(mine, "shift")), paired, credited, seed=seed, confidence=confidence,
                       decided_by_seeds=shift is not None and bool(comparisons))
    return TaskVerdict(task, budget, tuple(studies), tuple(sorted(mine)), source, shift, worst, tuple(comparisons),
                       missing, credited, tuple(c.baseline for c in explaining), reason, checklist, flags, stability,
                       metric)


def _paired_series(baseline: str, mine: dict[int, SeedValues], theirs: dict[int, SeedValues]) -> PairedSeries:
    """Per shared seed, M minus the baseline on shifted and on worst-shift success: the stability's input."""
    pairs = {field: pair_seeds(_values(mine, field), _values(theirs, field)) for field in ("shift", "worst")}
    deltas = {field: {s: a - b for s, a, b in zip(p.seeds, p.a, p.b)} for field, p in pairs.items()}
    shared = sorted(set(deltas["shift"]) & set(deltas["worst"]))
    return PairedSeries(baseline, {s: deltas["shift"][s] for s in shared}, {s: deltas["worst"][s] for s in shared})


def _flags(method, source, shift, comparisons, families) -> tuple[str, ...]:
    """The negative diagnostics the paper keeps visible: an all-zero stable evaluator, high seed variance."""
    stable_rows = sum(f[1] for f in families.values())
    stable = sum(f[2] for f in families.values())
    flags = []
    if stable_rows and not stable:
        overstates = (f" while its source success is {source[0]:.1f}% — source success overstates what the "
                      "checkpoints achieve" if source and source[0] > 0 else "")
        flags.append(f"stable-final-state evaluator is all-zero: none of {stable_rows} episodes of {method} hold the "
                     f"goal over the final {STABLE_WINDOW} steps{overstates}")
    widths = [(r.high - r.low, c.baseline) for c in comparisons for r in (c.shift, c.worst) if r is not None]
    widest = max(widths, default=None)
    if (shift and shift[1] > SEED_SD_THRESHOLD_PP) or (widest and widest[0] > CI_WIDTH_THRESHOLD_PP):
        parts = [f"sd of {method}'s shifted success across seeds {shift[1]:.1f} pp "
                 f"(threshold {SEED_SD_THRESHOLD_PP:.0f} pp)" if shift and not math.isnan(shift[1]) else None,
                 f"widest paired CI {widest[0]:.1f} pp, vs {widest[1]} (threshold {CI_WIDTH_THRESHOLD_PP:.0f} pp)"
                 if widest else None]
        flags.append("high seed variance: " + "; ".join(p for p in parts if p) + " — read central estimates as "
                     "directional")
    return tuple(flags)


def _checklist(task, method, mine, source, shift, worst, comparisons, missing, requested, families, n_resamples,
               confidence, metric_words) -> tuple[ChecklistRow, ...]:
    """Table IV's evidence rows for one task, each present or missing, with what was found."""
    episodes = sum(f[0] for f in families.values())
    stable_rows = sum(f[1] for f in families.values())
    stable = sum(f[2] for f in families.values())
    visual = sum(f[3] for f in families.values())
    shift_seeds = _values(mine, "shift")
    variants = min((v.shift_variants for v in mine.values() if v.shift is not None), default=0)
    few = [f"{c.baseline} ({len(c.seeds)})" for c in comparisons if len(c.seeds) < 2]
    strict_missing = [f for f in STRICT_SHIFT_FAMILIES if f not in families]
    info = task_info(task)
    runnable = set(STRICT_SHIFT_FAMILIES if info is None else info.families)
    cannot = [f for f in strict_missing if f not in runnable]
    judged_on = [c.baseline for c in comparisons]
    return (
        ChecklistRow("source success (nominal)", source is not None,
                     f"{pm_text(source)} % {metric_words} over {len(_values(mine, 'source'))} seeds" if source
                     else f"no nominal-family episodes of {method}"),
        ChecklistRow("held-out shifts (action_shift)", shift is not None,
                     f"{pm_text(shift)} % {metric_words} over {len(shift_seeds)} seeds, {variants} variants" if shift
                     else f"no action_shift episodes of {method}"),
        ChecklistRow("worst shift", shift is not None and variants >= 2,
                     f"{pm_text(worst)} % (worst of {variants} variants)" if shift and variants >= 2
                     else "needs >= 2 action_shift variants"),
        ChecklistRow("paired-seed uncertainty", bool(comparisons) and not few,
                     (f">= 2 shared seeds with every baseline present; {n_resamples:,} resamples, "
                      f"{confidence:.0%} CI" if not few else "fewer than 2 shared seeds with " + ", ".join(few))
                     if comparisons else "no baseline to pair with"),
        ChecklistRow("cost baselines", not missing,
                     ("lacks " + ", ".join(f"{b} ({why})" for b, why in missing.items()) + "; judged on "
                      + (", ".join(judged_on) or "none")) if missing else f"all present: {', '.join(requested)}"),
        ChecklistRow("strict replay families", not strict_missing,
                     ("lacks " + ", ".join(strict_missing)
                      + (f" ({task} cannot run {', '.join(cannot)})" if cannot else ""))
                     if strict_missing else f"all present: {', '.join(STRICT_SHIFT_FAMILIES)}"),
        ChecklistRow("failure cases (stable evaluator)", stable_rows > 0,
                     f"{pct(stable / stable_rows)}% of {stable_rows} episodes hold the goal over the final "
                     f"{STABLE_WINDOW} steps" if stable_rows else "no stable_success recorded"),
        ChecklistRow(AUDIT_ROW, visual > 0,
                     f"visual_cost on {visual} of {episodes} episodes" if visual
                     else "no visual_cost recorded (no audit: section has scored these checkpoints)"),
    )
