"""Statistics as small pure functions (numpy only; no I/O, no plotting). Every random function takes an explicit
`numpy.random.Generator`, so a seed makes results reproducible.

Shapes: per-seed arrays are (num_seeds,); a and b of a paired comparison are aligned by seed. Method-by-target
tables are (num_methods, num_targets); selector inputs are (num_candidates,).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np

if TYPE_CHECKING:
    from _typeshed import SupportsRichComparison

SeedKey = TypeVar("SeedKey", bound="SupportsRichComparison")
"""a key pair_seeds aligns on: a seed, or a sortable tuple such as (study, seed)"""

# Packed resample draws are made in blocks of at most this many (a large n_resamples never holds them all at once;
# a block is large enough that the per-digit numpy calls stay few).
_BOOTSTRAP_BLOCK = 1 << 16
# Resampled digits are summed through tables of at most this many entries (a group of digits per lookup).
_DIGIT_TABLE = 4096


def _digits_per_draw(num_seeds: int) -> int:
    """How many base-`num_seeds` digits (resampled seed indices) one draw from [0, num_seeds**k) carries: the
    largest k <= num_seeds with num_seeds**k <= 2**62 (a whole resample per draw up to 15 seeds)."""
    if num_seeds < 2:
        return 1
    digits = 1
    while digits < num_seeds and num_seeds ** (digits + 1) <= 1 << 62:
        digits += 1
    return digits


def _digit_group(num_seeds: int) -> int:
    """How many digits of a draw are summed per table lookup: the most whose table has <= _DIGIT_TABLE entries
    (never more than a draw holds)."""
    digits, group = _digits_per_draw(num_seeds), 1
    while group < digits and num_seeds ** (group + 1) <= _DIGIT_TABLE:
        group += 1
    return group


@dataclass(frozen=True)
class PairedBootstrap:
    mean_delta: float
    """mean over seeds of a - b"""
    low: float
    high: float
    """percentile confidence interval of the mean delta"""
    prob_positive: float
    """share of resamples whose mean delta is > 0"""


def _linear_quantiles(values: np.ndarray, quantiles: Sequence[float]) -> list[float]:
    """`np.quantile(values, quantiles)` (method 'linear'), bit for bit, from a partial sort of the needed ranks:
    np.quantile itself took 0.26 ms against this 0.18 ms per 5-seed bootstrap of 10,000 resamples, which put the
    bootstrap under its 10x-scipy goal (benchmarks/bootstrap_vs_scipy.py)."""
    count = values.size
    positions = [(count - 1) * q for q in quantiles]
    below = [int(np.floor(p)) for p in positions]
    ranks = sorted({rank for b in below for rank in (b, min(b + 1, count - 1))})
    ordered = np.partition(values, ranks)
    result = []
    for position, b in zip(positions, below):
        low, high, t = ordered[b], ordered[min(b + 1, count - 1)], position - b
        difference = high - low
        # numpy's _lerp: interpolate from the nearer end so that t = 1 gives `high` exactly.
        result.append(float(high - difference * (1 - t) if t >= 0.5 else low + difference * t))
    return result


@dataclass(frozen=True)
class SeedPairs:
    """Two per-seed series aligned on the seeds both have: a[i] and b[i] are seed seeds[i]'s values."""

    seeds: tuple
    """the shared seeds, ascending"""
    a: tuple[float, ...]
    b: tuple[float, ...]
    unpaired: tuple
    """the seeds only one side has, ascending: left out of a paired comparison"""


def pair_seeds(a: Mapping[SeedKey, float], b: Mapping[SeedKey, float]) -> SeedPairs:
    """Align {seed: value} maps `a` and `b` on their shared seeds (any sortable keys: seeds, (study, seed)), the
    input a paired-seed comparison needs; `seeds` is empty when they share none."""
    shared = tuple(sorted(set(a) & set(b)))
    return SeedPairs(shared, tuple(a[s] for s in shared), tuple(b[s] for s in shared),
                     tuple(sorted(set(a) ^ set(b))))


