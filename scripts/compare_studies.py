"""Table VII of two studies side by side, per method, with the paired-seed bootstrap CI of each difference.

    .venv/bin/python scripts/compare_studies.py STORE_A STUDY_A STORE_B STUDY_B [--metric success_once]

Source (nominal), shift average (the action_shift variants' mean) and worst shift, % over seeds, for every
(task, method) both studies have; B - A per seed, resampled as `pgsim verdict` does (analysis/stats.py). Used for
the lean stepper's check at scale (dags/stepper-*.yaml): the same grid stepped two ways.
"""

from __future__ import annotations

import argparse

import pgsim  # noqa: F401 - the kernel pins first

# isort: split

import duckdb
import numpy as np

from pgsim.analysis.stats import mean_and_sd, pair_seeds, paired_bootstrap

SQL = """
with cells as (select cell_id from read_parquet('{store}/study_cells/**/*.parquet', hive_partitioning=true)
               where study = '{study}'),
     rows as (select e.* from read_parquet('{store}/episodes/**/*.parquet', hive_partitioning=true,
                                           union_by_name=true) e join cells using (cell_id)),
     variants as (select task, method, seed, family, variant, avg({metric}::double) * 100 as success
                  from rows group by all)
select task, method, seed,
       avg(success) filter (where family = 'nominal') as source,
       avg(success) filter (where family = 'action_shift') as shift,
       min(success) filter (where family = 'action_shift') as worst
from variants group by all order by all
"""


def per_seed(store: str, study: str, metric: str) -> dict[tuple[str, str], dict[str, dict[int, float]]]:
    out: dict[tuple[str, str], dict[str, dict[int, float]]] = {}
    for task, method, seed, source, shift, worst in duckdb.sql(SQL.format(store=store, study=study,
                                                                             metric=metric)).fetchall():
        columns = out.setdefault((task, method), {"source": {}, "shift": {}, "worst": {}})
        for name, value in (("source", source), ("shift", shift), ("worst", worst)):
            columns[name][seed] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("store_a")
    parser.add_argument("study_a")
    parser.add_argument("store_b")
    parser.add_argument("study_b")
    parser.add_argument("--metric", default="success_once")
    args = parser.parse_args()
    a = per_seed(args.store_a, args.study_a, args.metric)
    b = per_seed(args.store_b, args.study_b, args.metric)
    print(f"| Task | Method | Seeds | {args.study_a}: source / shift avg. / worst | "
          f"{args.study_b}: source / shift avg. "
          "/ worst | B - A source | B - A shift avg. | B - A worst |")
    print("|---|---|---|---|---|---|---|---|")
    for key in sorted(set(a) & set(b)):
        cells, deltas = [], []
        for side in (a[key], b[key]):
            cells.append(" / ".join("{:.1f} ± {:.1f}".format(*mean_and_sd(list(side[name].values())))
                                    for name in ("source", "shift", "worst")))
        for name in ("source", "shift", "worst"):
            pairs = pair_seeds(a[key][name], b[key][name])
            result = paired_bootstrap(np.array(pairs.b), np.array(pairs.a), rng=np.random.default_rng(0))
            deltas.append(f"{result.mean_delta:+.1f} [{result.low:+.1f}, {result.high:+.1f}]")
        seeds = ",".join(str(seed) for seed in sorted(a[key]["source"]))
        print(f"| {key[0]} | {key[1]} | {seeds} | {cells[0]} | {cells[1]} | {' | '.join(deltas)} |")


if __name__ == "__main__":
    main()
