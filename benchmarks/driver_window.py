"""The driver's depth-first window (orchestrator/driver.py, WINDOW_PER_SLOT) against handing Ray every ready cell
at once (the window before), side by side: `dags/toy.yaml` (127 cells, many of them sub-second) through `pgsim run`
on the local 2-core cluster, alternated rounds. The window keeps 2 x slots + 2 cells in flight; the ratio says
what, if anything, that costs a study of tiny cells in throughput (goal: within 10%, ratio >= 0.9).

    .venv/bin/python benchmarks/driver_window.py [--rounds 2] [--spec dags/toy.yaml]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUN = """
import sys
import pgsim.orchestrator.driver as driver
if sys.argv[1] == "unbounded":
    driver.WINDOW_PER_SLOT = driver.MAX_IN_FLIGHT  # every ready cell in flight, as before the window
from pgsim.orchestrator.cli import main
sys.argv = ["pgsim", "run", sys.argv[2], "--store", sys.argv[3], "--no-progress"]
main()
"""


def run_seconds(window: str, spec: Path) -> float:
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        subprocess.run([sys.executable, "-c", RUN, window, str(spec), str(Path(folder) / "store")], check=True,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--spec", type=Path, default=ROOT / "dags" / "toy.yaml")
    args = parser.parse_args()
    seconds: dict[str, list[float]] = {"window": [], "unbounded": []}
    for _ in range(args.rounds):
        for kind in seconds:
            seconds[kind].append(run_seconds(kind, args.spec))
    best = {kind: min(values) for kind, values in seconds.items()}
    print(f"{args.spec.name} through pgsim run, best of {args.rounds}: depth-first window {best['window']:.1f} s, "
          f"every ready cell at once {best['unbounded']:.1f} s; throughput ratio "
          f"{best['unbounded'] / best['window']:.2f} (goal >= 0.9)")


if __name__ == "__main__":
    main()
