"""Extending a run vs training it fresh, side by side in one run of this script (goal: ratio <= 0.55).

A study asking for a larger budget continues the longest committed prefix of each run: extending PushCube from
`--from` to `--to` env steps trains only the segments past `--from`, while a fresh store trains them all. Both sides
run the same `pgsim run` (in-process executor, one core) one after the other on this machine; the ratio is of the
train cells' summed wall time (from their manifests), with the commands' wall times printed beside it.

    .venv/bin/python benchmarks/extend_run.py                       # 32768 -> 65536 steps (~6 min on this CPU)
    .venv/bin/python benchmarks/extend_run.py --from 131072 --to 262144   # the issue's sizes (~45 min)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPEC = """\
study: {study}
tasks: [{task}]
methods: [energy]
seeds: [0]
budgets: [{budget}]
replay:
  families: [nominal]
  episodes: 2
"""


def run(spec: Path, store: Path) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(spec), "--store", str(store),
                    "--executor", "inprocess", "--no-progress"], check=True, capture_output=True, text=True)
    return time.perf_counter() - started


def train_seconds(store: Path, since: float) -> tuple[float, int]:
    """Summed wall time and count of the train cells committed after `since` (epoch seconds)."""
    total, count = 0.0, 0
    for path in (store / "manifests").glob("*.json"):
        manifest = json.loads(path.read_text())
        if manifest["kind"] == "train" and manifest["started_at"] >= since:
            total += manifest["finished_at"] - manifest["started_at"]
            count += 1
    return total, count


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--from", dest="start", type=int, default=32768)
    parser.add_argument("--to", dest="end", type=int, default=65536)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        specs = {}
        for name, budget in (("prefix", args.start), ("full", args.end)):
            specs[name] = root / f"{name}.yaml"
            specs[name].write_text(SPEC.format(study=name, task=args.task, budget=budget))
        extended, fresh = root / "extended", root / "fresh"
        run(specs["prefix"], extended)  # the committed prefix (not timed)
        since = time.time()
        extend_wall = run(specs["full"], extended)
        extend_train, extend_cells = train_seconds(extended, since)
        since = time.time()
        fresh_wall = run(specs["full"], fresh)
        fresh_train, fresh_cells = train_seconds(fresh, since)
    print(f"{args.task} {args.start} -> {args.end} steps: extending trains {extend_cells} segment cells in "
          f"{extend_train:.1f} s (command {extend_wall:.1f} s); fresh trains {fresh_cells} in {fresh_train:.1f} s "
          f"(command {fresh_wall:.1f} s)")
    print(f"ratio extend / fresh (train cells) = {extend_train / fresh_train:.2f} (goal <= 0.55); "
          f"commands {extend_wall / fresh_wall:.2f}")


if __name__ == "__main__":
    main()
