"""`pgsim plan` on the paper's five studies (goal < 2 s): the CLI in a subprocess (interpreter start and imports
included) and the planning function in-process, with no store and against a store that holds paper-131k's 1,575
manifests and a synthetic store's train_log and episodes parts (its listing and rate sampling included). Prints
the median of several rounds of each and the ratio to the goal.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pgsim.orchestrator.estimate import estimate_studies
from pgsim.orchestrator.service import read_store
from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.store.files import Store
from pgsim.store.synthetic import write_synthetic_store

DAGS = Path(__file__).resolve().parents[1] / "dags"
SPECS = [DAGS / f"{name}.yaml" for name in ("paper-131k", "budget-262k", "selection-65k", "energy-sweep",
                                            "dr-tuning")]
GOAL_S = 2.0


def plan_in_process(store: str | None) -> float:
    """Load the specs, read the store, plan: what the command does after its imports."""
    started = time.perf_counter()
    specs = [load_spec(path) for path in SPECS]
    state = read_store(store, [spec.study for spec in specs]) if store else None
    estimate_studies(specs, state.committed if state else set(), state.train_rates if state else None,
                 state.replay_rates if state else None)
    return time.perf_counter() - started


def plan_cli(store: str | None) -> float:
    command = [sys.executable, "-m", "pgsim.orchestrator", "plan", *map(str, SPECS)]
    command += ["--store", store] if store else []
    started = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True)
    return time.perf_counter() - started


def populated_store(folder: str) -> str:
    """A store with synthetic parts (3 tasks x 9 methods x 5 seeds) and a manifest for every paper-131k cell."""
    write_synthetic_store(folder)
    store = Store(folder)
    for cell in expand_cells(load_spec(SPECS[0])):
        store.write_manifest(Manifest(cell_id=cell.cell_id, kind=cell.kind))
    return folder


def report(label: str, times: list[float]) -> None:
    median = statistics.median(times)
    print(f"{label}: median {median:.3f} s over {len(times)} rounds (min {min(times):.3f}, max {max(times):.3f}); "
          f"goal < {GOAL_S:.0f} s: {median / GOAL_S:.2f} of the goal ({GOAL_S / median:.1f}x headroom)")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        store = populated_store(folder)
        plan_cli(None)  # warm the file cache once, as a user's second invocation would find it
        for label, store_dir in (("no store", None), ("populated store", store)):
            # rounds alternate the two ways, so a load spike on this shared machine hits both alike
            cli, in_process = [], []
            for _ in range(args.rounds):
                cli.append(plan_cli(store_dir))
                in_process.append(plan_in_process(store_dir))
            report(f"pgsim plan, 5 paper studies, {label}, CLI subprocess", cli)
            report(f"pgsim plan, 5 paper studies, {label}, in-process (specs + store + plan)", in_process)


if __name__ == "__main__":
    main()
