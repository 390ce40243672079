"""`pgsim claims`: a claims file (schema/claims.py) checked against a store, per study.

Each claim answers holds, fails, undecided or missing:

* a comparison (greater, at_least, not_greater) is decided by the paired-seed bootstrap CI of a - b (or a - value)
  over the seeds both have (`pgsim.analysis.paired`, as the verdict's): undecided when the CI straddles the
  boundary or fewer than 2 seeds are shared; `evidence: central` decides on the mean delta instead (the paper's
  own claims about central estimates) and still shows the CI;
* best, wins and same_top are decided by central values, as the paper's tables count them (the CI of a against
  the runner-up is shown beside `best`);
* all_zero counts the stable-final-state successes; audit_auc compares the scorer's AUC over the audited clips;
* missing: the store has no evidence for part of the claim in that study; the reason names what, and the claim's
  `needs` names the study that supplies it.

A claim over several tasks (or methods) holds only if every check holds: any failure fails it, then any undecided
check makes it undecided, then any missing one makes it missing.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import duckdb
import numpy as np

from pgsim.analysis.aggregates import TIE_TOLERANCE, query_rows
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.paired import SeedMetrics, interval_text, paired_delta, seed_metrics
from pgsim.analysis.render import TableResult
from pgsim.analysis.stats import spearman, win_counts
from pgsim.analysis.vocabulary import STRICT_FAMILIES, method_order, task_rank
from pgsim.errors import AnalysisError
from pgsim.schema.claims import Claim, ClaimsFile

ANSWERS = ("holds", "fails", "undecided", "missing")
SERIES = {"source": "source", "shift_avg": "shift", "worst_shift": "worst"}
TARGETS_EXCLUDED = ("stable",)  # Table XVIII's count is over the non-stable strict targets


@dataclass(frozen=True)
class Check:
    """One part of a claim: one task (and one pair of methods where the claim names several)."""
    task: str
    subject: str
    answer: str
    figure: str
    reason: str = ""
    lacks: tuple[str, ...] = ()
    """missing: the methods without the evidence (grouped per task in the claim's reason)"""


@dataclass(frozen=True)
class ClaimResult:
    claim: Claim
    study: str | None
    answer: str
    checks: tuple[Check, ...]

    @property
    def figure(self) -> str:
        """pgsim's number for the claim: each check's, or for a claim of many checks the count that holds and the
        first few that do not (the JSON has every check)."""
        parts = [check for check in self.checks if check.figure]
        if len(parts) == 1 and len(self.claim.tasks) == 1:
            return parts[0].figure
        if len(parts) <= SHOWN_CHECKS:
            return "; ".join(f"{_place(c)}: {c.figure}" for c in parts)
        others = [c for c in parts if c.answer != "holds"]
        shown = "; ".join(f"{_place(c)} {c.answer}: {c.figure}" for c in others[:SHOWN_CHECKS])
        more = f"; {len(others) - SHOWN_CHECKS} more" if len(others) > SHOWN_CHECKS else ""
        return f"{len(parts) - len(others)} of {len(parts)} checks hold" + (f"; {shown}{more}" if others else "")

    @property
    def reason(self) -> str:
        by_reason: dict[str, list[str]] = {}  # one reason, every task (and pair) it applies to
        for c in self.checks:
            if c.answer != "holds" and c.reason and not c.lacks:
                by_reason.setdefault(c.reason, []).append(f"{_short(c.task)}{' ' + c.subject if c.subject else ''}")
        notes = [f"{', '.join(where)}: {reason}" for reason, where in by_reason.items()]
        lacking: dict[str, set[str]] = {}
        for check in self.checks:
            lacking.setdefault(check.task, set()).update(check.lacks)
        if any(lacking.values()):
            what = self.claim.metric if self.claim.metric in SERIES else "the metric's"
            notes.append(f"no {what} evidence of " + "; ".join(
                f"{_short(task)}: {', '.join(method_order(names))}" for task, names in lacking.items() if names))
        if self.answer == "missing" and self.claim.needs:
            notes.append(f"run {self.claim.needs}")
        return "; ".join(dict.fromkeys(notes))

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.claim.id, "study": self.study, "answer": self.answer, "figure": self.figure,
                "paper": self.claim.paper, "reason": self.reason,
                "checks": [{"task": c.task, "subject": c.subject, "answer": c.answer, "figure": c.figure,
                            "reason": c.reason} for c in self.checks]}


