"""The evidence bundle's checklist verdict: which methods it judges, and the verdict and Table IV checklist of
each, as tables (`pgsim.analysis.report` places them in the bundle's first section)."""

from __future__ import annotations

import duckdb

from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.render import TableResult
from pgsim.analysis.verdict import DEFAULT_METRIC, VerdictError, judge
from pgsim.analysis.vocabulary import CHEAP_CONTROL_BASELINES, LEARNED_SAFETY_METHOD, ORIGINAL_NON_PG, method_order
from pgsim.errors import AnalysisError

VERDICT_METHOD = LEARNED_SAFETY_METHOD  # the method whose credit the checklist questions first
PLAIN_RL = ORIGINAL_NON_PG[0]  # vanilla: no safety claim of its own to judge


class UnknownMethod(AnalysisError):
    """--method names a method the study has no episodes of, or --metric is not one the verdict knows."""


METHODS_SQL = "SELECT DISTINCT method FROM episodes WHERE ($study IS NULL OR study = $study)"


def judged_methods(con: duckdb.DuckDBPyConnection, study: str | None = None,
                   requested: str | None = None) -> tuple[list[str], str]:
    """The methods the bundle's verdict judges, and a line saying why those: the one `requested` names; else pg
    and every method outside the cheap-control baselines (a user's own method, an energy@L variant, pg+dr); else,
    on a store of cheap controls only, each of them but vanilla (against the rest)."""
    have = method_order(name for (name,) in con.execute(METHODS_SQL, {"study": study}).fetchall())
    if requested is not None:
        if requested not in have:
            raise UnknownMethod(f"--method {requested!r}: the study has no episodes of it; it has: "
                                f"{', '.join(have) or 'no episodes at all'}")
        return [requested], "the method --method names"
    claims = [name for name in have if name == VERDICT_METHOD or name not in CHEAP_CONTROL_BASELINES]
    if claims:
        return claims, (f"{VERDICT_METHOD} and each method outside the cheap-control baselines "
                        f"({', '.join(CHEAP_CONTROL_BASELINES)}) that the store has")
    controls = [name for name in have if name != PLAIN_RL]
    return controls, (f"the store has no {VERDICT_METHOD} and no method outside the cheap-control baselines: each "
                      f"method but {PLAIN_RL}, against the others")


def _stability_cell(task) -> str:
    stability = task.stability
    if stability is None or stability.agreement is None:
        return "not assessed (the answer rests on missing evidence)"
    needed = f"~{stability.seeds_needed} seeds for a stable credit" if stability.seeds_needed else stability.note
    return f"{'stable' if stability.stable else 'UNSTABLE'}: {stability.agreement:.0%} of {stability.resamples} " \
           f"seed resamples repeat it; {needed} ({stability.seeds} observed)"


def verdict_tables(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None,
                   method: str = VERDICT_METHOD, metric: str = DEFAULT_METRIC) -> list[TableResult]:
    """`pgsim verdict` for `method` on `metric` against its default cheap-control baselines (at `budget`, else
    each task's largest): one row per task with the VERDICT line, its stability and flags, and the Table IV
    checklist each task was judged on."""

    try:
        verdict = judge(con, method, study=study, budget=budget, metric=metric)
    except VerdictError as exc:
        raise MissingEvidence(f"verdict for {method}: {exc}") from None
    lines = TableResult(f"Verdict: {method} against {', '.join(verdict.baselines)} on {metric} (paired-seed "
                        f"bootstrap, {verdict.n_resamples:,} resamples; credited only if every baseline is ruled out)",
                        ["Task", "Budget", "Seeds", "Verdict", "Stability", "Flags"],
                        [[task.task, task.budget, ",".join(map(str, task.seeds)), task.line, _stability_cell(task),
                          "; ".join(task.flags) or "none"] for task in verdict.tasks])
    checklist = TableResult(f"Checklist (Table IV) behind the verdict for {method} on {metric}",
                            ["Task", "Evidence", "Present", "Detail"],
                            [[task.task, row.item, "yes" if row.present else "MISSING", row.detail]
                             for task in verdict.tasks for row in task.checklist])
    strict = TableResult(f"Strict replay families behind the verdict for {method} on {metric} (Tables III / IX "
                         "counting: per family the higher mean over seeds wins, equal means tie; beside the gate, "
                         "not in it)",
                         ["Task", "Baseline", "Families", "Won", "Tied", "Lost"],
                         [[task.task, wins.baseline, len(wins.families), ", ".join(wins.won) or "-",
                           ", ".join(wins.tied) or "-", ", ".join(wins.lost) or "-"]
                          for task in verdict.tasks for wins in task.strict_wins])
    return [lines, checklist, strict]
