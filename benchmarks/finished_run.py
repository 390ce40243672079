"""`pgsim run` of a study whose cells are all done, with and without the cluster start it no longer needs, side by
side in one run of this script (goal: ratio <= 0.3).

A resume or an idempotent resubmit of a finished study has nothing to run. The driver now starts or joins a Ray
cluster only once the ledger shows cells left (orchestrator/executors.py, RayExecutor), so such a run reads the
ledger and stops. The "cluster first" side is the same driver handed an executor already on its own local cluster,
as every run used to start one before it read the ledger. Each side runs `--repeat` times, alternating, each in a
fresh Python process (a Ray cluster belongs to one process); the ratio is of the median wall times.

    .venv/bin/python benchmarks/finished_run.py          # ~1 min on two cores
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import tiny_spec  # noqa: E402  (tests/conftest.py: the tiny toy study the tests run)

SPEC = tiny_spec("finished", methods=["vanilla", "pg"], budgets=[512], replay={"families": ["nominal"]})

# Both sides: the study read from the store, the driver over the ledger, every cell found done.
SIDE = """\
import sys
from pgsim.orchestrator import service
from pgsim.orchestrator.driver import run_cells
from pgsim.orchestrator.executors import RayExecutor

store = service.checked_store(sys.argv[1], must_exist=True, writable=True)
ledger = service.open_ledger(store, None)
study = service.recorded_spec(store, ledger, "finished")
executor = RayExecutor(store.paths.root)
if sys.argv[2] == "cluster-first":
    executor.check_resources({})  # starts the local cluster, as every run did before reading the ledger
try:
    summary = run_cells(study.cells, store, ledger, executor, study.spec.resources.by_kind())
finally:
    executor.close()
assert summary.skipped == summary.total and summary.done == 0, summary
"""


def timed(code: Path, store: Path, side: str) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, str(code), str(store), side], check=True, capture_output=True, text=True,
                   timeout=300)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        (root / "spec.yaml").write_text(SPEC)
        (root / "side.py").write_text(SIDE)
        store = root / "store"
        subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(root / "spec.yaml"), "--store",
                        str(store), "--executor", "inprocess", "--no-progress"], check=True, capture_output=True)
        times: dict[str, list[float]] = {"cluster-first": [], "ledger-first": []}
        for _ in range(args.repeat):
            for side in times:
                times[side].append(timed(root / "side.py", store, side))
    old, new = (statistics.median(times[side]) for side in ("cluster-first", "ledger-first"))
    for side, values in times.items():
        print(f"{side:>13}: " + ", ".join(f"{value:.1f} s" for value in values))
    print(f"a finished study's run: {new:.1f} s ledger first vs {old:.1f} s cluster first: ratio {new / old:.2f} "
          "(goal <= 0.3)")


if __name__ == "__main__":
    main()