@dataclass(frozen=True)
class ClaimsReport:
    source: str
    studies: tuple[str | None, ...]
    claims: tuple[Claim, ...]
    results: tuple[tuple[ClaimResult, ...], ...]
    """results[i][j]: claim i in study j"""
    settings: dict[str, Any] = field(default_factory=dict)

    def flips(self, index: int) -> bool:
        """The answer changes between studies (studies without the evidence left out)."""
        answers = {result.answer for result in self.results[index] if result.answer != "missing"}
        return len(answers) > 1

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(ANSWERS, 0)
        for row in self.results:
            for result in row:
                out[result.answer] += 1
        return out

    @property
    def exit_code(self) -> int:
        """0 if every claim holds in every study; 1 otherwise (a claim that fails, is undecided or lacks
        evidence), as `pgsim verdict` exits 1 when it does not credit."""
        return 0 if all(result.answer == "holds" for row in self.results for result in row) else 1

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "studies": list(self.studies), "settings": self.settings,
                "counts": self.counts(), "exit_code": self.exit_code,
                "claims": [{**claim.to_dict(), "flips": self.flips(i),
                            "results": [result.to_dict() for result in self.results[i]]}
                           for i, claim in enumerate(self.claims)]}


SHOWN_CHECKS = 3  # a claim of more checks shows its count and its first three that do not hold


def _place(check: Check) -> str:
    return f"{_short(check.task)}{' ' + check.subject if check.subject else ''}"


def _k(budget: int) -> str:
    """A budget as the paper writes it: 65536 -> 65k, 131072 -> 131k."""
    return f"{budget // 1000}k"


def _short(task: str) -> str:
    return task.removesuffix("-v1")


def combine(checks: list[Check]) -> str:
    answers = {check.answer for check in checks}
    for answer in ("fails", "undecided", "missing"):
        if answer in answers:
            return answer
    return "holds" if checks else "missing"


class _Context:
    """What the checks of one study read, each query once."""

    def __init__(self, con: duckdb.DuckDBPyConnection, study: str | None, seed: int, n_resamples: int,
                 confidence: float, methods: list[str]):
        self.con, self.study, self.methods = con, study, methods
        self.seed, self.n_resamples, self.confidence = seed, n_resamples, confidence
        self._metrics: dict[str, SeedMetrics] = {}

    def metrics(self, success: str) -> SeedMetrics:
        if success not in self._metrics:
            metrics = seed_metrics(self.con, self.methods, study=self.study, success=success, families=True)
            ambiguous = metrics.ambiguous()
            if ambiguous:
                task, method, budget, seed_number = ambiguous[0]
                raise AnalysisError(f"{method} seed {seed_number} on {task} at budget {budget} comes from several "
                                    f"train cells (studies {', '.join(sorted(metrics.studies[ambiguous[0]]))}); "
                                    "pass --study to check one")
            self._metrics[success] = metrics
        return self._metrics[success]

    def paired(self, a: dict[int, float], b: dict[int, float]):
        return paired_delta(a, b, seed=self.seed, n_resamples=self.n_resamples, confidence=self.confidence)


def _series_name(claim: Claim) -> str:
    return f"family:{claim.family}" if claim.family else SERIES[claim.metric]


def _budget(claim: Claim, metrics: SeedMetrics, task: str, methods: tuple[str, ...], series: str
            ) -> tuple[int | None, str, tuple[str, ...]]:
    """The budget the claim reads on `task`: its own, or the largest at which every method has the metric; else
    (None, what is missing, the methods lacking it)."""
    have = {m: {b for (t, name, b) in metrics.values if t == task and name == m and metrics.series((t, name, b),
                                                                                                 series)}
            for m in methods}
    absent = [m for m in methods if not have[m]]
    if absent:
        return None, "", tuple(absent)
    if claim.budget is not None:
        lacking = [m for m in methods if claim.budget not in have[m]]
        if lacking:
            return None, f"{', '.join(lacking)} not at budget {claim.budget}", ()
        return claim.budget, "", ()
    common = set.intersection(*have.values())
    if not common:
        return None, f"no budget that {', '.join(methods)} all have", ()
    return max(common), "", ()


