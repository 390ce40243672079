"""`dags/smoke.yaml` (3 ManiSkill tasks x 2 methods x 2 seeds, tiny budget, every replay family) through
`pgsim run` on the local 2-core Ray cluster, timed end to end against the issue's goal of 10 minutes."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_S = 600.0
ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(ROOT / "dags" / "smoke.yaml"),
                        "--store", folder, "--no-progress"], check=True, stdout=subprocess.DEVNULL)
        elapsed = time.perf_counter() - started
    print(f"dags/smoke.yaml end to end: {elapsed:.0f} s; goal < {GOAL_S:.0f} s: {GOAL_S / elapsed:.2f}x headroom")


if __name__ == "__main__":
    main()
