"""A verdict as the text `pgsim verdict` prints."""

from __future__ import annotations

from pgsim.analysis.paired import interval_text
from pgsim.analysis.verdict.model import (
    CI_WIDTH_THRESHOLD_PP,
    METRICS,
    SEED_SD_THRESHOLD_PP,
    Verdict,
    pm_text,
)
from pgsim.analysis.verdict.stability import (
    STABILITY_RESAMPLES,
    STABLE_SHARE,
)


def render_text(verdict: Verdict) -> str:
    """A markdown-ish block per task, each ending with its VERDICT line."""
    words = METRICS[verdict.metric][1]
    lines = [f"# pgsim verdict: {verdict.method} against cheap-control baselines {', '.join(verdict.baselines)}, on "
             f"{verdict.metric}",
             f"Paired-seed bootstrap of {verdict.method} minus each baseline on shifted and worst-shift {words} "
             f"({verdict.n_resamples:,} resamples, {verdict.confidence:.0%} CI, seed {verdict.seed}); credited on a "
             "task only if both CIs' lower ends are > 0 against every baseline present. Flags: seed sd > "
             f"{SEED_SD_THRESHOLD_PP:.0f} pp or a CI wider than {CI_WIDTH_THRESHOLD_PP:.0f} pp; an all-zero stable "
             f"evaluator. Stability: the share of {STABILITY_RESAMPLES} seed resamples that repeat the answer "
             f"(stable at >= {STABLE_SHARE:.0%}), and the seeds the per-seed spread needs for a credit that stable.",
             ""]
    for task in verdict.tasks:
        lines += [f"## {task.task}: budget {task.budget}, study {', '.join(task.studies)}, seeds "
                  f"{','.join(map(str, task.seeds))}",
                  f"{verdict.method}: source {pm_text(task.source)}, shift avg. {pm_text(task.shift)}, worst shift "
                  f"{pm_text(task.worst)} (% mean ± sd over seeds)", ""]
        if task.comparisons:
            lines += ["| Baseline | Shared seeds | Baseline shift % | Shift Δ pp [CI] | Worst Δ pp [CI] "
                      "| Ruled out |", "|---|---|---|---|---|---|"]
            for c in task.comparisons:
                base = "n/a" if c.baseline_shift is None else f"{c.baseline_shift:.1f}"
                verdict_cell = "yes" if c.ruled_out else f"no: {c.note}"
                lines.append(f"| {c.baseline} | {','.join(map(str, c.seeds)) or 'none'} | {base} | "
                             f"{interval_text(c.shift) if c.shift else 'n/a'} | "
                             f"{interval_text(c.worst) if c.worst else 'n/a'} | {verdict_cell} |")
            lines.append("")
        if task.strict_wins:
            lines.append(f"Strict replay families, Tables III / IX counting (mean {words} over seeds per family; "
                         "shown beside the gate, not in it):")
            lines += [f"- {wins.text}" if wins.families else f"- vs {wins.baseline}: no strict family both have"
                      for wins in task.strict_wins]
            lines.append("")
        lines.append("Checklist (Table IV):")
        lines += [f"- [{'x' if row.present else ' '}] {row.item}: {'present' if row.present else 'MISSING'} — "
                  f"{row.detail}" for row in task.checklist]
        lines += ["", "Flags:"] + ([f"- {flag}" for flag in task.flags] or ["- none"])
        if task.stability is not None:
            lines += ["", task.stability.text(task.credited)]
        lines += ["", task.line, ""]
    for task_name, budgets in verdict.not_at_budget.items():
        lines.append(f"not judged: {task_name} has {verdict.method} only at budget {', '.join(map(str, budgets))}")
    credited = sum(task.credited for task in verdict.tasks)
    lines.append(f"{verdict.method}: credited on {credited} of {len(verdict.tasks)} task(s), on {verdict.metric}")
    return "\n".join(lines)