def _decide(claim: Claim, delta) -> tuple[str, str]:
    """holds / fails / undecided of a comparison's PairedDelta against the claim's relation."""
    if not delta.decidable:
        return "undecided", delta.note()
    result = delta.delta
    if claim.evidence == "central":
        positive = result.mean_delta >= 0 if claim.relation == "at_least" else result.mean_delta > 0
        answer = ("fails" if positive else "holds") if claim.relation == "not_greater" else \
            ("holds" if positive else "fails")
        straddles = result.low <= 0 <= result.high
        return answer, "central estimate; its CI straddles 0" if straddles and answer == "holds" else ""
    if claim.relation == "not_greater":
        return ("fails", "CI above 0") if result.low > 0 else ("holds", "")
    if claim.relation == "at_least":
        if result.low >= 0:
            return "holds", ""
        return ("fails", "CI below the boundary") if result.high < 0 else ("undecided", "CI straddles the boundary")
    if result.low > 0:
        return "holds", ""
    return ("fails", "CI below 0") if result.high < 0 else ("undecided", "CI straddles 0")


def _comparison(ctx: _Context, claim: Claim) -> list[Check]:
    metrics, series, checks = ctx.metrics(claim.success), _series_name(claim), []
    for task in claim.tasks:
        for a in claim.a:
            for b in claim.b or (None,):
                subject = f"{a} vs {b}" if b else a
                if len(claim.a) == 1 and len(claim.b) <= 1:
                    subject = ""
                budget, missing, lacks = _budget(claim, metrics, task, (a,) if b is None else (a, b), series)
                if budget is None:
                    checks.append(Check(task, subject, "missing", "", missing, lacks))
                    continue
                mine = metrics.series((task, a, budget), series)
                if b is None:
                    theirs = dict.fromkeys(mine, float(claim.value or 0.0))  # validated: b or value
                else:
                    theirs = metrics.series((task, b, budget), series)
                delta = ctx.paired(mine, theirs)
                answer, reason = _decide(claim, delta)
                figure = interval_text(delta.delta) if delta.delta else "n/a"
                if b is None:
                    figure = f"{delta.a_mean:.1f} vs {claim.value:g}: {figure}"
                checks.append(Check(task, subject, answer, figure + f" @{_k(budget)}", reason))
    return checks


def _best(ctx: _Context, claim: Claim) -> list[Check]:
    metrics, series, checks = ctx.metrics(claim.success), _series_name(claim), []
    methods = (*claim.a, *claim.b)
    for task in claim.tasks:
        budget, missing, lacks = _budget(claim, metrics, task, methods, series)
        if budget is None:
            checks.append(Check(task, "", "missing", "", missing, lacks))
            continue
        values = {m: metrics.series((task, m, budget), series) for m in methods}
        means = {m: float(np.mean(list(v.values()))) for m, v in values.items()}
        mine = means[claim.a[0]]
        runner = max((m for m in claim.b), key=lambda m: (means[m], -method_order(methods).index(m)))
        delta = ctx.paired(values[claim.a[0]], values[runner])
        ci = f", Δ {interval_text(delta.delta)}" if delta.decidable else ""
        figure = f"{claim.a[0]} {mine:.1f}, next {runner} {means[runner]:.1f}{ci} @{_k(budget)}"
        if mine > means[runner] + TIE_TOLERANCE:
            checks.append(Check(task, "", "holds", figure))
        else:
            best = max(means.values())
            tops = [m for m in methods if means[m] >= best - TIE_TOLERANCE]
            why = (f"ties with {', '.join(m for m in tops if m != claim.a[0])} at {best:.1f}" if claim.a[0] in tops
                   else f"best is {tops[0]} ({best:.1f})")
            checks.append(Check(task, "", "fails", figure, why))
    return checks