def paired_bootstrap(a, b, n_resamples: int = 10_000, confidence: float = 0.95, *,
                     rng: np.random.Generator) -> PairedBootstrap:
    """Paired-seed bootstrap (paper Sec. III): resample the seeds with replacement, take the mean per-seed delta.

    a, b: shape (num_seeds,), the same seeds in the same order. Returns the mean delta, its percentile interval at
    `confidence`, and P(delta > 0) over resamples.

    Resample r's seeds are the base-n digits (n = num_seeds, least significant first) of the r-th group of
    `ceil(n / k)` draws `rng.integers(0, n**k)`, k = `_digits_per_draw(n)` (the most digits a 62-bit draw holds):
    each digit is uniform on 0..n-1 and independent of the others, so this is resampling with replacement, with one
    random draw per resample instead of n up to 15 seeds (the paper has 5). The deltas are summed
    in a fixed order -- left to right within consecutive groups of `_digit_group(n)` digits of a draw, then the
    group sums left to right -- so the result equals a plain loop's bit for bit, on any machine (a BLAS or SIMD row
    sum would not, and a CI end at exactly 0 must not flip with memory alignment). Resamples are drawn a block
    at a time, which keeps the same stream.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired_bootstrap needs two 1-D arrays of equal length, got {a.shape} and {b.shape}")
    if n_resamples < 1 or not 0.0 < confidence < 1.0:
        raise ValueError(f"paired_bootstrap needs n_resamples >= 1 and 0 < confidence < 1, got {n_resamples} and "
                         f"{confidence}")
    delta = a - b
    missing = np.flatnonzero(np.isnan(delta))
    if missing.size:
        raise ValueError(f"paired_bootstrap: NaN at seed position(s) {', '.join(map(str, missing))}; pair only the "
                         "seeds both methods have")
    num_seeds = delta.size
    digits = _digits_per_draw(num_seeds)
    draws = -(-num_seeds // digits)
    # A resample's digits are summed a group at a time: sums[L][r] is the left-to-right sum of the deltas of the
    # first L digits of r (r < num_seeds**group), so one division and one lookup add `group` seeds. At most 5
    # seeds a whole resample is one group.
    group = _digit_group(num_seeds)
    base = num_seeds ** group
    # r < base laid out as a grid of `group` axes in C order: digit j of r (least significant first) is axis
    # group - 1 - j, so the partial sums are built by broadcasting, without dividing.
    partial, group_sums = np.zeros((num_seeds,) * group), {}
    for length in range(1, group + 1):
        axis_shape = [1] * group
        axis_shape[group - length] = num_seeds
        partial = partial + delta.reshape(axis_shape)
        group_sums[length] = partial.reshape(base)
    means = np.zeros(n_resamples)
    rows_per_block = max(1, _BOOTSTRAP_BLOCK // draws)
    for start in range(0, n_resamples, rows_per_block):
        stop = min(n_resamples, start + rows_per_block)
        packed = rng.integers(0, num_seeds ** digits, size=(stop - start, draws))
        sums, used = means[start:stop], 0
        if num_seeds <= group:
            group_sums[num_seeds].take(packed[:, 0], out=sums)
            continue
        for column in range(draws):
            value = packed[:, column]
            left = min(digits, num_seeds - used)
            while left:
                length = min(group, left)
                quotient = value // base
                sums += group_sums[length].take(value - quotient * base)
                value, used, left = quotient, used + length, left - length
    means /= num_seeds
    tail = (1.0 - confidence) / 2.0
    low, high = _linear_quantiles(means, [tail, 1.0 - tail])
    return PairedBootstrap(float(delta.mean()), low, high, int(np.count_nonzero(means > 0)) / n_resamples)


def mean_and_sd(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1) across seeds; sd is nan for a single seed."""
    values = np.asarray(values, dtype=np.float64)
    sd = float(values.std(ddof=1)) if values.size > 1 else float("nan")
    return float(values.mean()), sd


