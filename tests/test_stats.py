"""analysis/stats.py: hand-computed tiny cases, plain-loop references, and agreement with scipy."""

import itertools

import numpy as np
import pytest
import scipy.stats

from pgsim.analysis.stats import (
    PairedBootstrap,
    SelectorRegret,
    _linear_quantiles,
    mean_and_sd,
    paired_bootstrap,
    selector_regret,
    spearman,
    win_counts,
)

# -- paired_bootstrap -------------------------------------------------------------------------------------------

def resample_seeds(rng, n):
    """One resample's seed indices, as paired_bootstrap documents: the base-n digits of uniform draws from
    [0, n**k), k <= n the most digits a 62-bit draw holds (each digit uniform and independent: with replacement)."""
    k = 1
    while n > 1 and k < n and n ** (k + 1) <= 2 ** 62:
        k += 1
    seeds = []
    for value in rng.integers(0, n ** k, size=-(-n // k)).tolist():
        for _ in range(k):
            seeds.append(value % n)
            value //= n
    return seeds[:n]


def digit_group(n):
    """Seeds summed per lookup, as paired_bootstrap documents: the most digits whose table has <= 4096 entries,
    never more than one draw holds."""
    k = 1
    while n > 1 and k < n and n ** (k + 1) <= 2 ** 62:
        k += 1
    g = 1
    while g < k and n ** (g + 1) <= 4096:
        g += 1
    return k, g


def loop_bootstrap(a, b, n_resamples, confidence, rng):
    """The paper's definition, one resample at a time, summed in the documented order: left to right within
    consecutive groups of a draw's digits, then the group sums left to right."""
    n = len(a)
    k, g = digit_group(n)
    means = []
    for _ in range(n_resamples):
        seeds = resample_seeds(rng, n)
        per_draw = [seeds[i:i + k] for i in range(0, n, k)]
        groups = [draw[j:j + g] for draw in per_draw for j in range(0, len(draw), g)]
        means.append(sum(sum(a[i] - b[i] for i in group) for group in groups) / n)
    tail = (1 - confidence) / 2
    low, high = np.quantile(means, [tail, 1 - tail])
    return low, high, float(np.mean(np.array(means) > 0))


@pytest.mark.parametrize("num_seeds", [1, 2, 5, 13, 50])
@pytest.mark.parametrize("confidence", [0.95, 0.8])
def test_paired_bootstrap_equals_the_plain_loop(num_seeds, confidence):
    data = np.random.default_rng(num_seeds)
    a, b = data.random(num_seeds), data.random(num_seeds)
    fast = paired_bootstrap(a, b, 3000, confidence, rng=np.random.default_rng(11))
    low, high, positive = loop_bootstrap(a, b, 3000, confidence, np.random.default_rng(11))
    # Bit for bit: the same resamples, summed in the same order.
    assert (fast.low, fast.high, fast.prob_positive) == (low, high, positive)
    assert fast.mean_delta == pytest.approx(float(np.mean(a - b)))
    assert fast.low <= fast.high


def test_resampled_digits_are_uniform_and_independent():
    """The packed draws resample with replacement: every seed index equally likely, pairs independent."""
    rng = np.random.default_rng(4)
    draws = np.array([resample_seeds(rng, 5) for _ in range(20_000)])
    counts = np.bincount(draws.ravel(), minlength=5)
    assert scipy.stats.chisquare(counts).pvalue > 1e-3
    pairs = np.bincount(draws[:, 0] * 5 + draws[:, 4], minlength=25)
    assert scipy.stats.chisquare(pairs).pvalue > 1e-3


def test_paired_bootstrap_blocks_keep_the_stream(monkeypatch):
    """Drawing a block of resamples at a time must not change which seeds a resample uses."""
    import pgsim.analysis.stats as stats

    a, b = np.arange(7.0) ** 2, np.arange(7.0)
    whole = paired_bootstrap(a, b, 1001, rng=np.random.default_rng(5))
    monkeypatch.setattr(stats, "_BOOTSTRAP_BLOCK", 10)  # 10 resamples (one packed draw each) per block
    blocked = paired_bootstrap(a, b, 1001, rng=np.random.default_rng(5))
    assert blocked == whole
    # The generator is left where a plain loop would leave it.
    after_fast, after_loop = np.random.default_rng(5), np.random.default_rng(5)
    paired_bootstrap(a, b, 1001, rng=after_fast)
    loop_bootstrap(a, b, 1001, 0.95, after_loop)
    assert after_fast.integers(0, 1 << 30, 4).tolist() == after_loop.integers(0, 1 << 30, 4).tolist()


def test_paired_bootstrap_hand_cases():
    # Two seeds: resample means are 1 (both seed 0), 0 (one of each, half the time) or -1; P(> 0) is 1/4.
    result = paired_bootstrap([1.0, -1.0], [0.0, 0.0], 40_000, rng=np.random.default_rng(0))
    assert result.mean_delta == 0.0
    assert (result.low, result.high) == (-1.0, 1.0)
    assert result.prob_positive == pytest.approx(0.25, abs=0.01)
    constant = paired_bootstrap([0.7, 0.7, 0.7], [0.2, 0.2, 0.2], 500, rng=np.random.default_rng(1))
    assert (constant.low, constant.high, constant.prob_positive) == pytest.approx((0.5, 0.5, 1.0))
    single = paired_bootstrap([0.3], [0.5], 100, rng=np.random.default_rng(2))
    assert (single.mean_delta, single.low, single.high, single.prob_positive) == pytest.approx((-0.2, -0.2, -0.2, 0))
    assert isinstance(single, PairedBootstrap) and isinstance(single.prob_positive, float)


def test_paired_bootstrap_errors_name_the_problem():
    with pytest.raises(ValueError, match="equal length"):
        paired_bootstrap([1.0, 2.0], [1.0], rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="NaN at seed position"):
        paired_bootstrap([1.0, np.nan], [1.0, 2.0], rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="confidence"):
        paired_bootstrap([1.0], [1.0], confidence=1.5, rng=np.random.default_rng(0))


def test_linear_quantiles_are_numpys_bit_for_bit():
    data = np.random.default_rng(9)
    for _ in range(300):
        values = data.random(int(data.integers(1, 400)))
        if data.random() < 0.5:
            values = np.round(values, 1)  # many ties
        quantiles = [0.0, 0.025, 0.975, 1.0, float(data.random())]
        assert _linear_quantiles(values.copy(), quantiles) == [float(q) for q in np.quantile(values, quantiles)]


def scipy_bootstrap(a, b, n_resamples, seed):
    return scipy.stats.bootstrap((a, b), statistic=lambda a, b, axis=-1: (a - b).mean(axis=axis), paired=True,
                                 vectorized=True, method="percentile", n_resamples=n_resamples,
                                 rng=np.random.default_rng(seed)).confidence_interval


@pytest.mark.parametrize("num_seeds", [5, 50])
def test_paired_bootstrap_agrees_with_scipy_within_monte_carlo_error(num_seeds):
    """Independent generators on each side: the interval ends differ only by Monte-Carlo error.

    The tolerance comes from the bootstrap itself: an estimated q-quantile from R draws has standard error
    sqrt(q (1 - q) / R) / f(x_q), f the density of the resampled means at the quantile. Those means are close to
    normal with sd s = sd(a - b) / sqrt(n) (exact for the bootstrap mean), so f(x_q) = phi(1.96) / s. Both sides
    carry that error, so their difference has sqrt(2) times it; 6 such standard errors is the bound (a ~1e-9
    event for a normal error, so the fixed seeds here are not hiding a flaky test).
    """
    data = np.random.default_rng(100 + num_seeds)
    a, b = data.normal(0.5, 0.2, num_seeds), data.normal(0.4, 0.2, num_seeds)
    n_resamples = 10_000
    ours = paired_bootstrap(a, b, n_resamples, rng=np.random.default_rng(1))
    theirs = scipy_bootstrap(a, b, n_resamples, seed=2)
    resampled_sd = np.std(a - b, ddof=0) / np.sqrt(num_seeds)  # exact sd of the bootstrap mean
    q = 0.025
    density = np.exp(-1.959964 ** 2 / 2) / np.sqrt(2 * np.pi) / resampled_sd
    quantile_se = np.sqrt(q * (1 - q) / n_resamples) / density
    bound = 6 * np.sqrt(2) * quantile_se
    assert abs(ours.low - theirs.low) < bound
    assert abs(ours.high - theirs.high) < bound
    # The bound is meaningful: it is a small fraction of the interval's width.
    assert bound < 0.1 * (ours.high - ours.low)


def test_mean_and_sd_hand_cases():
    assert mean_and_sd([1.0, 3.0]) == pytest.approx((2.0, np.sqrt(2.0)))
    mean, sd = mean_and_sd([0.4])
    assert mean == 0.4 and np.isnan(sd)


# -- win_counts ------------------------------------------------------------------------------------------------

def loop_win_counts(values, tol):
    wins, winners = [0] * len(values), []
    for column in range(len(values[0])):
        top = max(row[column] for row in values)
        leaders = [m for m, row in enumerate(values) if row[column] >= top - tol]
        winners.append(leaders[0] if len(leaders) == 1 else None)
        if len(leaders) == 1:
            wins[leaders[0]] += 1
    return wins, winners


def test_win_counts_hand_case_like_table_iii():
    # rows: pg, energy, l1; columns: six replay families (Table IX PushCube), geometry a tie of energy and l1.
    values = [[23.3, 56.7, 25.0, 20.0, 22.2, 30.0],
              [70.0, 65.0, 55.0, 53.3, 80.0, 43.3],
              [53.3, 44.4, 43.3, 36.7, 51.1, 43.3]]
    result = win_counts(values)
    assert result.wins.tolist() == [0, 5, 0]
    assert result.ties == 1
    assert result.winners == [1, 1, 1, 1, 1, None]
    assert result.wins.dtype.kind == "i"


def test_win_counts_tolerance_and_single_method():
    assert win_counts([[0.5], [0.5 + 1e-12]]).winners == [None]
    assert win_counts([[0.5], [0.5 + 1e-3]]).winners == [1]
    assert win_counts([[0.5], [0.5 + 1e-3]], tol=1e-2).ties == 1
    alone = win_counts([[0.1, 0.0]])
    assert alone.wins.tolist() == [2] and alone.ties == 0


def test_win_counts_equals_a_plain_loop():
    data = np.random.default_rng(4)
    for _ in range(200):
        values = np.round(data.random((int(data.integers(1, 5)), int(data.integers(1, 8)))), 1)
        result = win_counts(values, tol=1e-9)
        wins, winners = loop_win_counts(values.tolist(), 1e-9)
        assert result.wins.tolist() == wins and result.winners == winners
        assert result.ties == winners.count(None)
        assert result.wins.sum() + result.ties == values.shape[1]


def test_win_counts_nan_column_is_named():
    with pytest.raises(ValueError, match="target column 1 has NaN for method row"):
        win_counts([[0.1, np.nan], [0.2, 0.3]])
    with pytest.raises(ValueError, match=r"target column 1 \('geometry'\) has NaN for method row\(s\) 0"):
        win_counts([[0.1, np.nan], [0.2, 0.3]], target_names=["nominal", "geometry"])
    with pytest.raises(ValueError, match="num_methods, num_targets"):
        win_counts([0.1, 0.2])


# -- spearman --------------------------------------------------------------------------------------------------

def test_spearman_hand_cases():
    assert spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    # x ranks 1, 2.5, 2.5, 4; y ranks 1, 2, 3, 4: r = 4.5 / sqrt(4.5 * 5)
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(4.5 / np.sqrt(4.5 * 5.0))
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3]))
    assert np.isnan(spearman([1, 2, 3], [5, 5, 5]))
    assert np.isnan(spearman([1], [2]))
    assert np.isnan(spearman([], []))
    with pytest.raises(ValueError, match="equal length"):
        spearman([1, 2], [1, 2, 3])