def _wins(ctx: _Context, claim: Claim) -> list[Check]:
    metrics, checks = ctx.metrics(claim.success), []
    families = claim.families or STRICT_FAMILIES
    methods = (*claim.a, *claim.b)
    for task in claim.tasks:
        budgets = [b for (t, m, b) in metrics.values if t == task and m == claim.a[0]]
        budget = claim.budget if claim.budget is not None else (max(budgets) if budgets else None)
        if budget is None or budget not in budgets:
            checks.append(Check(task, "", "missing", "", f"no {claim.a[0]} runs"
                                + (f" at budget {claim.budget}" if claim.budget else "")))
            continue
        present, columns, seeds = [], [], []
        for family in families:
            values = {m: metrics.series((task, m, budget), f"family:{family}") for m in methods}
            if not all(values.values()):
                continue
            present.append(family)
            seeds.append(min(len(v) for v in values.values()))
            columns.append([float(np.mean(list(values[m].values()))) for m in methods])
        # Table III's count: a family is a's when a alone has the top mean (row 0), within the tie tolerance.
        winners = win_counts(np.array(columns).T, TIE_TOLERANCE).winners if present else []
        won = [family for family, winner in zip(present, winners) if winner == 0]
        absent = [f for f in families if f not in present]
        figure = f"{len(won)}/{len(present)}" + (f" ({', '.join(won)})" if won else "") + f" @{_k(budget)}"
        if not present:
            checks.append(Check(task, "", "missing", "", f"no family that {', '.join(methods)} all have"))
        elif min(seeds) < 2:
            checks.append(Check(task, "", "undecided", figure, "fewer than 2 seeds in a family"))
        elif len(won) >= (claim.k or 0):
            checks.append(Check(task, "", "holds", figure))
        elif len(won) + len(absent) >= (claim.k or 0):
            checks.append(Check(task, "", "missing", figure, f"families not in the store: {', '.join(absent)}"))
        else:
            checks.append(Check(task, "", "fails", figure, f"won {len(won)}, needs {claim.k}"))
    return checks


def _selector_wins(ctx: _Context, claim: Claim) -> list[Check]:
    from pgsim.analysis.selection import select
    from pgsim.analysis.tables.audit import selection_cells

    try:
        _, cells = selection_cells(ctx.con, "XVIII", ctx.study, claim.budget)
    except MissingEvidence as error:
        return [Check(task, "", "missing", "", str(error).split(";")[0]) for task in claim.tasks]
    improved, lost, total, seen = [], 0, 0, set()
    a, b = claim.a[0], claim.b[0]
    for cell in cells:
        if cell.slot.task not in claim.tasks:
            continue
        seen.add(cell.slot.task)
        source, costs = cell.means(cell.source), cell.means(cell.costs)
        for target, values in cell.targets.items():
            if target in TARGETS_EXCLUDED or (claim.families and target not in claim.families):
                continue
            total += 1
            chosen = select(source, costs, cell.means(values), cell.settings.alpha)
            if chosen.regrets[a] < chosen.regrets[b] - TIE_TOLERANCE:
                improved.append(f"{_short(cell.slot.task)} {target}")
            elif chosen.regrets[a] > chosen.regrets[b] + TIE_TOLERANCE:
                lost += 1
    checks = [Check(task, "", "missing", "", "no audited selection candidates") for task in claim.tasks
              if task not in seen]
    if total:
        tied = total - len(improved) - lost
        figure = (f"{len(improved)}/{total} targets improved, {tied} tied, {lost} lost"
                  + (f" ({', '.join(improved)})" if improved else ""))
        answer = "holds" if len(improved) >= (claim.k or 0) else "fails"
        checks.insert(0, Check("all", "", answer, figure, "" if answer == "holds" else
                               f"{a} below {b} in {len(improved)}, needs {claim.k}"))
    return checks


def _auc(ctx: _Context, claim: Claim) -> list[Check]:
    from pgsim.analysis.selection import scorer_ablation
    from pgsim.analysis.tables.audit import CLIPS_SQL

    rows = query_rows(ctx.con, CLIPS_SQL, {"study": ctx.study, "budget": claim.budget})
    checks = []
    for task in claim.tasks:
        for encoder in claim.a:
            clips = [(r["visual_cost"], bool(r["exploit"])) for r in rows if r["encoder"] == encoder
                     and r["visual_cost"] is not None and task in ("pooled", r["task"])]
            exploit = [x for _, x in clips]
            subject = encoder if len(claim.a) > 1 else ""
            if not clips or all(exploit) or not any(exploit):
                checks.append(Check(task, subject, "missing", "",
                                    f"no audited clips of encoder {encoder}, exploit and not"))
                continue
            result = scorer_ablation(np.array([c for c, _ in clips]), np.array(exploit, dtype=bool))
            value = claim.value or 0.0  # validated: audit_auc compares with a value
            passed = result.auc >= value if claim.relation == "at_least" else result.auc > value
            checks.append(Check(task, subject, "holds" if passed else "fails",
                                f"AUC {result.auc:.3f} over {result.clips} clips",
                                "" if passed else f"AUC not {'at least' if claim.relation == 'at_least' else 'above'} "
                                                  f"{claim.value:g}"))
    return checks


STABLE_SQL = """
SELECT task, method, budget, count(stable_success) AS rows, count(*) FILTER (WHERE stable_success) AS stable
FROM episodes
WHERE ($study IS NULL OR study = $study) AND list_contains($tasks, task)
GROUP BY task, method, budget
"""


