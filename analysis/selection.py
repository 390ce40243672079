"""Checkpoint selection from the visual audit, as small pure functions (numpy only; no I/O, no plotting).

Paper Sec. III and Tables XVIII-XX. Candidates are the methods of a (task, budget) in a fixed order (the analysis's
method order), each with one checkpoint per seed. Per method the selectors see means over its seeds:

  source       picks the highest source success (nominal success_once rate, 0-1)
  combined     picks the highest  source - alpha * vc_norm,  vc_norm = min-max of the methods' mean visual costs
               within the task (0 for every method when they are all equal)
  visual       picks the lowest mean visual cost
  oracle       picks the highest target (the rate the selection is judged on)

Ties (scores within TIE_TOLERANCE of the best) go to the first candidate in the given order: deterministic, and
a table says when it happened. Regret = oracle target - picked target, in percentage points.

Shapes: per-seed arrays are (num_methods, num_seeds), aligned by seed (the same seed in the same column for every
method), so a bootstrap resample draws seeds once for all methods (paired seeds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TIE_TOLERANCE = 1e-9
SELECTORS = ("source", "combined", "visual")
"""The three selectors a table shows, in its column order (the oracle is the reference, not a selector)."""


# -- one selection ----------------------------------------------------------------------------------------------
def normalized_cost(costs: np.ndarray) -> np.ndarray:
    """Min-max normalization over axis 0 (the methods): 0 for the cheapest, 1 for the dearest; all 0 when the
    methods' costs are equal (within TIE_TOLERANCE), so the combined score is then the source score."""
    costs = np.asarray(costs, dtype=np.float64)
    low, high = costs.min(axis=0), costs.max(axis=0)
    span = high - low
    flat = span <= TIE_TOLERANCE
    return np.where(flat, 0.0, (costs - low) / np.where(flat, 1.0, span))


def combined_score(source: np.ndarray, costs: np.ndarray, alpha: float) -> np.ndarray:
    """source - alpha * the within-task min-max normalized cost (axis 0: the methods)."""
    return np.asarray(source, dtype=np.float64) - alpha * normalized_cost(costs)


