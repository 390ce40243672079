"""`pgsim tables` (every table) on a synthetic store of ~1,000,000 episode rows, against the 10-second goal.

The store is ten times the paper's grid and more: 3 tasks x 9 methods x 10 seeds x 2 budgets x 22 replay variants
x 84 episodes = 997,920 rows. It is written once into the temp directory, keyed by its parameters, and reused.
The run goes through the real CLI entry (`python -m pgsim.orchestrator tables`, a fresh process) and is timed
beside a bare DuckDB scan of the same rows, so the second ratio says what the tables cost beyond reading the store
once.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import duckdb
import numpy as np

from pgsim.store.synthetic import write_synthetic_store

GOAL_S = 10.0
# generator 2: rows without study, with run_id; the study's study_cells and the format marker (a new cached store)
PARAMETERS = {"seeds": 10, "budgets": [131072, 262144], "episodes": 84, "draw_seed": 0, "generator": 2}


def synthetic_store() -> Path:
    key = hashlib.sha256(json.dumps(PARAMETERS, sort_keys=True).encode()).hexdigest()[:12]
    root = Path(tempfile.gettempdir()) / f"pgsim-bench-tables-{key}"
    if (root / "COMPLETE").exists():
        return root
    building = root.with_name(root.name + ".building")
    shutil.rmtree(building, ignore_errors=True)
    started = time.perf_counter()
    counts = write_synthetic_store(str(building), seeds=range(PARAMETERS["seeds"]), budgets=PARAMETERS["budgets"],
                                   episodes=PARAMETERS["episodes"], rng=np.random.default_rng(PARAMETERS["draw_seed"]))
    (building / "COMPLETE").write_text(json.dumps(counts))
    shutil.rmtree(root, ignore_errors=True)
    building.rename(root)
    print(f"wrote {counts['episodes']:,} episode rows in {counts['parts']:,} parts to {root} "
          f"({time.perf_counter() - started:.0f} s, once)")
    return root


def time_tables_cli(root: Path) -> tuple[float, int, str]:
    """`pgsim tables --store ROOT` (every table) as a user runs it: a fresh process, interpreter start included."""
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "tables", "--store", str(root)],
                          capture_output=True, text=True)
    return time.perf_counter() - started, done.returncode, done.stdout + done.stderr


def main() -> None:
    root = synthetic_store()
    con = duckdb.connect()
    parts = str(root / "episodes" / "**" / "*.parquet")
    started = time.perf_counter()
    rows = con.execute(f"SELECT count(*), sum(success_once::INT) FROM read_parquet('{parts}', "
                       "hive_partitioning = true)").fetchone()[0]
    scan_s = time.perf_counter() - started
    elapsed, code, output = time_tables_cli(root)
    printed = output.count("**Table ")
    print(f"pgsim tables on {rows:,} episode rows: {printed} tables in {elapsed:.2f} s (exit {code}); "
          f"one bare DuckDB scan of the rows: {scan_s:.2f} s ({elapsed / scan_s:.1f}x a scan); "
          f"goal < {GOAL_S:.0f} s: {GOAL_S / elapsed:.2f}x headroom")
    if code != 0:
        sys.stdout.write(output)


if __name__ == "__main__":
    main()
