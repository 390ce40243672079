"""Compare two methods on a metric over paired seeds: the one piece of statistics the verdict and the claims share.

`seed_metrics` reads, per train cell (task, method, budget, seed), the metrics a comparison can pair on: source,
shifted average and worst shift (seed_summary's numbers, from `variant_success`, on event or stable success) and
each replay family's rate. `paired_delta` aligns two {seed: value} maps on their shared seeds and runs the
paired-seed bootstrap (paper Sec. III) with its own `numpy.random.default_rng(seed)`, so a comparison does not
depend on which other comparisons ran. All values are percentages (0-100), deltas percentage points.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import duckdb
import numpy as np

from pgsim.analysis.stats import PairedBootstrap, pair_seeds, paired_bootstrap
from pgsim.errors import AnalysisError

RATES = {"success_once": "success", "stable_success": "stable_success"}
"""success criterion -> its per-variant rate column in `variant_success`"""

# Per train cell and replay family, over one per-variant rate: the family's mean (summed in variant order, so
# success_once gives seed_summary's source and shift_avg bit for bit: schema/views.py), its worst variant, how
# many variants and episodes. One row per study that records the cells.
FAMILY_SEEDS_SQL = """
SELECT task, method, budget, seed, study, train_cell_id, run_id, family,
       100 * list_avg(list({rate} ORDER BY variant)), 100 * min({rate}), count({rate}), sum(episodes)
FROM variant_success
WHERE ($study IS NULL OR study = $study) AND ($studies IS NULL OR list_contains($studies, study))
      AND list_contains($methods, method)
GROUP BY study, task, method, budget, seed, train_cell_id, run_id, family
ORDER BY task, method, budget, seed, train_cell_id, family, study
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
SeedKey = tuple[str, str, int, int]  # (task, method, budget, seed)


@dataclass(frozen=True)
class SeedCell:
    """One train cell's metrics: the run it is a segment of, and the studies that record it."""
    train_cell_id: str
    run_id: str | None
    values: SeedValues
    studies: tuple[str, ...]


@dataclass(frozen=True)
class SeedMetrics:
    cells: dict[SeedKey, tuple[SeedCell, ...]]
    """(task, method, budget, seed) -> its train cells (more than one: pairing on the seed is ambiguous). A cell
    that several studies record is one cell here, whichever studies' rows the connection shows."""

    @functools.cached_property
    def values(self) -> dict[Key, dict[int, SeedValues]]:
        """(task, method, budget) -> {seed: SeedValues} (of the first train cell where there are several); built
        once, since `series` reads it for every check."""
        out: dict[Key, dict[int, SeedValues]] = {}
        for (task, method, budget, seed), cells in sorted(self.cells.items()):
            out.setdefault((task, method, budget), {})[seed] = cells[0].values
        return out

    @property
    def studies(self) -> dict[SeedKey, list[str]]:
        """(task, method, budget, seed) -> the studies whose train cells gave it."""
        return {key: sorted({name for cell in cells for name in cell.studies}) for key, cells in self.cells.items()}

    def ambiguous(self) -> list[SeedKey]:
        return sorted(key for key, cells in self.cells.items() if len(cells) > 1)

    def restricted(self, keep: Callable[[str | None], bool]) -> SeedMetrics:
        """The train cells of the runs `keep(run_id)` accepts (one setting's, analysis/settings.py)."""
        cells = {key: kept for key, found in self.cells.items()
                 if (kept := tuple(cell for cell in found if keep(cell.run_id)))}
        return SeedMetrics(cells)

    def series(self, key: Key, metric: str) -> dict[int, float]:
        """{seed: value} of one metric: 'source', 'shift', 'worst' or 'family:<name>'."""
        out = {}
        for seed, values in self.values.get(key, {}).items():
            value = values.families.get(metric[7:]) if metric.startswith("family:") else getattr(values, metric)
            if value is not None:
                out[seed] = value
        return out


def seed_metrics(con: duckdb.DuckDBPyConnection, methods: Iterable[str], *, study: str | None = None,
                 success: str = "success_once", families: bool = False,
                 studies: Sequence[str] | None = None) -> SeedMetrics:
    """Per train cell of `methods` (in `study`, or every study), its SeedValues on `success` (RATES): source is
    the nominal family's rate, shift and worst the action_shift family's mean and lowest variant. A train cell
    that several studies record is one cell; where their replays of a family differ (another study replayed it
    with more episodes, or audited it), the family is read from the replay with the most episodes (then the first
    study by name). `studies`: only the rows those studies record (the studies of one replay setting)."""
    if success not in RATES:
        raise AnalysisError(f"success criterion {success!r}: expected {' or '.join(RATES)}")
    params = {"study": study, "studies": None if studies is None else list(studies),
              "methods": sorted(set(methods))}
    found: dict[SeedKey, dict[str, tuple[str | None, dict[str, tuple], list[str]]]] = {}
    for task, name, budget, seed, study_name, train_cell, run_id, family, mean, worst, variants, episodes in \
            con.execute(FAMILY_SEEDS_SQL.format(rate=RATES[success]), params).fetchall():
        cells = found.setdefault((task, name, budget, seed), {})
        _run, by_family, studies = cells.setdefault(train_cell, (run_id, {}, []))
        if study_name not in studies:
            studies.append(study_name)
        known = by_family.get(family)
        if known is None or episodes > known[3]:
            by_family[family] = (mean, worst, variants, episodes)
    out: dict[SeedKey, tuple[SeedCell, ...]] = {}
    for key, cells in found.items():
        seeds = []
        for train_cell, (run_id, by_family, studies) in cells.items():
            nominal, shift = by_family.get("nominal"), by_family.get("action_shift")
            values = SeedValues(None if nominal is None else nominal[0], None if shift is None else shift[0],
                                None if shift is None else shift[1], 0 if shift is None else shift[2],
                                {f: v[0] for f, v in by_family.items() if v[0] is not None} if families else {})
            seeds.append(SeedCell(train_cell, run_id, values, tuple(studies)))
        out[key] = tuple(seeds)
    return SeedMetrics(out)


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