def _all_zero(ctx: _Context, claim: Claim) -> list[Check]:
    rows = query_rows(ctx.con, STABLE_SQL, {"study": ctx.study, "tasks": list(claim.tasks)})
    checks = []
    for task in claim.tasks:
        here = [r for r in rows if r["task"] == task and r["rows"] and (not claim.a or r["method"] in claim.a)]
        budgets = sorted({r["budget"] for r in here})
        budget = claim.budget if claim.budget is not None else (budgets[-1] if budgets else None)
        here = [r for r in here if r["budget"] == budget]
        if not here or budget is None:
            checks.append(Check(task, "", "missing", "", "no episodes with stable_success"))
            continue
        lacking = [m for m in claim.a if m not in {r["method"] for r in here}]
        episodes, stable = sum(r["rows"] for r in here), sum(r["stable"] for r in here)
        figure = f"{stable} of {episodes} episodes ({', '.join(method_order(r['method'] for r in here))}) @{_k(budget)}"
        top = max(here, key=lambda r: r["stable"])
        checks.append(_judged(task, figure, f"{top['method']} holds the goal in {top['stable']}" if stable else "",
                              f"no {', '.join(lacking)} episodes" if lacking else ""))
    return checks


def _judged(task: str, figure: str, failure: str, missing: str) -> Check:
    """A central check: fails with `failure` if there is one, else missing with `missing`, else holds."""
    if failure:
        return Check(task, "", "fails", figure, failure)
    return Check(task, "", "missing", figure, missing) if missing else Check(task, "", "holds", figure)


def _same_top(ctx: _Context, claim: Claim) -> list[Check]:
    metrics, series, checks = ctx.metrics(claim.success), _series_name(claim), []
    first, second = claim.budgets
    for task in claim.tasks:
        means = {}
        for budget in (first, second):
            for m in claim.a:
                values = metrics.series((task, m, budget), series)
                if values:
                    means[(m, budget)] = float(np.mean(list(values.values())))
        both = [m for m in claim.a if (m, first) in means and (m, second) in means]
        if len(both) < 2:
            checks.append(Check(task, "", "missing", "", f"fewer than 2 methods at both {first} and {second}"))
            continue
        tops = [max(both, key=lambda m: means[(m, budget)]) for budget in (first, second)]
        rho = spearman(np.array([means[(m, first)] for m in both]), np.array([means[(m, second)] for m in both]))
        figure = f"{tops[0]} @{_k(first)}, {tops[1]} @{_k(second)} (ρ {rho:.2f} over {len(both)})"
        missing = [m for m in claim.a if m not in both]
        checks.append(_judged(task, figure, "the top method changes" if tops[0] != tops[1] else "",
                              f"{', '.join(missing)} not at both budgets" if missing else ""))
    return checks


BY_METRIC = {"audit_auc": _auc, "selector_regret": _selector_wins}
BY_RELATION = {"all_zero": _all_zero, "wins": _wins, "best": _best, "same_top": _same_top}
"""how each claim is checked: by its metric where that decides, else by its relation (comparisons otherwise)"""


def _check(ctx: _Context, claim: Claim) -> list[Check]:
    check = BY_METRIC.get(claim.metric) or BY_RELATION.get(claim.relation) or _comparison
    return check(ctx, claim)


def evaluate_claims(con: duckdb.DuckDBPyConnection | Callable[[str | None], duckdb.DuckDBPyConnection],
                    claims: ClaimsFile, studies: Sequence[str | None] | None = None, *, seed: int = 0,
                    n_resamples: int = 10_000, confidence: float = 0.95) -> ClaimsReport:
    """Every claim of `claims` in each of `studies` (None or empty: the whole store as one scope). `con` is a
    connection over the store's views, or a function giving the connection for one study (the CLI's, which
    scopes each study's views and audit settings)."""
    scopes: list[str | None] = list(dict.fromkeys(studies)) if studies else [None]
    methods = sorted({name for claim in claims.claims if claim.metric not in ("audit_auc", "selector_regret")
                      for name in (*claim.a, *claim.b)})
    results: list[list[ClaimResult]] = [[] for _ in claims.claims]
    for scope in scopes:
        scoped = con(scope) if callable(con) else con
        known = sorted(row[0] for row in scoped.execute("SELECT DISTINCT study FROM episodes").fetchall())
        if scope is not None and scope not in known:
            raise AnalysisError(f"no study {scope!r} in the store; it has: {', '.join(known) or 'no episodes'}")
        ctx = _Context(scoped, scope, seed, n_resamples, confidence, methods)
        for index, claim in enumerate(claims.claims):
            checks = sorted(_check(ctx, claim), key=lambda c: (task_rank(c.task), c.subject))
            results[index].append(ClaimResult(claim, scope, combine(checks), tuple(checks)))
    return ClaimsReport(claims.label, tuple(scopes), claims.claims, tuple(tuple(row) for row in results),
                        {"seed": seed, "n_resamples": n_resamples, "confidence": confidence})


