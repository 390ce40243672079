"""Compare two methods on a metric over paired seeds: the one piece of statistics the verdict and the claims share.

`seed_metrics` reads, per train cell (task, method, budget, seed), the metrics a comparison can pair on: source,
shifted average and worst shift (seed_summary's numbers, from `variant_success`, on event or stable success) and
each replay family's rate. `paired_delta` aligns two {seed: value} maps on their shared seeds and runs the
paired-seed bootstrap (paper Sec. III) with its own `numpy.random.default_rng(seed)`, so a comparison does not
depend on which other comparisons ran. All values are percentages (0-100), deltas percentage points.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import duckdb
import numpy as np

from pgsim.analysis.stats import PairedBootstrap, pair_seeds, paired_bootstrap
from pgsim.errors import AnalysisError

RATES = {"success_once": "success", "stable_success": "stable_success"}
"""success criterion -> its per-variant rate column in `variant_success`"""

# seed_summary's SELECT (schema/views.py) over one per-variant rate: one row per train cell, means summed in
# variant order, so success_once gives seed_summary's numbers bit for bit.
SEEDS_SQL = """
SELECT task, method, budget, seed, study,
       100 * list_avg(list({rate} ORDER BY variant) FILTER (WHERE family = 'nominal')),
       100 * list_avg(list({rate} ORDER BY variant) FILTER (WHERE family = 'action_shift')),
       100 * min({rate}) FILTER (WHERE family = 'action_shift'),
       count({rate}) FILTER (WHERE family = 'action_shift')
FROM variant_success
WHERE ($study IS NULL OR study = $study) AND list_contains($methods, method)
GROUP BY study, task, method, cost, "lambda", dr, seed, budget, train_cell_id, run_id
ORDER BY task, method, budget, seed
"""

# Each replay family's rate per train cell (the mean over the family's variants).
FAMILY_SEEDS_SQL = """
SELECT task, method, budget, seed, study, family, 100 * avg({rate})
FROM variant_success
WHERE ($study IS NULL OR study = $study) AND list_contains($methods, method)
GROUP BY study, task, method, budget, seed, family
"""


@dataclass(frozen=True)
class SeedValues:
    """One train cell's metrics (%): None where the store has no episodes of what they need."""
    source: float | None
    shift: float | None
    worst: float | None
    shift_variants: int
    families: Mapping[str, float] = field(default_factory=dict)
    """replay family -> its rate over the family's variants"""


Key = tuple[str, str, int]  # (task, method, budget)


@dataclass(frozen=True)
class SeedMetrics:
    values: dict[Key, dict[int, SeedValues]]
    studies: dict[tuple[str, str, int, int], list[str]]
    """(task, method, budget, seed) -> the studies whose train cells gave it (more than one: ambiguous)"""

    def ambiguous(self) -> list[tuple[str, str, int, int]]:
        return sorted(key for key, names in self.studies.items() if len(names) > 1)

    def series(self, key: Key, metric: str) -> dict[int, float]:
        """{seed: value} of one metric: 'source', 'shift', 'worst' or 'family:<name>'."""
        out = {}
        for seed, values in self.values.get(key, {}).items():
            value = values.families.get(metric[7:]) if metric.startswith("family:") else getattr(values, metric)
            if value is not None:
                out[seed] = value
        return out


def seed_metrics(con: duckdb.DuckDBPyConnection, methods: Iterable[str], *, study: str | None = None,
                 success: str = "success_once", families: bool = False) -> SeedMetrics:
    """Per train cell of `methods` (in `study`, or every study), its SeedValues on `success` (RATES)."""
    if success not in RATES:
        raise AnalysisError(f"success criterion {success!r}: expected {' or '.join(RATES)}")
    params = {"study": study, "methods": sorted(set(methods))}
    rate = RATES[success]
    per_family: dict[tuple, dict[str, float]] = {}
    if families:
        for task, name, budget, seed, study_name, family, value in con.execute(
                FAMILY_SEEDS_SQL.format(rate=rate), params).fetchall():
            if value is not None:
                per_family.setdefault((task, name, budget, seed, study_name), {})[family] = value
    values: dict[Key, dict[int, SeedValues]] = {}
    studies: dict[tuple[str, str, int, int], list[str]] = {}
    for task, name, budget, seed, study_name, source, shift, worst, variants in con.execute(
            SEEDS_SQL.format(rate=rate), params).fetchall():
        values.setdefault((task, name, budget), {})[seed] = SeedValues(
            source, shift, worst, variants, per_family.get((task, name, budget, seed, study_name), {}))
        studies.setdefault((task, name, budget, seed), []).append(study_name)
    return SeedMetrics(values, studies)


@dataclass(frozen=True)
class PairedDelta:
    """a minus b on one metric, paired on the seeds both have."""
    seeds: tuple[int, ...]
    a_mean: float | None
    """a's mean over the shared seeds (%)"""
    b_mean: float | None
    delta: PairedBootstrap | None
    """a - b (pp), its CI and P(delta > 0); None without a shared seed"""
    unpaired: tuple[int, ...] = ()

    @property
    def decidable(self) -> bool:
        """A paired CI needs at least 2 shared seeds."""
        return self.delta is not None and len(self.seeds) >= 2

    def note(self) -> str:
        if not self.seeds:
            return "no shared seed"
        if len(self.seeds) < 2:
            return f"1 shared seed ({self.seeds[0]}); a paired CI needs >= 2"
        return ""


def paired_delta(a: Mapping[int, float], b: Mapping[int, float], *, seed: int = 0, n_resamples: int = 10_000,
                 confidence: float = 0.95) -> PairedDelta:
    pairs = pair_seeds(a, b)
    if not pairs.seeds:
        return PairedDelta((), None, None, None, pairs.unpaired)
    result = paired_bootstrap(pairs.a, pairs.b, n_resamples, confidence, rng=np.random.default_rng(seed))
    return PairedDelta(pairs.seeds, float(np.mean(pairs.a)), float(np.mean(pairs.b)), result, pairs.unpaired)


def interval_text(result: PairedBootstrap) -> str:
    return f"{result.mean_delta:+.1f} [{result.low:+.1f}, {result.high:+.1f}]"