def plain_spearman(x, y) -> float:
    """The definition, by loops: average ranks (1 + the values below + half the other ties), then Pearson."""
    def ranks(values):
        return np.array([1 + sum(v < value for v in values) + (sum(v == value for v in values) - 1) / 2
                         for value in values])
    rank_x, rank_y = ranks(x), ranks(y)
    rank_x, rank_y = rank_x - rank_x.mean(), rank_y - rank_y.mean()
    return float((rank_x @ rank_y) / np.sqrt((rank_x @ rank_x) * (rank_y @ rank_y)))


def test_spearman_equals_the_definition():
    data = np.random.default_rng(8)
    for size in itertools.chain(range(2, 12), [40]):
        for _ in range(10):
            x = np.round(data.random(size), 1)  # ties on both sides
            y = np.round(x + data.normal(0, 0.3, size), 1)
            if np.ptp(x) == 0 or np.ptp(y) == 0:
                assert np.isnan(spearman(x, y))
            else:
                assert spearman(x, y) == pytest.approx(plain_spearman(x, y), abs=1e-12)


# -- selector_regret -------------------------------------------------------------------------------------------

def test_selector_regret_hand_cases():
    # Source success picks candidate 2 (0.9); the target's best is candidate 0 (0.8): regret 0.8 - 0.3.
    result = selector_regret([0.5, 0.1, 0.9], [0.8, 0.2, 0.3])
    assert result == SelectorRegret(pick=2, oracle=0, picked_value=0.3, oracle_value=0.8,
                                    regret=pytest.approx(0.5), selector_tied=False)
    perfect = selector_regret([0.1, 0.7], [0.0, 0.6])
    assert (perfect.pick, perfect.oracle, perfect.regret, perfect.selector_tied) == (1, 1, 0.0, False)


