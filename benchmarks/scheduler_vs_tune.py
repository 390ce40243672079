"""1,000 no-op cells through pgsim's Ray scheduler + SQLite ledger, and the same 1,000-point grid through Ray Tune
(`tune.grid_search`, no-op trainable), in one run on the same local 2-CPU Ray cluster. Prints cells/s and the ratio.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import ray
from ray import tune

from pgsim.orchestrator.driver import run_cells
from pgsim.orchestrator.executors import RayExecutor, start_local_ray
from pgsim.orchestrator.ledger import Ledger, sqlite_url
from pgsim.schema.cells import noop_cell
from pgsim.schema.spec import Resources
from pgsim.store.files import Store


def noop_trainable(config):
    return {"score": config["x"]}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cells", type=int, default=1000)
    parser.add_argument("--tune-budget-s", type=float, default=300.0,
                        help="stop Tune after this long and rate it on the trials it finished")
    args = parser.parse_args()
    os.environ.setdefault("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", "1")
    start_local_ray(num_cpus=2)  # the cluster `pgsim run` starts; Tune runs on the same one
    with tempfile.TemporaryDirectory() as folder:
        store = Store(os.path.join(folder, "store"))
        ledger = Ledger(sqlite_url(os.path.join(folder, "store", "ledger.sqlite")))
        cells = [noop_cell(i, study="bench") for i in range(args.cells)]
        started = time.perf_counter()
        summary = run_cells(cells, store, ledger, RayExecutor(store.paths.root), Resources().by_kind())
        pgsim_s = time.perf_counter() - started
        assert summary.done == args.cells and ledger.counts() == {"done": args.cells}

        started = time.perf_counter()
        tuner = tune.Tuner(noop_trainable, param_space={"x": tune.grid_search(list(range(args.cells)))},
                           tune_config=tune.TuneConfig(time_budget_s=args.tune_budget_s),
                           run_config=tune.RunConfig(storage_path=os.path.join(folder, "tune"), verbose=0))
        results = tuner.fit()
        tune_s = time.perf_counter() - started
        tune_done = sum(1 for result in results if result.metrics and "score" in result.metrics)
        assert not results.errors
    ray.shutdown()
    print(f"pgsim scheduler + ledger: {args.cells} no-op cells in {pgsim_s:.1f} s = {args.cells / pgsim_s:.1f} cells/s")
    tune_rate = tune_done / tune_s
    note = "" if tune_done == args.cells else f" (stopped at its {args.tune_budget_s:.0f} s budget)"
    print(f"Ray Tune grid_search:     {tune_done} of {args.cells} no-op trials in {tune_s:.1f} s = "
          f"{tune_rate:.1f} trials/s{note}")
    print(f"ratio pgsim / Tune throughput: {(args.cells / pgsim_s) / tune_rate:.1f}x (goal: >= 1.0)")


if __name__ == "__main__":
    main()
