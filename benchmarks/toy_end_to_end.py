"""`dags/toy.yaml` end to end through `pgsim run` on the local 2-core Ray cluster (install excluded).
Prints the wall time against the 3-minute goal, then Table VI."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GOAL_S = 180.0


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        store = Path(folder) / "store"
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(ROOT / "dags" / "toy.yaml"),
                        "--store", str(store), "--no-progress"], check=True)
        elapsed = time.perf_counter() - started
        tables = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "tables", "--store", str(store)],
                                check=True, capture_output=True, text=True).stdout
    print(tables)
    print(f"dags/toy.yaml end to end: {elapsed:.1f} s; goal < {GOAL_S:.0f} s: {GOAL_S / elapsed:.2f}x headroom")


if __name__ == "__main__":
    main()