# -- rendering -----------------------------------------------------------------------------------------------------
MARK = {"holds": "holds", "fails": "FAILS", "undecided": "undecided", "missing": "missing"}


def _study_heading(study: str | None) -> str:
    return study or "store"


def render_markdown(report: ClaimsReport) -> str:
    """One table: claim, where in the paper, the paper's figure, then per study the answer and pgsim's figure;
    a FLIPS column when several studies disagree; then the reasons of what does not hold."""
    several = len(report.studies) > 1
    heading = ["Claim", "Paper", "Paper's figure"]
    for study in report.studies:
        heading += [f"{_study_heading(study)}: answer", f"{_study_heading(study)}: pgsim"] if several else \
            ["Answer", "pgsim"]
    if several:
        heading.append("Flips")
    lines = ["| " + " | ".join(heading) + " |", "|" + "---|" * len(heading)]
    notes = []
    for index, claim in enumerate(report.claims):
        row = [f"{claim.id}: {claim.text}", claim.where, claim.paper or ""]
        for result in report.results[index]:
            row += [MARK[result.answer], result.figure.replace("|", "/")]
            if result.answer != "holds" and result.reason:
                where = f" ({_study_heading(result.study)})" if several else ""
                notes.append(f"- `{claim.id}`{where}: {result.answer}: {result.reason}")
        if several:
            row.append("FLIPS" if report.flips(index) else "")
        lines.append("| " + " | ".join(row) + " |")
    counts = report.counts()
    summary = ", ".join(f"{counts[a]} {a}" for a in ANSWERS if counts[a])
    settings = report.settings
    out = [f"**Claims of `{report.source}`**: {summary} (paired-seed bootstrap, {settings.get('n_resamples')} "
           f"resamples, {100 * settings.get('confidence', 0.95):.0f}% CI, seed {settings.get('seed')})", "",
           *lines]
    if notes:
        out += ["", *notes]
    return "\n".join(out)


def claims_table(report: ClaimsReport) -> TableResult:
    """The claims of one study as a table (the evidence bundle's claims section)."""
    rows = []
    for index, claim in enumerate(report.claims):
        result = report.results[index][0]
        rows.append([claim.id, claim.text, claim.where, claim.paper or "", MARK[result.answer], result.figure,
                     "" if result.answer == "holds" else result.reason])
    counts = report.counts()
    settings = report.settings
    return TableResult(
        f"Claims of {report.source}: " + ", ".join(f"{counts[a]} {a}" for a in ANSWERS if counts[a]),
        ["Claim", "Statement", "Paper", "Paper's figure", "Answer", "pgsim", "Why not"], rows,
        [f"paired-seed bootstrap, {settings.get('n_resamples')} resamples, "
         f"{100 * settings.get('confidence', 0.95):.0f}% CI, seed {settings.get('seed')}; undecided: the CI "
         "straddles the claim's boundary or fewer than 2 seeds are shared; missing: the study that supplies the "
         "evidence is not in the store (`pgsim claims --store S`)"])


def render_text(report: ClaimsReport) -> str:
    lines = []
    for index, claim in enumerate(report.claims):
        flips = "  FLIPS" if len(report.studies) > 1 and report.flips(index) else ""
        lines.append(f"{claim.id} ({claim.where}){flips}: {claim.text}")
        if claim.paper:
            lines.append(f"  paper: {claim.paper}")
        for result in report.results[index]:
            scope = f"[{_study_heading(result.study)}] " if len(report.studies) > 1 else ""
            lines.append(f"  {scope}{MARK[result.answer]}: {result.figure or '-'}")
            if result.answer != "holds" and result.reason:
                lines.append(f"    {result.reason}")
    counts = report.counts()
    lines.append(", ".join(f"{counts[a]} {a}" for a in ANSWERS if counts[a]))
    return "\n".join(lines)


