"""1,000 no-op cells through pgsim's scheduler + SQLite ledger on a two-node Ray cluster on loopback (head + worker,
one CPU each, `ray start` processes: tests/ray_nodes.py) and on the local mode (`RayExecutor` without an address
starts its private 2-CPU cluster), side by side in one run. Prints cells/s of both and their ratio.

Each side runs in its own driver process (one `ray.init` per process), timed from the first submit to the last
ledger write, so neither pays the other's cluster start. Both have two CPUs in all; the cluster side also pays
what a real cluster costs: the GCS and a second raylet are other processes, and half the cells run on a node
that is not the driver's.

    .venv/bin/python benchmarks/noop_cells_cluster.py [--cells 1000] [--rounds 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"


def run_side(cells: int, address: str | None, sleep_s: float) -> dict:
    """In this process: connect (or start the local cluster), run the no-op cells, return the timing."""
    from pgsim.orchestrator.driver import run_cells
    from pgsim.orchestrator.executors import RayExecutor
    from pgsim.orchestrator.ledger import Ledger, sqlite_url
    from pgsim.schema.cells import noop_cell
    from pgsim.schema.spec import Resources
    from pgsim.store.files import Store

    with tempfile.TemporaryDirectory() as folder:
        store = Store(os.path.join(folder, "store"))
        ledger = Ledger(sqlite_url(os.path.join(folder, "store", "ledger.sqlite")))
        executor = RayExecutor(store.paths.root, address=address, num_cpus=2)
        nodes = len([node for node in executor.ray.nodes() if node["Alive"]])
        grid = [noop_cell(i, sleep_s=sleep_s, study="bench") for i in range(cells)]
        started = time.perf_counter()
        summary = run_cells(grid, store, ledger, executor, Resources().by_kind())
        wall_s = time.perf_counter() - started
        assert summary.done == cells and ledger.counts() == {"done": cells}, (summary, ledger.counts())
        pids = Counter(store.attempts(cell.cell_id)[-1]["pid"] for cell in grid)  # which worker ran each cell
        by_raylet = Counter()
        for pid, count in pids.items():  # now, while this driver's workers are still alive
            by_raylet[raylet_of(pid)] += count
        executor.close()
    return {"cells": cells, "wall_s": wall_s, "cells_per_s": cells / wall_s, "nodes": nodes, "workers": len(pids),
            "cells_by_raylet": {str(pid): count for pid, count in by_raylet.items()}}


def raylet_of(pid: int) -> int | None:
    """The raylet that started worker `pid` (its node), or None if the worker is gone."""
    import psutil

    try:
        return next((parent.pid for parent in psutil.Process(pid).parents() if parent.name() == "raylet"), None)
    except psutil.Error:
        return None


def measure(cells: int, address: str | None, sleep_s: float) -> dict:
    """One side in a fresh driver process. Both sides start inside the cluster's loopback-only network namespace
    (the calling thread is in it), so they see the same network."""
    command = [sys.executable, __file__, "--side", "--cells", str(cells), "--sleep-s", str(sleep_s)]
    command += ["--address", address] if address else []
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    out = subprocess.run(command, capture_output=True, text=True, timeout=900, env=env)
    if out.returncode != 0:
        raise SystemExit(f"the {'cluster' if address else 'local'} side failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cells", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=1, help="local and cluster sides, alternately, this often")
    parser.add_argument("--sleep-s", type=float, default=0.0,
                        help="each cell sleeps this long (0: no-op; Ray then runs them all on one worker)")
    parser.add_argument("--side", action="store_true", help=argparse.SUPPRESS)  # internal: run one side here
    parser.add_argument("--address", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.side:
        print(json.dumps(run_side(args.cells, args.address, args.sleep_s)))
        return

    sys.path.insert(0, str(TESTS))
    from ray_nodes import ray_nodes

    local, cluster = [], []
    started = time.perf_counter()
    with ray_nodes(num_workers=1) as nodes:
        print(f"two-node loopback cluster up in {time.perf_counter() - started:.1f} s at {nodes.address}")
        for _ in range(args.rounds):
            local.append(measure(args.cells, None, args.sleep_s))
            cluster.append(measure(args.cells, nodes.address, args.sleep_s))
            cluster[-1]["on_worker_node"] = cluster[-1]["cells_by_raylet"].get(str(nodes.worker_raylet_pid()), 0)
    for name, results in (("local mode (1 node, 2 CPUs)", local), ("2-node loopback cluster (2 x 1 CPU)", cluster)):
        rates = ", ".join(f"{result['cells_per_s']:.1f}" for result in results)
        where = "" if "on_worker_node" not in results[-1] else \
            f", {results[-1]['on_worker_node']} cells on the worker node"
        print(f"{name:36s} {args.cells} cells (sleep {args.sleep_s:g} s): {rates} cells/s ({results[-1]['nodes']} "
              f"node(s); last round {results[-1]['wall_s']:.1f} s on {results[-1]['workers']} worker(s){where})")
    local_rate = sum(r["cells_per_s"] for r in local) / len(local)
    cluster_rate = sum(r["cells_per_s"] for r in cluster) / len(cluster)
    print(f"ratio cluster / local throughput: {cluster_rate / local_rate:.2f}x")


if __name__ == "__main__":
    main()
