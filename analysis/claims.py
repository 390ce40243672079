"""`pgsim claims`: a claims file (schema/claims.py) checked against a store, under each setting its runs differ in.

A claim states the conditions of its evidence (tasks, methods, budget, metric, families, encoder), never a study:
it is answered on the cells of the store that meet them, whichever study ran them. Where the store's runs differ
in a setting the paper leaves open (the controller, a PPO preset: analysis/settings.py), the claim is answered
under each setting that holds evidence for its subject, and across them it is **robust** (one answer), **flips**
(naming the setting of each answer) or **single setting**. `--study` narrows the evidence to one study's cells.

Under one setting a claim answers holds, fails, undecided, untestable or missing:

* a comparison (greater, at_least, not_greater) is decided by the paired-seed bootstrap CI of a - b (or a - value)
  over the seeds both have (`pgsim.analysis.paired`, as the verdict's): undecided when the CI straddles the
  boundary or fewer than 2 seeds are shared; `evidence: central` decides on the mean delta instead (the paper's
  own claims about central estimates) and still shows the CI;
* best, wins, same_top, rank_agreement, oracle_pick and rank_changes are decided by central values, as the
  paper's tables count them (the CI of a against the runner-up is shown beside `best`);
* all_zero counts the stable-final-state successes (of `families`, Table XV's nominal replay); audit_auc compares
  the scorer's AUC over the audited clips;
* untestable: every method the check compares sits below the claim's `floor` (default 5%) on its metric: the task
  did not learn there, and a ranking of policies that did not learn says nothing about the claim;
* missing: the store has no evidence for part of the claim; the reason names what, and `needs` the study to run.

A claim about an encoder (`encoder: clip`) is answered with that encoder's evidence; where only another encoder
was audited, that answer is its own column, "with stand-in ENCODER", and never counted as the paper's.

A claim over several tasks (or methods) holds only if every check holds: any failure fails it, then any undecided
check makes it undecided, then any missing one makes it missing, then any untestable one makes it untestable.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import duckdb
import numpy as np

from pgsim.analysis.aggregates import TIE_TOLERANCE, query_rows
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.paired import SeedMetrics, interval_text, paired_delta, seed_metrics
from pgsim.analysis.render import TableResult
from pgsim.analysis.settings import DEFAULT, RunSettings, Setting
from pgsim.analysis.stats import spearman, win_counts
from pgsim.analysis.vocabulary import STRICT_FAMILIES, method_order, task_rank
from pgsim.errors import AnalysisError
from pgsim.schema.claims import Claim, ClaimsFile

ANSWERS = ("holds", "fails", "undecided", "untestable", "missing")
ACROSS = ("robust", "flips", "single setting", "missing")
"""a claim across the settings that meet it: one answer everywhere, different answers, one setting, or none"""
SERIES = {"source": "source", "shift_avg": "shift", "worst_shift": "worst"}
TARGETS_EXCLUDED = ("stable",)  # Table XVIII's count is over the non-stable strict targets
AUDIT_METRICS = ("audit_auc", "selector_regret")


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
    """One claim answered under one setting (in one study's cells, or the store's)."""
    claim: Claim
    study: str | None
    answer: str
    checks: tuple[Check, ...]
    setting: str = ""
    """the setting's label (`controller pd_ee_delta_pos`); '' where the store's runs differ in none"""
    stand_in: str | None = None
    """the encoder the evidence came from, where the claim names another (`encoder:`): not the paper's answer"""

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
    def column(self) -> str:
        """Where this answer comes from, as a heading: study, setting and stand-in encoder, each where there is one."""
        parts = [part for part in (self.study, self.setting) if part]
        if self.stand_in:
            parts.append(f"with stand-in {self.stand_in}")
        return ", ".join(parts) or "store"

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
        return {"id": self.claim.id, "study": self.study, "setting": self.setting, "stand_in": self.stand_in,
                "answer": self.answer, "figure": self.figure, "paper": self.claim.paper, "reason": self.reason,
                "checks": [{"task": c.task, "subject": c.subject, "answer": c.answer, "figure": c.figure,
                            "reason": c.reason} for c in self.checks]}