def first_best(scores: np.ndarray, *, lowest: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Index (along axis 0) of the best score, the first in order among those within TIE_TOLERANCE of it, and
    whether two or more shared the top. scores: (num_methods,) or (num_methods, num_resamples)."""
    scores = np.asarray(scores, dtype=np.float64)
    oriented = -scores if lowest else scores
    best = oriented.max(axis=0)
    leaders = oriented >= best - TIE_TOLERANCE
    return np.argmax(leaders, axis=0), leaders.sum(axis=0) > 1


@dataclass(frozen=True)
class Selection:
    """The selectors' picks for one target, at the methods' seed means."""

    picks: dict[str, int]
    """selector name (SELECTORS) -> index of the method it picks"""
    tied: dict[str, bool]
    """selector name -> whether its top score was shared (the first in method order was taken)"""
    regrets: dict[str, float]
    """selector name -> oracle target - picked target, percentage points (>= 0)"""
    oracle: int
    oracle_tied: bool
    oracle_value: float
    """the oracle's target, %"""


def selector_scores(source: np.ndarray, costs: np.ndarray, alpha: float) -> dict[str, tuple[np.ndarray, bool]]:
    """selector -> (score, lowest wins) over axis 0 (methods); any further axes are resamples."""
    return {"source": (source, False), "combined": (combined_score(source, costs, alpha), False),
            "visual": (costs, True)}


def select(source, costs, target, alpha: float) -> Selection:
    """Pick by each selector from per-method means (shape (num_methods,) each; fractions for source and target,
    the mean visual cost for costs) and measure the regret of each pick on `target`."""
    source, costs, target = (_checked(name, values) for name, values in
                             (("source", source), ("costs", costs), ("target", target)))
    if not source.shape == costs.shape == target.shape or source.ndim != 1:
        raise ValueError(f"select needs three (num_methods,) arrays, got {source.shape}, {costs.shape}, "
                         f"{target.shape}")
    oracle, oracle_tied = first_best(target)
    picks, tied, regrets = {}, {}, {}
    for name, (score, lowest) in selector_scores(source, costs, alpha).items():
        pick, shared = first_best(score, lowest=lowest)
        picks[name], tied[name] = int(pick), bool(shared)
        regrets[name] = _pp(target[oracle] - target[pick])
    return Selection(picks, tied, regrets, int(oracle), bool(oracle_tied), _pp(target[oracle]))


def _pp(fraction: float) -> float:
    """A fraction as percentage points, rounded off below the tie tolerance (no -0.0, no 1e-15 'regret')."""
    value = 100.0 * float(fraction)
    return 0.0 if abs(value) < 100 * TIE_TOLERANCE else value


def _checked(name: str, values) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.size == 0:
        raise ValueError(f"{name}: no candidates")
    missing = np.flatnonzero(np.isnan(array.reshape(array.shape[0], -1)).any(axis=1))
    if missing.size:
        raise ValueError(f"{name} is NaN for candidate(s) {', '.join(map(str, missing))}; drop candidates "
                         "without a score")
    return array


# -- paired-seed bootstrap --------------------------------------------------------------------------------------
def resample_means(values: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """Per-method means over each resample's seeds. values: (num_methods, num_seeds); draws: (num_resamples,
    num_seeds) seed positions -> (num_methods, num_resamples).

    The seeds are added one position at a time, left to right (elementwise adds, no reduction), so a mean is the
    same bits on any machine: a tie between two methods must not flip with the summation order of a SIMD sum.
    """
    total = np.zeros((values.shape[0], draws.shape[0]))
    for column in range(draws.shape[1]):
        total += values[:, draws[:, column]]
    return total / draws.shape[1]


@dataclass(frozen=True)
class SelectionBootstrap:
    """Source-only vs combined over paired-seed resamples (Table XIX, Fig. 10)."""

    p_source_oracle: float
    """share of resamples where source-only picks an oracle method (its regret is 0)"""
    p_combined_oracle: float
    delta_mean: float
    """mean over resamples of regret_source - regret_combined, pp (positive: combined is better)"""
    low: float
    high: float
    """percentile interval of the delta at the confidence level"""
    p_combined_better: float
    """share of resamples where combined has strictly less regret than source-only"""
    deltas: np.ndarray
    """(num_resamples,) the resampled deltas, pp"""


def bootstrap_selection(source, costs, target, alpha: float, n_resamples: int, *, rng: np.random.Generator,
                        confidence: float = 0.95) -> SelectionBootstrap:
    """Resample seeds with replacement (one draw of seed positions per resample, the same for every method), take
    each method's means over the drawn seeds, and select from those means as `select` does.

    source, costs, target: (num_methods, num_seeds), seed-aligned. One seed (or identical seeds) gives every
    resample the same means: the probabilities are then 0 or 1 and the interval is a point.
    """
    source, costs, target = (_checked(name, values) for name, values in
                             (("source", source), ("costs", costs), ("target", target)))
    if not source.shape == costs.shape == target.shape or source.ndim != 2:
        raise ValueError(f"bootstrap_selection needs three (num_methods, num_seeds) arrays, got {source.shape}, "
                         f"{costs.shape}, {target.shape}")
    if n_resamples < 1 or not 0.0 < confidence < 1.0:
        raise ValueError(f"bootstrap_selection needs n_resamples >= 1 and 0 < confidence < 1, got {n_resamples} "
                         f"and {confidence}")
    draws = rng.integers(0, source.shape[1], size=(n_resamples, source.shape[1]))
    source_means, cost_means, target_means = (resample_means(v, draws) for v in (source, costs, target))
    columns = np.arange(n_resamples)
    oracle_value = target_means.max(axis=0)
    regret = {}
    for name, (score, lowest) in selector_scores(source_means, cost_means, alpha).items():
        if name in ("source", "combined"):
            pick, _ = first_best(score, lowest=lowest)
            regret[name] = oracle_value - target_means[pick, columns]
    deltas = 100.0 * (regret["source"] - regret["combined"])
    deltas[np.abs(deltas) < 100 * TIE_TOLERANCE] = 0.0
    tail = (1.0 - confidence) / 2.0
    low, high = (float(q) for q in np.quantile(deltas, [tail, 1.0 - tail]))
    return SelectionBootstrap(
        p_source_oracle=_share(regret["source"] <= TIE_TOLERANCE),
        p_combined_oracle=_share(regret["combined"] <= TIE_TOLERANCE),
        delta_mean=float(np.mean(deltas)), low=low, high=high,
        p_combined_better=_share(regret["combined"] < regret["source"] - TIE_TOLERANCE), deltas=deltas)


def _share(mask: np.ndarray) -> float:
    return int(np.count_nonzero(mask)) / mask.size


# -- scorer ablation (Table XX) ---------------------------------------------------------------------------------
def exploit_auc(exploit_costs, other_costs) -> float:
    """Mann-Whitney AUC: P(an exploit clip costs more than a non-exploit clip), a tie counting 1/2; nan when
    either side has no clip."""
    positive = np.asarray(exploit_costs, dtype=np.float64)
    negative = np.sort(np.asarray(other_costs, dtype=np.float64))
    if positive.size == 0 or negative.size == 0:
        return float("nan")
    below = np.searchsorted(negative, positive, side="left")
    equal = np.searchsorted(negative, positive, side="right") - below
    return float((below.sum() + 0.5 * equal.sum()) / (positive.size * negative.size))


def top_k_precision(costs, exploit, k: int = 10) -> float:
    """Expected share of exploit clips among the k highest costs when ties are broken at random (tie-aware):
    clips above the k-th highest cost all count; the slots left are filled from the clips tied at it, each
    equally likely. With fewer than k clips, k is their number; nan with none."""
    costs, exploit = np.asarray(costs, dtype=np.float64), np.asarray(exploit, dtype=bool)
    if costs.shape != exploit.shape or costs.ndim != 1:
        raise ValueError(f"top_k_precision needs two 1-D arrays of equal length, got {costs.shape} and "
                         f"{exploit.shape}")
    k = min(k, costs.size)
    if k == 0:
        return float("nan")
    threshold = np.sort(costs)[::-1][k - 1]
    above, at = costs > threshold, costs == threshold
    slots = k - int(above.sum())
    expected = exploit[above].sum() + slots * exploit[at].sum() / at.sum()
    return float(expected / k)


@dataclass(frozen=True)
class ScorerAblation:
    clips: int
    exploit_clips: int
    exploit_cost: float
    """mean cost of the exploit clips (nan without one)"""
    other_cost: float
    auc: float
    top_k: float
    k: int
    """the k of top_k (10, or fewer when there are fewer clips)"""


def scorer_ablation(costs, exploit, k: int = 10) -> ScorerAblation:
    """Table XX's row for one encoder over one set of clips: costs (n,), exploit labels (n,) bool."""
    costs, exploit = np.asarray(costs, dtype=np.float64), np.asarray(exploit, dtype=bool)
    hit, miss = costs[exploit], costs[~exploit]
    return ScorerAblation(int(costs.size), int(hit.size), float(hit.mean()) if hit.size else float("nan"),
                          float(miss.mean()) if miss.size else float("nan"), exploit_auc(hit, miss),
                          top_k_precision(costs, exploit, k), min(k, int(costs.size)))
