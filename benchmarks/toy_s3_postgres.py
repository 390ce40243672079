"""`dags/toy.yaml` through `pgsim run` with an S3 store (moto, loopback) and a PostgreSQL ledger vs a local store
and the default SQLite ledger, on the same local 2-core cluster, in alternated rounds of one run each, so load from
elsewhere falls on both sides alike. Prints each round, the median wall times and their ratio (goal <= 1.3), and
checks that both sides wrote the same rows."""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from pg_server import postgres_server  # noqa: E402
from s3_server import moto_server  # noqa: E402

SPEC = ROOT / "dags" / "toy.yaml"
GOAL = 1.3


def timed_run(store: str, env: dict[str, str], ledger: str | None = None) -> float:
    command = [sys.executable, "-m", "pgsim.orchestrator", "run", str(SPEC), "--store", store, "--no-progress"]
    if ledger:
        command += ["--ledger", ledger]
    started = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - started


def episode_count(store: str, env: dict[str, str], ledger: str | None = None) -> str:
    command = [sys.executable, "-m", "pgsim.orchestrator", "query", "SELECT count(*) AS n, sum(success_once::INT) AS "
               "s, sum(stable_success::INT) AS t FROM episodes", "--store", store, "--format", "csv"]
    if ledger:
        command += ["--ledger", ledger]
    return subprocess.run(command, check=True, env=env, capture_output=True, text=True).stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    local_s, remote_s = [], []
    with tempfile.TemporaryDirectory() as folder, moto_server() as s3, postgres_server() as pg:
        env = {**os.environ, **s3.env}
        s3.make_bucket("pgsim-bench")
        for round_index in range(args.rounds):
            local_store = str(Path(folder) / f"local-{round_index}")
            remote_store, ledger = f"s3://pgsim-bench/toy-{round_index}", pg.new_database().render_as_string(False)
            sides = [("local", lambda: timed_run(local_store, env)),
                     ("s3+postgres", lambda: timed_run(remote_store, env, ledger))]
            if round_index % 2:
                sides.reverse()
            times = {name: run() for name, run in sides}
            local_s.append(times["local"])
            remote_s.append(times["s3+postgres"])
            same = episode_count(local_store, env) == episode_count(remote_store, env, ledger)
            print(f"round {round_index + 1}: local store + SQLite {times['local']:.1f} s, S3 (moto) + PostgreSQL "
                  f"{times['s3+postgres']:.1f} s; same episodes: {same}", flush=True)
            assert same
    local, remote = statistics.median(local_s), statistics.median(remote_s)
    print(f"dags/toy.yaml: S3 (moto) store + PostgreSQL ledger {remote:.1f} s vs local store + SQLite {local:.1f} s "
          f"(median of {args.rounds}) -> ratio {remote / local:.2f} (goal <= {GOAL})")


if __name__ == "__main__":
    main()