@dataclass(frozen=True)
class WinCounts:
    wins: np.ndarray
    """(num_methods,) int: targets each method wins outright"""
    ties: int
    """targets where two or more methods share the top value (within tol): nobody wins those"""
    winners: list
    """(num_targets,) the winning row index of each target, or None for a tie"""


def win_counts(values, tol: float = 1e-9, *, target_names: Sequence[str] | None = None) -> WinCounts:
    """Per-target winners (paper Table III): the method with the highest value wins a target.

    values: shape (num_methods, num_targets), e.g. per-family mean success of each cost form. A target where two
    or more methods are within `tol` of the top value is a tie. A target column with NaN raises ValueError naming
    it (`target_names`, when given, names columns in the message): drop missing targets before counting.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] == 0:
        raise ValueError(f"win_counts needs a (num_methods, num_targets) array with at least one method, "
                         f"got shape {values.shape}")
    if target_names is not None and len(target_names) != values.shape[1]:
        raise ValueError(f"win_counts: {len(target_names)} target names for {values.shape[1]} target columns")
    wins = np.zeros(values.shape[0], dtype=np.int64)
    winners: list[int | None] = []
    for column in range(values.shape[1]):
        scores = values[:, column]
        missing = np.flatnonzero(np.isnan(scores))
        if missing.size:
            name = f"{column} ({target_names[column]!r})" if target_names is not None else f"{column}"
            raise ValueError(f"win_counts: target column {name} has NaN for method row(s) "
                             f"{', '.join(map(str, missing))}; drop targets that a method is missing before counting")
        top = scores.max()
        leaders = np.flatnonzero(scores >= top - tol)
        if leaders.size == 1:
            wins[leaders[0]] += 1
            winners.append(int(leaders[0]))
        else:
            winners.append(None)
    return WinCounts(wins, sum(winner is None for winner in winners), winners)


def spearman(x, y) -> float:
    """Spearman rank correlation of x and y, shape (n,) each, with average ranks for ties (paper Table XVI):
    scipy.stats.spearmanr's, and nan when n < 2, when either side is constant, or when either side has a NaN."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"spearman needs two 1-D arrays of equal length, got {x.shape} and {y.shape}")
    if x.size < 2 or np.isnan(x).any() or np.isnan(y).any() or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    from scipy.stats import spearmanr

    return float(spearmanr(x, y).statistic)


@dataclass(frozen=True)
class SelectorRegret:
    pick: int
    """index the selector picks"""
    oracle: int
    """index with the best target value"""
    picked_value: float
    oracle_value: float
    regret: float
    """oracle_value - picked_value, >= 0"""
    selector_tied: bool
    """whether two or more candidates shared the top selector score"""


def selector_regret(selector, target, tol: float = 1e-9) -> SelectorRegret:
    """Regret of picking a checkpoint by `selector` instead of by the target itself (paper Tables XVII, XVIII).

    selector, target: shape (num_candidates,). The selector picks its argmax; candidates within `tol` of the top
    selector score are tied, and the tie is broken pessimistically: the tied candidate with the LOWEST target value
    (a selector that cannot tell candidates apart earns no credit for a lucky order). The oracle is the argmax of
    the target (the first one on ties; its value is the same).
    """
    selector, target = np.asarray(selector, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if selector.shape != target.shape or selector.ndim != 1 or selector.size == 0:
        raise ValueError(f"selector_regret needs two non-empty 1-D arrays of equal length, got {selector.shape} "
                         f"and {target.shape}")
    for name, values in (("selector", selector), ("target", target)):
        missing = np.flatnonzero(np.isnan(values))
        if missing.size:
            raise ValueError(f"selector_regret: {name} is NaN at candidate(s) {', '.join(map(str, missing))}; "
                             "drop candidates without a score")
    tied = np.flatnonzero(selector >= selector.max() - tol)
    pick = int(tied[np.argmin(target[tied])])
    oracle = int(np.argmax(target))
    picked_value, oracle_value = float(target[pick]), float(target[oracle])
    return SelectorRegret(pick, oracle, picked_value, oracle_value, oracle_value - picked_value, bool(tied.size > 1))
