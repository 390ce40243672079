"""The audit's selectors, regret, paired-seed bootstrap and scorer metrics (analysis/selection.py), hand-checked."""

from __future__ import annotations

import numpy as np
import pytest

from pgsim.analysis.selection import (
    bootstrap_selection,
    combined_score,
    exploit_auc,
    first_best,
    normalized_cost,
    resample_means,
    scorer_ablation,
    select,
    top_k_precision,
)


def test_normalized_cost_is_min_max_and_zero_when_flat():
    assert normalized_cost(np.array([1.0, 2.0, 1.2])).tolist() == pytest.approx([0.0, 1.0, 0.2])
    assert normalized_cost(np.array([3.0, 3.0])).tolist() == [0.0, 0.0]
    # combined = source - alpha * normalized cost
    assert combined_score([0.5, 0.7, 0.6], [1.0, 2.0, 1.2], 0.2).tolist() == pytest.approx([0.5, 0.5, 0.56])


def test_ties_go_to_the_first_in_order_and_are_reported():
    index, tied = first_best(np.array([0.2, 0.7, 0.7]))
    assert (int(index), bool(tied)) == (1, True)
    index, tied = first_best(np.array([3.0, 1.0, 2.0]), lowest=True)
    assert (int(index), bool(tied)) == (1, False)


def test_select_known_picks_and_regrets():
    # source picks 1 (0.7), combined (alpha 0.2) picks 2 (0.6 - 0.2 * 0.2 = 0.56), cost-only picks 0 (cost 1.0)
    source, costs, target = [0.5, 0.7, 0.6], [1.0, 2.0, 1.2], [0.3, 0.1, 0.2]
    chosen = select(source, costs, target, alpha=0.2)
    assert chosen.picks == {"source": 1, "combined": 2, "visual": 0}
    assert chosen.oracle == 0 and chosen.oracle_value == pytest.approx(30.0)
    assert chosen.regrets == pytest.approx({"source": 20.0, "combined": 10.0, "visual": 0.0})
    assert not any(chosen.tied.values())
    # at alpha 0.05 the cost barely moves the score: combined agrees with source-only
    assert select(source, costs, target, alpha=0.05).picks["combined"] == 1


def test_select_refuses_a_candidate_without_a_cost():
    with pytest.raises(ValueError, match="costs is NaN for candidate"):
        select([0.5, 0.6], [1.0, np.nan], [0.1, 0.2], alpha=0.05)


def test_resample_means_sum_seeds_in_order():
    values = np.array([[1.0, 2.0, 4.0], [0.0, 0.0, 3.0]])
    draws = np.array([[0, 0, 0], [2, 1, 2], [0, 1, 2]])
    assert resample_means(values, draws) == pytest.approx(np.array([[1.0, 10 / 3, 7 / 3], [0.0, 2.0, 1.0]]))


def _naive_bootstrap(source, costs, target, alpha, n, seed):
    """One resample at a time with select(): the definition the vectorized bootstrap must equal."""
    draws = np.random.default_rng(seed).integers(0, source.shape[1], size=(n, source.shape[1]))
    deltas, src_zero, comb_zero = [], 0, 0
    for row in draws:
        chosen = select(source[:, row].mean(axis=1), costs[:, row].mean(axis=1), target[:, row].mean(axis=1), alpha)
        deltas.append(chosen.regrets["source"] - chosen.regrets["combined"])
        src_zero += chosen.regrets["source"] == 0
        comb_zero += chosen.regrets["combined"] == 0
    return np.array(deltas), src_zero / n, comb_zero / n


def test_bootstrap_equals_a_resample_by_resample_loop():
    rng = np.random.default_rng(7)
    source = rng.integers(0, 11, size=(4, 5)) / 10
    costs = rng.uniform(0.5, 2.0, size=(4, 5))
    target = rng.integers(0, 11, size=(4, 5)) / 10
    result = bootstrap_selection(source, costs, target, 0.3, 500, rng=np.random.default_rng(3))
    deltas, p_src, p_comb = _naive_bootstrap(source, costs, target, 0.3, 500, 3)
    assert result.deltas == pytest.approx(deltas, abs=1e-9)
    assert (result.p_source_oracle, result.p_combined_oracle) == pytest.approx((p_src, p_comb))
    assert result.p_combined_better == pytest.approx(np.mean(deltas > 1e-7))
    assert result.delta_mean == pytest.approx(deltas.mean())
    assert (result.low, result.high) == pytest.approx(tuple(np.quantile(deltas, [0.025, 0.975])))
    assert len(set(result.deltas.round(9))) > 1  # the resamples do differ: the comparison above is not vacuous


