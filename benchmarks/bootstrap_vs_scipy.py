"""pgsim's paired-seed bootstrap vs `scipy.stats.bootstrap(paired=True, method="percentile")` on the same data and
the same resample count (10,000), in one run: 5 seeds (the paper's grid) and 50. The two sides run in alternating
blocks of calls, and each side's best time counts. Prints both intervals, both times and the ratio (goal >= 10x).

A third side, "plain", is the simplest version: `rng.integers(0, n, (R, n))` resample indices and the deltas
summed column by column in a fixed order. It draws scipy's very resamples (its interval is scipy's), but one draw
per seed instead of one per resample: it is printed so the choice of the packed draws is measured every run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.stats

from pgsim.analysis.stats import paired_bootstrap

GOAL = 10.0


def scipy_paired(a, b, n_resamples: int, seed: int):
    return scipy.stats.bootstrap((a, b), statistic=lambda a, b, axis=-1: (a - b).mean(axis=axis), paired=True,
                                 vectorized=True, method="percentile", n_resamples=n_resamples,
                                 rng=np.random.default_rng(seed)).confidence_interval


def plain_paired(a, b, n_resamples: int, seed: int, confidence: float = 0.95) -> tuple[float, float]:
    """The simplest fixed-order paired bootstrap: one index draw per seed and resample."""
    delta = np.asarray(a, float) - np.asarray(b, float)
    indices = np.random.default_rng(seed).integers(0, delta.size, size=(n_resamples, delta.size))
    sums = np.zeros(n_resamples)
    for column in range(delta.size):
        sums += delta.take(indices[:, column])
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(sums / delta.size, [tail, 1.0 - tail])
    return float(low), float(high)


def best_of(functions, rounds: int, calls: int = 10) -> list[float]:
    """Best wall time of each function over `rounds` alternating blocks of `calls` calls, so machine noise hits
    both sides alike. Blocks rather than single calls alternate: each side is timed warm, as a caller running many
    bootstraps sees it (right after the other side frees its arrays, the first call pays fresh page faults)."""
    best = [float("inf")] * len(functions)
    for _ in range(rounds):
        for index, function in enumerate(functions):
            for _ in range(calls):
                started = time.perf_counter()
                function()
                best[index] = min(best[index], time.perf_counter() - started)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resamples", type=int, default=10_000)
    parser.add_argument("--rounds", type=int, default=5, help="alternating blocks of 10 calls per side")
    args = parser.parse_args()
    for num_seeds in (5, 50):
        data = np.random.default_rng(num_seeds)
        a, b = data.uniform(0.2, 0.9, num_seeds), data.uniform(0.0, 0.7, num_seeds)
        ours = paired_bootstrap(a, b, args.resamples, rng=np.random.default_rng(0))
        theirs = scipy_paired(a, b, args.resamples, seed=0)
        plain = plain_paired(a, b, args.resamples, seed=0)
        ours_s, scipy_s, plain_s = best_of([
            lambda: paired_bootstrap(a, b, args.resamples, rng=np.random.default_rng(0)),
            lambda: scipy_paired(a, b, args.resamples, seed=0),
            lambda: plain_paired(a, b, args.resamples, seed=0)], args.rounds)
        print(f"{num_seeds} seeds, {args.resamples:,} resamples: pgsim [{ours.low:+.4f}, {ours.high:+.4f}] in "
              f"{ours_s * 1e3:.2f} ms; scipy [{theirs.low:+.4f}, {theirs.high:+.4f}] in {scipy_s * 1e3:.2f} ms; "
              f"pgsim {scipy_s / ours_s:.1f}x faster (goal >= {GOAL:.0f}x); plain draws [{plain[0]:+.4f}, "
              f"{plain[1]:+.4f}] in {plain_s * 1e3:.2f} ms, {scipy_s / plain_s:.1f}x")


if __name__ == "__main__":
    main()
