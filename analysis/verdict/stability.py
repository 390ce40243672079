"""How stable is a verdict? Two numbers beside every task's answer (issue 12, item 10b).

A verdict rests on a handful of chaotic training runs per method; floating-point differences between machines act
like a fresh draw of them, and a verdict near the gate's edge can flip on such a draw. So each task verdict carries:

* **agreement**: the share of `STABILITY_RESAMPLES` seed resamples under which the gate gives the same answer as
  on the observed seeds. A resample draws the judged method's seeds with replacement (each seed's runs of every
  method go together, as the gate pairs them on seed); every comparison keeps the drawn seeds it shares, and the
  gate is applied as `pgsim verdict` applies it -- >= 2 paired seeds (a seed drawn twice counts once), and a
  paired-seed bootstrap (`GATE_RESAMPLES` resamples) whose lower CI end is > 0 on both shifted and worst-shift
  success against every baseline. Read it as the chance that as many fresh runs repeat the answer, if the runs'
  spread is what was seen. A huge effect gives 1.0; an effect whose CI ends at about zero 0.4-0.7 (a coin flip);
  a null effect (mean delta 0) a high agreement with "NOT credited", the answer more seeds would repeat (0.94 for
  per-seed deltas -10, -5, 0, +5, +10 pp).
* **seeds needed**: how many seeds the observed per-seed spread needs for the gate to credit the method in
  `STABLE_SHARE` of fresh draws, if the observed mean deltas are the true ones -- the normal-approximation power
  of the gate's one-sided test: n = ceil(((z_{1-a/2} + z_{STABLE_SHARE}) * sd / mean)^2) per comparison and metric
  (sd, mean: of the per-seed deltas over the shared seeds; a = 1 - confidence), at least 2, the largest over the
  comparisons (the binding one is named). It does not exist where a mean delta is <= 0 (more seeds would only make
  "NOT credited" surer) or a comparison has one shared seed (no spread to measure).

Each resample draws from its own generator, `default_rng([seed, r])`, and sums deltas left to right, so the
numbers do not depend on the machine, on which comparison stopped a resample early, or on other tasks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

STABILITY_RESAMPLES = 400
"""seed resamples behind `agreement` (its standard error is at most 0.025)"""
GATE_RESAMPLES = 1000
"""the gate's paired bootstrap inside each seed resample (the verdict itself uses 10,000)"""
STABLE_SHARE = 0.8
"""a verdict is called stable when its answer repeats in at least this share of draws (conventional power 0.8)"""


@dataclass(frozen=True)
class PairedSeries:
    """One comparison's inputs: per shared seed, the judged method's minus the baseline's value (pp), for each of
    the gate's two metrics."""

    baseline: str
    shift: Mapping[int, float]
    worst: Mapping[int, float]


@dataclass(frozen=True)
class Stability:
    agreement: float | None
    """share of seed resamples whose gate answer equals the observed one; None when the answer rests on missing
    evidence rather than on seeds"""
    resamples: int
    seeds_needed: int | None
    """seeds for an answer of 'credited' in STABLE_SHARE of fresh draws (normal approximation); None: see note"""
    binding: str | None
    """the comparison and metric that need the most seeds, e.g. 'energy, worst shift'"""
    seeds: int
    """seeds observed (the judged method's, with action_shift evidence)"""
    note: str

    @property
    def stable(self) -> bool | None:
        return None if self.agreement is None else self.agreement >= STABLE_SHARE

    def text(self, credited: bool) -> str:
        """One line for the verdict and the report."""
        if self.agreement is None:
            return f"stability: not assessed ({self.note})"
        answer = "credited" if credited else "NOT credited"
        word = "stable" if self.stable else "UNSTABLE"
        return (f"stability: {word} — the gate answers {answer} under {self.agreement:.0%} of {self.resamples} seed "
                f"resamples; {self.note}")