@pytest.mark.parametrize("seeds", [1, 3])
def test_bootstrap_of_one_seed_or_identical_seeds_is_the_sample(seeds):
    # every resample has the sample's means: source regret 20, combined 10 on every draw
    source = np.repeat([[0.5], [0.7], [0.6]], seeds, axis=1)
    costs = np.repeat([[1.0], [2.0], [1.2]], seeds, axis=1)
    target = np.repeat([[0.3], [0.1], [0.2]], seeds, axis=1)
    result = bootstrap_selection(source, costs, target, 0.2, 200, rng=np.random.default_rng(0))
    assert (result.p_source_oracle, result.p_combined_oracle, result.p_combined_better) == (0.0, 0.0, 1.0)
    assert (result.delta_mean, result.low, result.high) == pytest.approx((10.0, 10.0, 10.0))


def test_bootstrap_of_two_seeds_reaches_each_draw_about_as_often_as_it_should():
    # seed 0: method 0 is better on source and target; seed 1: method 1. Draws (0,0) and (1,1) (a quarter each):
    # source-only picks the oracle. (0,1) and (1,0) (half): source ties, the first (method 0) is taken, but the
    # target means are 0.3 vs 0.4: regret 10 pp.
    source = np.array([[1.0, 0.0], [0.0, 1.0]])
    target = np.array([[0.6, 0.0], [0.0, 0.8]])
    costs = np.array([[1.0, 1.0], [1.0, 1.0]])
    result = bootstrap_selection(source, costs, target, 0.05, 4000, rng=np.random.default_rng(1))
    assert result.p_source_oracle == pytest.approx(0.5, abs=0.03)
    assert result.p_combined_oracle == result.p_source_oracle  # equal costs: combined is source-only
    assert sorted(set(np.round(result.deltas, 6))) == [0.0]


def test_auc_counts_ties_as_half():
    # pairs (3,1) (3,2) (2,1) win, (2,2) ties: 3.5 / 4
    assert exploit_auc([3.0, 2.0], [1.0, 2.0]) == pytest.approx(0.875)
    assert exploit_auc([1.0], [1.0, 1.0]) == pytest.approx(0.5)
    assert exploit_auc([0.0], [1.0]) == 0.0
    assert np.isnan(exploit_auc([], [1.0]))


def test_top_k_precision_is_tie_aware():
    # the top 2 of [5, 4, 4, 4, 1]: 5 (not an exploit), then one of the three 4s (one of them an exploit): 1/6
    costs = np.array([5.0, 4.0, 4.0, 4.0, 1.0])
    exploit = np.array([False, True, False, False, True])
    assert top_k_precision(costs, exploit, k=2) == pytest.approx(1 / 6)
    assert top_k_precision(costs, exploit, k=1) == 0.0
    assert top_k_precision(costs, exploit, k=4) == pytest.approx(1 / 4)
    # fewer clips than k: k is their number
    assert top_k_precision(np.array([1.0, 2.0, 3.0]), np.array([True, False, False]), k=10) == pytest.approx(1 / 3)
    # all tied: the expected share is the base rate
    assert top_k_precision(np.ones(20), np.arange(20) < 5, k=10) == pytest.approx(0.25)


def test_scorer_ablation_row():
    result = scorer_ablation([3.0, 2.0, 1.0, 2.0], [True, True, False, False], k=10)
    assert (result.clips, result.exploit_clips, result.k) == (4, 2, 4)
    assert (result.exploit_cost, result.other_cost, result.auc) == pytest.approx((2.5, 1.5, 0.875))
    assert result.top_k == pytest.approx(0.5)
    none = scorer_ablation([1.0, 2.0], [False, False])
    assert none.exploit_clips == 0 and np.isnan(none.exploit_cost) and np.isnan(none.auc)
