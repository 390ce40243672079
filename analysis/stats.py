"""Statistics as small pure functions (numpy only; no I/O, no plotting). Every random function takes an explicit
`numpy.random.Generator`, so a seed makes results reproducible.

Shapes: per-seed arrays are (num_seeds,); a and b of a paired comparison are aligned by seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PairedBootstrap:
    mean_delta: float
    """mean over seeds of a - b"""
    low: float
    high: float
    """percentile confidence interval of the mean delta"""
    prob_positive: float
    """share of resamples whose mean delta is > 0"""


def paired_bootstrap(a, b, n_resamples: int = 10_000, confidence: float = 0.95, *,
                     rng: np.random.Generator) -> PairedBootstrap:
    """Paired-seed bootstrap (paper Sec. III): resample the seeds with replacement, take the mean per-seed delta.

    a, b: shape (num_seeds,), the same seeds in the same order. Returns the mean delta, its percentile interval at
    `confidence`, and P(delta > 0) over resamples.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired_bootstrap needs two 1-D arrays of equal length, got {a.shape} and {b.shape}")
    delta = a - b
    indices = rng.integers(0, delta.size, size=(n_resamples, delta.size))
    means = delta[indices].mean(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return PairedBootstrap(float(delta.mean()), float(low), float(high), float((means > 0).mean()))


def mean_and_sd(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1) across seeds; sd is nan for a single seed."""
    values = np.asarray(values, dtype=np.float64)
    sd = float(values.std(ddof=1)) if values.size > 1 else float("nan")
    return float(values.mean()), sd
