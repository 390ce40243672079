"""The falsification checklist (paper Sec. VI, Table IV) as a gate: could a method's robustness gain already be
explained by a cheap action-cost baseline under the same held-out shifts?

Per task, at one training budget, a method M is credited only if BOTH its shifted success (`seed_summary.shift_avg`,
the mean over the action_shift variants) and its worst-shift success (`seed_summary.worst_shift`) beat EVERY
cheap-control baseline present: a paired-seed bootstrap of M minus the baseline, paired on seed over the seeds both
have, whose CI lower end is > 0. A baseline with fewer than 2 shared seeds cannot be ruled out. Missing evidence
(baselines, families, audits) is reported beside the verdict, which judges on what the store has.

The metric is event success (`success_once`: the goal entered at any step, as the paper's tables count it) unless
`metric="stable_success"` asks for the stable-final-state one (the goal held over the final 5 steps): the same gate,
source, shift average and worst shift, each from the per-variant rates of that column (`variant_success`). On the toy
the exploit is invisible to the first and plain under the second.

All success values here are percentages (0-100), and deltas are percentage points. Every comparison's bootstrap
draws from its own `numpy.random.default_rng(seed)`, so a result does not depend on which other baselines ran.
Each task verdict also says how stable it is (`pgsim.analysis.verdict.stability`): the share of seed resamples
that repeat its answer, and the seeds its spread needs for a stable credit.

The package: `model` (settings and the returned data), `judge` (the gate), `text` (its rendering), `stability`
(the seed-resample stability), `studies` (several studies side by side).
"""

from __future__ import annotations

from pgsim.analysis.verdict.judge import AUDIT_ROW, EVIDENCE_SQL, INVENTORY_SQL, STRICT_SQL, judge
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
    json_ready,
    pm_text,
)
from pgsim.analysis.verdict.text import render_text
from pgsim.analysis.vocabulary import CHEAP_CONTROL_BASELINES, STRICT_SHIFT_FAMILIES

__all__ = ["AUDIT_ROW", "CHEAP_CONTROL_BASELINES", "CI_WIDTH_THRESHOLD_PP", "ChecklistRow", "Comparison",
           "DEFAULT_BASELINES", "DEFAULT_METRIC", "EVIDENCE_SQL", "INVENTORY_SQL", "METRICS",
           "SEED_SD_THRESHOLD_PP", "STRICT_SHIFT_FAMILIES", "STRICT_SQL", "StrictWins", "TaskVerdict",
           "Verdict", "VerdictError", "json_ready", "judge", "pm_text", "render_text"]
