"""What a verdict is: the gate's settings (baselines, metrics, thresholds), its error, and the data it
returns (Verdict, TaskVerdict, Comparison, ChecklistRow, StrictWins), JSON-ready."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from pgsim.analysis.paired import interval_text
from pgsim.analysis.stats import PairedBootstrap
from pgsim.analysis.verdict.stability import (
    GATE_RESAMPLES,
    STABILITY_RESAMPLES,
    STABLE_SHARE,
    Stability,
)
from pgsim.analysis.vocabulary import CHEAP_CONTROL_BASELINES
from pgsim.errors import AnalysisError

DEFAULT_BASELINES = CHEAP_CONTROL_BASELINES
SEED_SD_THRESHOLD_PP = 20.0
CI_WIDTH_THRESHOLD_PP = 50.0
METRICS = {"success_once": ("success", "event success"),
           "stable_success": ("stable_success", "stable success (goal held over the final 5 steps)")}
"""--metric name -> (its per-variant rate in `variant_success`, how the verdict words it)"""
DEFAULT_METRIC = "success_once"


class VerdictError(AnalysisError, ValueError):
    """The store cannot answer the question as asked; the message is one line naming what to change."""


@dataclass(frozen=True)
class StrictWins:
    """M against one baseline over the strict replay families both have, counted as Tables III and IX count: per
    family, the higher mean over seeds wins, means within TIE_TOLERANCE tie. Shown beside the gate, not in it."""
    baseline: str
    families: tuple[str, ...]
    won: tuple[str, ...]
    tied: tuple[str, ...]
    lost: tuple[str, ...]

    @property
    def text(self) -> str:
        return (f"vs {self.baseline}: won {len(self.won)}, tied {len(self.tied)}, lost {len(self.lost)} of "
                f"{len(self.families)}" + (f" (won {', '.join(self.won)})" if self.won else ""))


@dataclass(frozen=True)
class Comparison:
    """M minus one baseline on one task, paired on the seeds both have with action_shift evidence."""
    baseline: str
    seeds: tuple[int, ...]
    baseline_shift: float | None
    """the baseline's mean shifted success over the shared seeds (%)"""
    shift: PairedBootstrap | None
    """M - baseline, shifted success (pp); None without a shared seed"""
    worst: PairedBootstrap | None
    """M - baseline, worst-shift success (pp)"""
    ruled_out: bool
    note: str

    def explanation(self) -> str:
        if self.shift is None or len(self.seeds) < 2:
            return f"{self.baseline} ({self.note})"
        shown = ("worst", self.worst) if self.shift.low > 0 else ("shift", self.shift)
        interval = shown[1]
        assert interval is not None  # with shift and >= 2 shared seeds, worst pairs on the same seeds (_compare)
        return f"{self.baseline} ({shown[0]} Δ {interval_text(interval)})"


@dataclass(frozen=True)
class ChecklistRow:
    item: str
    present: bool
    detail: str


@dataclass(frozen=True)
class TaskVerdict:
    task: str
    budget: int
    studies: tuple[str, ...]
    seeds: tuple[int, ...]
    source: tuple[float, float] | None
    shift: tuple[float, float] | None
    worst: tuple[float, float] | None
    """M's (mean, sd) over seeds, %"""
    comparisons: tuple[Comparison, ...]
    missing_baselines: dict[str, str]
    credited: bool
    explained_by: tuple[str, ...]
    """baselines not ruled out, the strongest relative to M first"""
    reason: str
    checklist: tuple[ChecklistRow, ...]
    flags: tuple[str, ...]
    stability: Stability | None = None
    metric: str = DEFAULT_METRIC
    strict_wins: tuple[StrictWins, ...] = ()
    """M against each compared baseline over the strict replay families (Tables III / IX counting)"""

    @property
    def line(self) -> str:
        """`VERDICT <task>: ...`; another metric than event success is named after the task."""
        where = self.task if self.metric == DEFAULT_METRIC else f"{self.task} [{self.metric}]"
        if self.credited:
            return f"VERDICT {where}: credited"
        return f"VERDICT {where}: NOT credited — {self.reason}"


@dataclass(frozen=True)
class Verdict:
    method: str
    baselines: tuple[str, ...]
    study: str | None
    seed: int
    n_resamples: int
    confidence: float
    tasks: tuple[TaskVerdict, ...]
    not_at_budget: dict[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    """tasks the method has only at other budgets than an explicit --budget (task -> its budgets there)"""
    metric: str = DEFAULT_METRIC

    @property
    def credited(self) -> bool:
        return all(task.credited for task in self.tasks)

    @property
    def exit_code(self) -> int:
        return 0 if self.credited else 1

    def to_dict(self) -> dict:
        result = json_ready(dataclasses.asdict(self))
        for task, data in zip(self.tasks, result["tasks"]):
            data["verdict_line"] = task.line
        result.update(credited=self.credited, exit_code=self.exit_code,
                      thresholds={"seed_sd_pp": SEED_SD_THRESHOLD_PP, "ci_width_pp": CI_WIDTH_THRESHOLD_PP,
                                  "stability_resamples": STABILITY_RESAMPLES, "gate_resamples": GATE_RESAMPLES,
                                  "stable_share": STABLE_SHARE})
        return result


def json_ready(value):
    """NaN becomes None (JSON has no NaN); tuples become lists."""
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def pm_text(stats: tuple[float, float] | None) -> str:
    if stats is None:
        return "n/a"
    mean, sd = stats
    return f"{mean:.1f}" if math.isnan(sd) else f"{mean:.1f} ± {sd:.1f}"