@dataclass(frozen=True)
class ClaimsReport:
    source: str
    studies: tuple[str | None, ...]
    claims: tuple[Claim, ...]
    results: tuple[tuple[ClaimResult, ...], ...]
    """results[i]: claim i under each (study, setting) that meets it, stand-in answers after the others"""
    settings: dict[str, Any] = field(default_factory=dict)
    """the bootstrap's settings (seed, resamples, confidence)"""

    def answered(self, index: int) -> tuple[ClaimResult, ...]:
        """Claim i's own answers: not the stand-in ones."""
        return tuple(r for r in self.results[index] if r.stand_in is None)

    def across(self, index: int) -> str:
        """robust, flips, single setting or missing (ACROSS): over claim i's own answers that are not missing."""
        found = [r for r in self.answered(index) if r.answer != "missing"]
        if not found:
            return "missing"
        if len(found) == 1:
            return "single setting"
        return "robust" if len({r.answer for r in found}) == 1 else "flips"

    def flips(self, index: int) -> bool:
        return self.across(index) == "flips"

    def across_text(self, index: int) -> str:
        """`flips: holds under controller pd_ee_delta_pos; fails under controller pd_joint_delta_pos`."""
        across = self.across(index)
        if across != "flips":
            return across
        by_answer: dict[str, list[str]] = {}
        for result in self.answered(index):
            if result.answer != "missing":
                by_answer.setdefault(result.answer, []).append(result.column)
        return "flips: " + "; ".join(f"{answer} under {', '.join(columns)}" for answer, columns in by_answer.items())

    def answer(self, index: int) -> str:
        """Claim i in one word: its answer where every setting agrees (or there is one), else `flips`."""
        across = self.across(index)
        if across == "flips":
            return "flips"
        found = [r.answer for r in self.answered(index) if r.answer != "missing"]
        return found[0] if found else "missing"

    def counts(self) -> dict[str, int]:
        """How many claims answer each way (ANSWERS, and `flips`), one per claim."""
        out = dict.fromkeys((*ANSWERS, "flips"), 0)
        for index in range(len(self.claims)):
            out[self.answer(index)] += 1
        return out

    @property
    def exit_code(self) -> int:
        """0: every claim holds wherever it is answered; 1: a claim fails, flips or is undecided somewhere; 3:
        none does, but the store cannot test some (untestable or missing)."""
        answers = {r.answer for row in self.results for r in row if r.stand_in is None}
        if answers <= {"holds"} and all(self.answer(i) == "holds" for i in range(len(self.claims))):
            return 0
        return 1 if answers & {"fails", "undecided"} else 3

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "studies": list(self.studies), "settings": self.settings,
                "counts": self.counts(), "exit_code": self.exit_code,
                "claims": [{**claim.to_dict(), "answer": self.answer(i), "across": self.across(i),
                            "flips": self.flips(i), "results": [result.to_dict() for result in self.results[i]]}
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
    for answer in ("fails", "undecided", "missing", "untestable"):
        if answer in answers:
            return answer
    return "holds" if checks else "missing"


def at_floor(claim: Claim, means: dict[str, float]) -> str:
    """The untestable reason when every compared method's central value is below the claim's floor, else ''."""
    if not means or any(value >= claim.floor for value in means.values()):
        return ""
    shown = ", ".join(f"{name} {value:.1f}" for name, value in means.items())
    return f"every compared method below the {claim.floor:g}% floor ({shown}): the task did not learn here"


class _Context:
    """What the checks of one scope (a study, or the store) read, each query once; `among` gives the same scope
    read from the replays of some studies only (one replay setting's), `under` restricted to the runs of one
    setting."""

    def __init__(self, con: duckdb.DuckDBPyConnection, study: str | None, seed: int, n_resamples: int,
                 confidence: float, methods: list[str]):
        self.con, self.study, self.methods = con, study, methods
        self.seed, self.n_resamples, self.confidence = seed, n_resamples, confidence
        self._all: dict[tuple[str, tuple[str, ...] | None], SeedMetrics] = {}
        self._metrics: dict[str, SeedMetrics] = {}
        self.keep: Callable[[str | None], bool] | None = None
        self.studies: list[str] | None = None
        """the studies whose replays are read (None: every study of the scope)"""

    def _copy(self) -> _Context:
        scoped = _Context(self.con, self.study, self.seed, self.n_resamples, self.confidence, self.methods)
        scoped._all, scoped.keep, scoped.studies = self._all, self.keep, self.studies
        return scoped

    def under(self, keep: Callable[[str | None], bool]) -> _Context:
        scoped = self._copy()
        scoped.keep = keep
        return scoped

    def among(self, studies: list[str] | None) -> _Context:
        scoped = self._copy()
        scoped.studies = studies
        return scoped

    def all_metrics(self, success: str) -> SeedMetrics:
        key = (success, None if self.studies is None else tuple(self.studies))
        if key not in self._all:
            self._all[key] = seed_metrics(self.con, self.methods, study=self.study, success=success, families=True,
                                          studies=self.studies)
        return self._all[key]

    def metrics(self, success: str) -> SeedMetrics:
        if success not in self._metrics:
            metrics = self.all_metrics(success)
            metrics = metrics if self.keep is None else metrics.restricted(self.keep)
            ambiguous = metrics.ambiguous()
            if ambiguous:
                task, method, budget, seed_number = ambiguous[0]
                raise AnalysisError(f"{method} seed {seed_number} on {task} at budget {budget} comes from several "
                                    f"train cells (studies {', '.join(metrics.studies[ambiguous[0]])}) under one "
                                    "setting; pass --study to check one")
            self._metrics[success] = metrics
        return self._metrics[success]

    def study_settings(self, runs: RunSettings) -> dict[str, str]:
        """Study -> the label of the setting(s) its runs are in (' / ' between several), with its replay settings
        where they are not the defaults."""
        found: dict[str, set[str]] = {}
        for study, run_id in self.con.execute("SELECT DISTINCT study, run_id FROM episodes").fetchall():
            if study is not None:
                found.setdefault(study, set()).add(runs.of(run_id).label)
        return {study: _joined(" / ".join(sorted(labels)), runs.replays.get(study, ""))
                for study, labels in found.items()}

    def known_studies(self) -> list[str]:
        return sorted(row[0] for row in self.con.execute("SELECT DISTINCT study FROM episodes").fetchall()
                      if row[0] is not None)

    def paired(self, a: dict[int, float], b: dict[int, float]):
        return paired_delta(a, b, seed=self.seed, n_resamples=self.n_resamples, confidence=self.confidence)


def _series_name(claim: Claim) -> str:
    return _metric_series(claim.metric)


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
                elif delta.a_mean is not None and delta.b_mean is not None:
                    floor = at_floor(claim, {a: delta.a_mean, b: delta.b_mean})
                    answer, reason = ("untestable", floor) if floor else (answer, reason)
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
        if floor := at_floor(claim, means):
            checks.append(Check(task, "", "untestable", figure, floor))
        elif mine > means[runner] + TIE_TOLERANCE:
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
        best = {m: max(column[i] for column in columns) for i, m in enumerate(methods)} if present else {}
        if not present:
            checks.append(Check(task, "", "missing", "", f"no family that {', '.join(methods)} all have"))
        elif floor := at_floor(claim, best):
            checks.append(Check(task, "", "untestable", figure, floor.replace(" (", " in every family (", 1)))
        elif min(seeds) < 2:
            checks.append(Check(task, "", "undecided", figure, "fewer than 2 seeds in a family"))
        elif len(won) >= (claim.k or 0):
            checks.append(Check(task, "", "holds", figure))
        elif len(won) + len(absent) >= (claim.k or 0):
            checks.append(Check(task, "", "missing", figure, f"families not in the store: {', '.join(absent)}"))
        else:
            checks.append(Check(task, "", "fails", figure, f"won {len(won)}, needs {claim.k}"))
    return checks


def _selector_checks(claim: Claim, cells: list) -> list[Check]:
    """Table XVIII's count over `cells` (analysis.tables.audit.SelectionCell) of the claim's tasks."""
    from pgsim.analysis.selection import select

    improved, lost, total, seen = [], 0, 0, set()
    a, b = claim.a[0], claim.b[0]
    for cell in cells:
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


def _auc_checks(claim: Claim, rows: list[dict[str, Any]], encoders: tuple[str, ...]) -> list[Check]:
    """Table XX's AUC of each encoder's visual cost over the audited clips `rows` (CLIPS_SQL's), per task."""
    from pgsim.analysis.selection import scorer_ablation

    checks = []
    for task in claim.tasks:
        for encoder in encoders:
            clips = [(r["visual_cost"], bool(r["exploit"])) for r in rows if r["encoder"] == encoder
                     and r["visual_cost"] is not None and task in ("pooled", r["task"])]
            exploit = [x for _, x in clips]
            subject = encoder if len(encoders) > 1 else ""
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


def _audit_answers(ctx: _Context, claim: Claim, runs: RunSettings) -> list[ClaimResult]:
    """An audit claim (Tables XVIII, XX) answered per audited study's setting and encoder: the selection's visual
    cost is its study's primary encoder's; an AUC claim about `encoder` the store lacks is answered with each
    encoder it has, as stand-ins."""
    from pgsim.analysis.tables.audit import CLIPS_SQL, selection_cells

    label = ctx.study_settings(runs)
    groups: dict[tuple[str, str | None], list[Check]] = {}
    if claim.metric == "selector_regret":
        try:
            _, cells = selection_cells(ctx.con, "XVIII", ctx.study, claim.budget)
        except MissingEvidence as error:
            return [_result(ctx, claim, [Check(task, "", "missing", "", str(error).split(";")[0])
                                         for task in claim.tasks])]
        grouped: dict[tuple[str, str | None], list] = {}
        for cell in cells:
            if cell.slot.task in claim.tasks:
                encoder = cell.settings.encoder
                stand_in = encoder if claim.encoder and encoder != claim.encoder else None
                grouped.setdefault((label.get(cell.slot.study, ""), stand_in), []).append(cell)
        groups = {key: _selector_checks(claim, found) for key, found in grouped.items()}
        if not groups:
            groups[("", None)] = _selector_checks(claim, [])
    else:
        rows = [r for r in query_rows(ctx.con, CLIPS_SQL, {"study": ctx.study, "budget": claim.budget})
                if r["visual_cost"] is not None]
        by_setting: dict[str, list[dict[str, Any]]] = {}
        for row in rows:
            by_setting.setdefault(label.get(row["study"], ""), []).append(row)
        for setting, found in sorted(by_setting.items()) or [("", [])]:
            groups[(setting, None)] = _auc_checks(claim, found, claim.a)
            audited = {r["encoder"] for r in found}
            if claim.encoder and not audited & set(claim.a):
                for encoder in sorted(audited):
                    groups[(setting, encoder)] = _auc_checks(claim, found, (encoder,))
    return [_result(ctx, claim, checks, setting, stand_in) for (setting, stand_in), checks in groups.items()]


STABLE_SQL = """
SELECT study, task, method, budget, run_id, train_cell_id, family, cell_id, count(stable_success) AS rows,
       count(*) FILTER (WHERE stable_success) AS stable
FROM episodes
WHERE ($study IS NULL OR study = $study) AND list_contains($tasks, task)
      AND ($families IS NULL OR list_contains($families, family))
      AND ($studies IS NULL OR list_contains($studies, study))
GROUP BY ALL
ORDER BY train_cell_id, family, study, cell_id
"""


def _all_zero(ctx: _Context, claim: Claim) -> list[Check]:
    """Stable-final-state successes of `families` (Table XV: the nominal replay; default every family), each
    train cell's family counted once whichever studies record it (from its replay of the most episodes, then the
    first study by name, as seed_metrics reads it)."""
    found = query_rows(ctx.con, STABLE_SQL, {"study": ctx.study, "tasks": list(claim.tasks),
                                             "families": list(claim.families) or None, "studies": ctx.studies})
    replays: dict[tuple[str, str], dict[str, Any]] = {}  # (train cell, family): its replay of the most episodes
    for row in found:
        pair = (row["train_cell_id"], row["family"])
        if (ctx.keep is None or ctx.keep(row["run_id"])) and (pair not in replays
                                                               or row["rows"] > replays[pair]["rows"]):
            replays[pair] = row
    rows: dict[tuple, dict[str, Any]] = {}
    for row in replays.values():
        key = (row["task"], row["method"], row["budget"])
        total = rows.setdefault(key, {"task": key[0], "method": key[1], "budget": key[2], "rows": 0, "stable": 0})
        total["rows"] += row["rows"]
        total["stable"] += row["stable"]
    where = f" of {', '.join(claim.families)}" if claim.families else ""
    checks = []
    for task in claim.tasks:
        here = [r for r in rows.values() if r["task"] == task and r["rows"] and (not claim.a or r["method"] in claim.a)]
        budgets = sorted({r["budget"] for r in here})
        budget = claim.budget if claim.budget is not None else (budgets[-1] if budgets else None)
        here = [r for r in here if r["budget"] == budget]
        if not here or budget is None:
            checks.append(Check(task, "", "missing", "", f"no episodes{where} with stable_success"))
            continue
        lacking = [m for m in claim.a if m not in {r["method"] for r in here}]
        episodes, stable = sum(r["rows"] for r in here), sum(r["stable"] for r in here)
        figure = (f"{stable} of {episodes} episodes{where} ({', '.join(method_order(r['method'] for r in here))}) "
                  f"@{_k(budget)}")
        top = max(here, key=lambda r: r["stable"])
        checks.append(_judged(task, figure, f"{top['method']} holds the goal in {top['stable']}" if stable else "",
                              f"no {', '.join(lacking)} episodes" if lacking else ""))
    return checks


def _judged(task: str, figure: str, failure: str, missing: str, subject: str = "") -> Check:
    """A central check: fails with `failure` if there is one, else missing with `missing`, else holds."""
    if failure:
        return Check(task, subject, "fails", figure, failure)
    return Check(task, subject, "missing", figure, missing) if missing else Check(task, subject, "holds", figure)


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
        if floor := at_floor(claim, {f"{m} @{_k(b)}": v for (m, b), v in means.items()}):
            checks.append(Check(task, "", "untestable", figure, floor))
            continue
        checks.append(_judged(task, figure, "the top method changes" if tops[0] != tops[1] else "",
                              f"{', '.join(missing)} not at both budgets" if missing else ""))
    return checks


def _means(ctx: _Context, claim: Claim, task: str, methods: tuple[str, ...], series: tuple[str, ...]
           ) -> tuple[int | None, dict[str, dict[str, float]], Check | None]:
    """Central values per series and method at the claim's budget (its own, or the largest where every method
    has every series); else the missing Check."""
    metrics = ctx.metrics(claim.success)
    chosen = None
    for name in series:
        budget, missing, lacks = _budget(claim, metrics, task, methods, name)
        if budget is None:
            return None, {}, Check(task, "", "missing", "", missing, lacks)
        chosen = budget if chosen is None else min(chosen, budget)
    assert chosen is not None
    means = {}
    for name in series:
        values = {m: metrics.series((task, m, chosen), name) for m in methods}
        if not all(values.values()):
            return None, {}, Check(task, "", "missing", "", f"no budget where every method has {name}")
        means[name] = {m: float(np.mean(list(v.values()))) for m, v in values.items()}
    return chosen, means, None


def _metric_series(metric: str) -> str:
    return metric if metric.startswith("family:") else SERIES[metric]


def _top(means: dict[str, float]) -> str:
    """The method with the highest mean; a tie goes to the first in the paper's order."""
    order = method_order(means)
    return max(order, key=lambda m: (means[m], -order.index(m)))


def _against(ctx: _Context, claim: Claim, checks: list[Check], subject: Callable[[str], str]
             ) -> Iterator[tuple[str, str, int, dict[str, float], dict[str, float]]]:
    """Per task and `against` metric: (task, subject, budget, means by the claim's metric, means by the other),
    each missing pair appended to `checks` instead."""
    by = _metric_series(claim.metric)
    for task in claim.tasks:
        for other in claim.against:
            versus = _metric_series(other)
            named = subject(other) if len(claim.against) > 1 else ""
            budget, means, missing = _means(ctx, claim, task, claim.a, (by, versus))
            if missing is not None or budget is None:
                checks.append(Check(task, named, "missing", "", missing.reason if missing else "",
                                    missing.lacks if missing else ()))
                continue
            yield task, named, budget, means[by], means[versus]


def _rank_agreement(ctx: _Context, claim: Claim) -> list[Check]:
    """Table XVI: the Spearman correlation over methods between the claim's metric and each `against` metric."""
    checks: list[Check] = []
    value = claim.value if claim.value is not None else 0.0
    for task, subject, budget, mine, theirs in _against(ctx, claim, checks, lambda other: f"vs {other}"):
        methods = list(claim.a)
        rho = spearman(np.array([mine[m] for m in methods]), np.array([theirs[m] for m in methods]))
        figure = f"ρ {rho:.2f} over {len(methods)} methods @{_k(budget)}"
        if floor := at_floor(claim, {m: max(mine[m], theirs[m]) for m in methods}):
            checks.append(Check(task, subject, "untestable", figure, floor))
        elif np.isnan(rho):
            checks.append(Check(task, subject, "untestable", figure, "a constant ranking has no correlation"))
        else:
            checks.append(_judged(task, figure, "" if rho >= value else f"ρ below {value:g}", "", subject))
    return checks


def _oracle_pick(ctx: _Context, claim: Claim) -> list[Check]:
    """Table XVII: the method the claim's metric picks is the oracle of each `against` metric (regret 0)."""
    checks: list[Check] = []
    for task, subject, budget, mine, theirs in _against(ctx, claim, checks, lambda other: other):
        pick, oracle = _top(mine), _top(theirs)
        regret = theirs[oracle] - theirs[pick]
        figure = f"pick {pick}, oracle {oracle}, regret {regret:.1f} @{_k(budget)}"
        if floor := at_floor(claim, {m: max(mine[m], theirs[m]) for m in claim.a}):
            checks.append(Check(task, subject, "untestable", figure, floor))
        else:
            checks.append(_judged(task, figure, f"regret {regret:.1f} pp" if regret > TIE_TOLERANCE else "", "",
                                  subject))
    return checks


def _rank_changes(ctx: _Context, claim: Claim) -> list[Check]:
    """Table VIII: each variant of a ranked among b by the metric; holds where the rank is not the same for all."""
    checks = []
    series = _series_name(claim)
    for task in claim.tasks:
        budget, means, missing = _means(ctx, claim, task, (*claim.a, *claim.b), (series,))
        if missing is not None:
            checks.append(missing)
            continue
        values = means[series]
        ranks = {v: 1 + sum(values[m] > values[v] + TIE_TOLERANCE for m in claim.b) for v in claim.a}
        figure = ", ".join(f"{v} {values[v]:.1f} (#{ranks[v]})" for v in claim.a) + f" @{_k(budget or 0)}"
        if floor := at_floor(claim, values):
            checks.append(Check(task, "", "untestable", figure, floor))
        else:
            checks.append(_judged(task, figure, "" if len(set(ranks.values())) > 1 else
                                  f"every variant ranks #{ranks[claim.a[0]]}", ""))
    return checks


BY_RELATION = {"all_zero": _all_zero, "wins": _wins, "best": _best, "same_top": _same_top,
               "rank_agreement": _rank_agreement, "oracle_pick": _oracle_pick, "rank_changes": _rank_changes}
"""how each claim is checked by its relation (comparisons otherwise); audit claims by _audit_answers"""


def _check(ctx: _Context, claim: Claim) -> list[Check]:
    return BY_RELATION.get(claim.relation, _comparison)(ctx, claim)


def _result(ctx: _Context, claim: Claim, checks: list[Check], setting: str = "", stand_in: str | None = None
            ) -> ClaimResult:
    ordered = sorted(checks, key=lambda c: (task_rank(c.task), c.subject))
    return ClaimResult(claim, ctx.study, combine(ordered), tuple(ordered), setting, stand_in)


def _meets(ctx: _Context, claim: Claim) -> bool:
    """The scope holds evidence for what the claim compares: every method of `a` (any method, for a claim of
    none) and one of `b`, on one of its tasks, at each of its budgets."""
    wanted = set(claim.budgets) or ({claim.budget} if claim.budget is not None else set())
    have: dict[str, set[int]] = {}
    for task, method, budget, _seed in ctx.metrics(claim.success).cells:
        if task in claim.tasks:
            have.setdefault(method, set()).add(budget)

    def held(method: str) -> bool:
        return wanted <= have.get(method, set()) if wanted else method in have

    subjects = claim.a or tuple(have)
    return bool(subjects) and all(held(m) for m in subjects) and (not claim.b or any(held(m) for m in claim.b))


def _stand_in(ctx: _Context, claim: Claim, runs: RunSettings) -> str | None:
    """The encoders of the claim's visual methods' runs here, where the claim is about another encoder."""
    if claim.encoder is None:
        return None
    names = {*claim.a, *claim.b}
    used = {runs.encoders[cell.run_id] for (task, method, _b, _s), cells in ctx.metrics(claim.success).cells.items()
            if task in claim.tasks and method in names for cell in cells
            if cell.run_id is not None and cell.run_id in runs.encoders}
    return ", ".join(sorted(used)) if used and claim.encoder not in used else None


def _in_setting(runs: RunSettings, setting: Setting) -> Callable[[str | None], bool]:
    return lambda run_id: runs.of(run_id) == setting


def _joined(*labels: str) -> str:
    return ", ".join(label for label in labels if label)


def _by_setting(ctx: _Context, claim: Claim, runs: RunSettings) -> list[tuple[Setting, _Context]]:
    """The run settings of the scope's evidence, each with the scope restricted to its runs (the scope itself where
    there is one)."""
    present = sorted({runs.of(cell.run_id) for cells in ctx.all_metrics(claim.success).cells.values()
                      for cell in cells})
    if len(present) <= 1:
        return [(setting, ctx) for setting in present or [DEFAULT]]
    return [(setting, ctx.under(_in_setting(runs, setting))) for setting in present]


def _answers(ctx: _Context, claim: Claim, runs: RunSettings) -> list[ClaimResult]:
    """The claim under each setting of the scope (run setting, and replay setting) that meets it; if none does,
    once, as missing, read in the first."""
    if claim.metric in AUDIT_METRICS:
        found = _audit_answers(ctx, claim, runs)
    else:
        groups = [(replay, _by_setting(ctx.among(studies), claim, runs))
                  for replay, studies in runs.replay_groups(ctx.known_studies()).items()]
        found = [_result(sub, claim, _check(sub, claim), _joined(setting.label, replay), _stand_in(sub, claim, runs))
                 for replay, settings in groups for setting, sub in settings if _meets(sub, claim)]
        if not found:  # no setting holds the claim's subject: what is missing, read in the first
            first = groups[0][1][0][1]
            found = [_result(first, claim, _check(first, claim))]
    if claim.encoder and all(r.stand_in for r in found):
        reason = f"no evidence with encoder {claim.encoder}; answered with a stand-in only"
        found.insert(0, _result(ctx, claim, [Check(task, "", "missing", "", reason) for task in claim.tasks],
                                f"encoder {claim.encoder}"))
    return sorted(found, key=lambda r: r.stand_in is not None)


def evaluate_claims(con: duckdb.DuckDBPyConnection | Callable[[str | None], duckdb.DuckDBPyConnection],
                    claims: ClaimsFile, studies: Sequence[str | None] | None = None, *,
                    runs: RunSettings | None = None, seed: int = 0, n_resamples: int = 10_000,
                    confidence: float = 0.95) -> ClaimsReport:
    """Every claim of `claims` on the store (or in each of `studies`), under each setting of `runs` (the store's
    run settings, analysis.settings.run_settings; None: every run in one setting). `con` is a connection over the
    store's views, or a function giving the connection for one study or, given None, the store (the CLI's, which
    scopes each study's views and audit settings)."""
    runs = runs or RunSettings()
    scopes: list[str | None] = list(dict.fromkeys(studies)) if studies else [None]
    methods = sorted({name for claim in claims.claims if claim.metric not in AUDIT_METRICS
                      for name in (*claim.a, *claim.b)})
    results: list[list[ClaimResult]] = [[] for _ in claims.claims]
    for scope in scopes:
        scoped = con(scope) if callable(con) else con
        known = sorted(row[0] for row in scoped.execute("SELECT DISTINCT study FROM episodes").fetchall()
                       if row[0] is not None)
        if scope is not None and scope not in known:
            raise AnalysisError(f"no study {scope!r} in the store; it has: {', '.join(known) or 'no episodes'}")
        ctx = _Context(scoped, scope, seed, n_resamples, confidence, methods)
        for index, claim in enumerate(claims.claims):
            results[index].extend(_answers(ctx, claim, runs))
    return ClaimsReport(claims.label, tuple(scopes), claims.claims, tuple(tuple(row) for row in results),
                        {"seed": seed, "n_resamples": n_resamples, "confidence": confidence})


# -- rendering -----------------------------------------------------------------------------------------------------
MARK = {"holds": "holds", "fails": "FAILS", "undecided": "undecided", "untestable": "untestable",
        "missing": "missing", "flips": "FLIPS"}


def _summary(report: ClaimsReport) -> str:
    counts = report.counts()
    return (f"{len(report.claims)} claims: " + ", ".join(f"{counts[a]} {a}" for a in (*ANSWERS, "flips")
                                                        if counts[a]))


def _bootstrap_text(report: ClaimsReport) -> str:
    settings = report.settings
    return (f"paired-seed bootstrap, {settings.get('n_resamples')} resamples, "
            f"{100 * settings.get('confidence', 0.95):.0f}% CI, seed {settings.get('seed')}")


def _labelled(results: Sequence[ClaimResult], text: Callable[[ClaimResult], str]) -> str:
    """Each result's text, headed by where it comes from where there are several or it names a setting."""
    if len(results) == 1 and results[0].column == "store":
        return text(results[0])
    return "<br>".join(f"*{r.column}*: {text(r)}" for r in results)


def render_markdown(report: ClaimsReport) -> str:
    """One row per claim: the claim, where in the paper, the paper's figure, pgsim's answer and figure under each
    setting that meets it, the verdict across settings, and any answer from a stand-in encoder; then the reasons
    of what does not hold."""
    heading = ["Claim", "Paper", "Paper's figure", "Answer", "pgsim", "Across settings", "With a stand-in encoder"]
    lines = ["| " + " | ".join(heading) + " |", "|" + "---|" * len(heading)]
    notes = []
    for index, claim in enumerate(report.claims):
        own, stand_ins = report.answered(index), [r for r in report.results[index] if r.stand_in]
        row = [f"{claim.id}: {claim.text}", claim.where, claim.paper or "",
               _labelled(own, lambda r: MARK[r.answer]), _labelled(own, lambda r: r.figure or "-"),
               report.across_text(index),
               "<br>".join(f"*{r.column}*: {MARK[r.answer]}, {r.figure or '-'}" for r in stand_ins)]
        lines.append("| " + " | ".join(cell.replace("|", "/") for cell in row) + " |")
        for result in report.results[index]:
            if result.answer != "holds" and result.reason:
                notes.append(f"- `{claim.id}` ({result.column}): {result.answer}: {result.reason}")
    out = [f"**Claims of `{report.source}`**: {_summary(report)} ({_bootstrap_text(report)})", "", *lines]
    if notes:
        out += ["", *notes]
    return "\n".join(out)


def claims_table(report: ClaimsReport) -> TableResult:
    """The claims as a table (the evidence bundle's claims section): one row per claim."""
    rows = []
    for index, claim in enumerate(report.claims):
        results = report.results[index]
        rows.append([claim.id, claim.text, claim.where, claim.paper or "",
                     "; ".join(f"{r.column}: {MARK[r.answer]}" for r in results), report.across_text(index),
                     "; ".join(f"{r.column}: {r.figure}" for r in results if r.figure),
                     "; ".join(f"{r.column}: {r.reason}" for r in results if r.answer != "holds" and r.reason)])
    return TableResult(
        f"Claims of {report.source}: {_summary(report)}",
        ["Claim", "Statement", "Paper", "Paper's figure", "Answer", "Across settings", "pgsim", "Why not"], rows,
        [f"{_bootstrap_text(report)}; undecided: the CI straddles the claim's boundary or fewer than 2 seeds are "
         "shared; untestable: every compared method sits below the claim's floor (the task did not learn); "
         "missing: the evidence is not in the store (`pgsim claims --store S`)"])


def render_text(report: ClaimsReport) -> str:
    lines = []
    for index, claim in enumerate(report.claims):
        across = report.across_text(index)
        lines.append(f"{claim.id} ({claim.where}) [{across}]: {claim.text}")
        if claim.paper:
            lines.append(f"  paper: {claim.paper}")
        for result in report.results[index]:
            lines.append(f"  [{result.column}] {MARK[result.answer]}: {result.figure or '-'}")
            if result.answer != "holds" and result.reason:
                lines.append(f"    {result.reason}")
    lines.append(_summary(report))
    return "\n".join(lines)
