"""Two or more studies' verdicts side by side (`pgsim verdict --study A --study B`): does a claim survive a change
of controller, budget or machine? One row per task and study, the rows of a task together, and each task marked
where the credit flips (credited in one study, not in another).

Each study is judged on its own, exactly as `pgsim verdict --study S` judges it (its own seeds, its own baselines,
each task at its own largest budget unless one is given); a study whose store lacks the method is shown as not
judged, with the reason, rather than stopping the comparison.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from pgsim.analysis.verdict.model import Verdict, json_ready, pm_text


@dataclass(frozen=True)
class StudyRow:
    task: str
    study: str
    budget: int | None
    seeds: tuple[int, ...]
    shift: tuple[float, float] | None
    worst: tuple[float, float] | None
    credited: bool | None
    """None: the task was not judged in this study"""
    answer: str
    """the verdict line after `VERDICT <task>: `, or why the study was not judged"""
    agreement: float | None
    seeds_needed: int | None
    credit: str
    """'FLIPS' where the task's credit differs between studies, 'same', or 'only in <study>'"""


@dataclass(frozen=True)
class StudyComparison:
    method: str
    metric: str
    studies: tuple[str, ...]
    rows: tuple[StudyRow, ...]
    flipped: tuple[str, ...]
    """tasks credited in one study and not in another"""
    verdicts: dict[str, Verdict | str]
    """each study's full verdict, or why it could not be judged"""

    @property
    def exit_code(self) -> int:
        """0 only when the method is credited on every task in every study (the gate's own rule)."""
        return 0 if self.rows and all(row.credited for row in self.rows) else 1

    def to_dict(self) -> dict:
        return json_ready({
            "method": self.method, "metric": self.metric, "studies": list(self.studies),
            "rows": [dataclasses.asdict(row) for row in self.rows], "flipped": list(self.flipped),
            "verdicts": {study: v if isinstance(v, str) else v.to_dict() for study, v in self.verdicts.items()},
            "exit_code": self.exit_code})


def compare_studies(method: str, metric: str, verdicts: dict[str, Verdict | str]) -> StudyComparison:
    """The side-by-side rows of `verdicts` (study -> its Verdict, or the one-line reason it has none), studies in
    the order given, tasks sorted."""
    judged = {study: {task.task: task for task in v.tasks} for study, v in verdicts.items() if isinstance(v, Verdict)}
    tasks = sorted({task for by_task in judged.values() for task in by_task})
    rows, flipped = [], []
    for task in tasks:
        answers = {by_task[task].credited for by_task in judged.values() if task in by_task}
        holders = [study for study, by_task in judged.items() if task in by_task]
        credit = ("FLIPS" if len(answers) > 1 else f"only in {holders[0]}" if len(holders) == 1 else "same")
        if len(answers) > 1:
            flipped.append(task)
        for study, verdict in verdicts.items():
            rows.append(_row(task, study, verdict, credit))
    return StudyComparison(method, metric, tuple(verdicts), tuple(rows), tuple(flipped), dict(verdicts))


def _row(task: str, study: str, verdict: Verdict | str, credit: str) -> StudyRow:
    found = None if isinstance(verdict, str) else next((t for t in verdict.tasks if t.task == task), None)
    if found is None:
        why = verdict if isinstance(verdict, str) else (
            f"not judged: {task} has the method only at budget {', '.join(map(str, verdict.not_at_budget[task]))}"
            if task in verdict.not_at_budget else f"not judged: the study has no {task} episodes of the method")
        return StudyRow(task, study, None, (), None, None, None, why, None, None, credit)
    stability = found.stability
    return StudyRow(task, study, found.budget, found.seeds, found.shift, found.worst, found.credited,
                    found.line.split(": ", 1)[1], stability.agreement if stability else None,
                    stability.seeds_needed if stability else None, credit)


def render_comparison(comparison: StudyComparison) -> str:
    """A markdown table, one row per task and study, and a closing line naming the flips."""
    lines = [f"# pgsim verdict: {comparison.method} on {comparison.metric}, studies "
             f"{', '.join(comparison.studies)} side by side", "",
             "| Task | Study | Budget | Seeds | Shift avg. % | Worst shift % | Verdict | Stability | Credit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row in comparison.rows:
        stability = ("n/a" if row.agreement is None else f"{row.agreement:.0%}"
                     + (f", ~{row.seeds_needed} seeds" if row.seeds_needed else ""))
        lines.append(f"| {row.task} | {row.study} | {row.budget if row.budget is not None else '—'} | "
                     f"{','.join(map(str, row.seeds)) or '—'} | {pm_text(row.shift)} | {pm_text(row.worst)} | "
                     f"{row.answer} | {stability} | {row.credit} |")
    tasks = len({row.task for row in comparison.rows})
    lines.append("")
    if comparison.flipped:
        lines.append(f"credit flips between studies on {len(comparison.flipped)} of {tasks} task(s): "
                     f"{', '.join(comparison.flipped)}")
    else:
        lines.append(f"the credit does not flip between studies on any of {tasks} task(s)")
    return "\n".join(lines)