def gate_lower_end(deltas: np.ndarray, rng: np.random.Generator, confidence: float) -> float:
    """The lower end of the paired-seed bootstrap interval of the mean of `deltas` (GATE_RESAMPLES resamples of
    the seeds; sums left to right, numpy's linear quantile)."""
    count = deltas.size
    drawn = rng.integers(0, count, size=(GATE_RESAMPLES, count))
    sums = np.zeros(GATE_RESAMPLES)
    for column in range(count):
        sums += deltas[drawn[:, column]]
    return float(np.quantile(sums / count, (1.0 - confidence) / 2.0))


def _ruled_out(series: PairedSeries, drawn: Sequence[int], rng: np.random.Generator, confidence: float) -> bool:
    kept = [seed for seed in drawn if seed in series.shift]
    if len(set(kept)) < 2:  # as the gate: one seed, however often drawn, measures no spread
        return False
    return all(gate_lower_end(np.array([values[s] for s in kept]), rng, confidence) > 0
               for values in (series.shift, series.worst))


def resampled_agreement(seeds: Sequence[int], comparisons: Sequence[PairedSeries], credited: bool, *, seed: int = 0,
                        confidence: float = 0.95, resamples: int = STABILITY_RESAMPLES) -> float:
    """The share of `resamples` draws of `seeds` (with replacement) under which the gate answers `credited`."""
    seeds = sorted(seeds)
    same = 0
    for index in range(resamples):
        rng = np.random.default_rng([seed, index])
        drawn = [seeds[i] for i in rng.integers(0, len(seeds), size=len(seeds))]
        # all() stops at the first baseline not ruled out: each resample's own generator keeps that harmless.
        answer = all(_ruled_out(series, drawn, rng, confidence) for series in comparisons)
        same += answer == credited
    return same / resamples


def seeds_for_credit(comparisons: Sequence[PairedSeries], confidence: float = 0.95,
                     share: float = STABLE_SHARE) -> tuple[int | None, str | None, str]:
    """(seeds needed, binding comparison, note): the normal-approximation sample size at which every comparison's
    lower CI end is > 0 with probability `share`, if the observed per-seed mean and sd of the deltas are the truth.
    A mean delta <= 0 is named before a comparison too short to measure a spread."""
    z = NormalDist().inv_cdf(1.0 - (1.0 - confidence) / 2.0) + NormalDist().inv_cdf(share)
    sizes, short = [], None
    for series in comparisons:
        for metric, values in (("shift avg.", series.shift), ("worst shift", series.worst)):
            deltas = np.array([values[s] for s in sorted(values)])
            where = f"{series.baseline}, {metric}"
            if deltas.size and deltas.mean() <= 0:
                return None, where, (f"mean Δ vs {series.baseline} on {metric} is {deltas.mean():+.1f} pp: no "
                                     "number of seeds would credit it (more would make NOT credited surer)")
            if deltas.size < 2:
                short = short or (where, f"{deltas.size} shared seed with {series.baseline}: no per-seed spread to "
                                         "size a stable verdict from")
                continue
            sizes.append((max(2, math.ceil((z * float(deltas.std(ddof=1)) / float(deltas.mean())) ** 2)), where))
    if short:
        return None, *short
    needed, binding = max(sizes, key=lambda size: size[0])  # the first of equal sizes: comparison order
    return needed, binding, ""


def assess(seeds: Sequence[int], comparisons: Sequence[PairedSeries], credited: bool, *, decided_by_seeds: bool,
           seed: int = 0, confidence: float = 0.95) -> Stability:
    """Both numbers for one task verdict. `decided_by_seeds` False (no action_shift evidence, no baseline): the
    answer does not depend on the seeds, and nothing is resampled."""
    if not decided_by_seeds or not comparisons:
        return Stability(None, 0, None, None, len(seeds), "the verdict rests on missing evidence, not on seeds")
    agreement = resampled_agreement(seeds, comparisons, credited, seed=seed, confidence=confidence)
    needed, binding, why = seeds_for_credit(comparisons, confidence)
    if needed is None:
        note = why
    else:
        note = (f"the observed per-seed spread needs ~{needed} seeds for a credit in {STABLE_SHARE:.0%} of fresh "
                f"draws (binding: {binding}; {len(seeds)} observed)")
    return Stability(agreement, STABILITY_RESAMPLES, needed, binding, len(seeds), note)