def test_selector_regret_breaks_ties_pessimistically():
    # Candidates 0, 2 and 3 share the top selector score; the tie goes to the lowest target among them (3).
    result = selector_regret([0.5, 0.2, 0.5, 0.5], [0.4, 0.9, 0.6, 0.1])
    assert (result.pick, result.oracle, result.selector_tied) == (3, 1, True)
    assert result.regret == pytest.approx(0.8)
    # A tie of the oracle with itself costs nothing.
    all_tied = selector_regret([1.0, 1.0], [0.3, 0.3])
    assert all_tied.regret == 0.0 and all_tied.selector_tied


def test_selector_regret_equals_a_plain_loop():
    data = np.random.default_rng(12)
    for _ in range(300):
        size = int(data.integers(1, 7))
        selector, target = np.round(data.random(size), 1), np.round(data.random(size), 1)
        top = max(selector)
        tied = [i for i in range(size) if selector[i] == top]
        pick = min(tied, key=lambda i: (target[i], i))
        result = selector_regret(selector, target)
        assert result.pick == pick and result.selector_tied == (len(tied) > 1)
        assert result.regret == pytest.approx(max(target) - target[pick]) and result.regret >= 0
        assert target[result.oracle] == max(target)


def test_selector_regret_errors():
    with pytest.raises(ValueError, match="target is NaN at candidate"):
        selector_regret([0.1, 0.2], [0.1, np.nan])
    with pytest.raises(ValueError, match="equal length"):
        selector_regret([0.1], [0.1, 0.2])
    with pytest.raises(ValueError, match="non-empty"):
        selector_regret([], [])
