"""`pgsim tables` (every table) on the ~1,000,000-row synthetic store of tables_1m.py, placed in S3 (moto's server
on 127.0.0.1) and on local disk, side by side in one run.

The same store bytes are copied into a fresh bucket; each round then runs the real CLI (`python -m
pgsim.orchestrator tables`, a fresh process) on the local directory and on the s3:// URI, alternating, so load on
the machine hits both alike, and checks the two print the same tables. moto is a single Python process on the same
two cores as the reader, so the ratio is an upper bound on what the S3 path costs beyond local disk, not a
measurement of AWS.

    .venv/bin/python benchmarks/tables_s3.py
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from pyarrow import fs as pafs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from s3_server import moto_server  # noqa: E402
from tables_1m import synthetic_store  # noqa: E402

from pgsim.store.paths import StorePaths  # noqa: E402

ROUNDS = 3


def upload(root: Path, uri: str) -> float:
    """Copy the local store into S3 (threaded, through the same pyarrow filesystem pgsim uses); seconds taken."""
    started = time.perf_counter()
    filesystem, base = StorePaths.at(uri).filesystem()
    for table in ("episodes", "train_log"):
        pafs.copy_files(str(root / table), f"{base}/{table}", source_filesystem=pafs.LocalFileSystem(),
                        destination_filesystem=filesystem, use_threads=True)
    return time.perf_counter() - started


def time_tables(store: str, env: dict[str, str]) -> tuple[float, subprocess.CompletedProcess]:
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "tables", "--store", store], env=env,
                          capture_output=True, text=True)
    return time.perf_counter() - started, done


def main() -> None:
    root = synthetic_store()
    parts = sum(1 for _ in root.rglob("*.parquet"))
    with moto_server() as server:
        os.environ.update(server.env)
        uri = f"s3://{server.make_bucket('pgsim-bench-tables')}/tables-1m"
        upload_s = upload(root, uri)
        print(f"copied {parts:,} parts ({sum(p.stat().st_size for p in root.rglob('*.parquet')) / 2**20:.0f} MiB) "
              f"into {uri} on {server.endpoint} in {upload_s:.1f} s")
        env = {**os.environ, **server.env}
        local_s, s3_s = [], []
        for round_index in range(ROUNDS):
            local_time, local_out = time_tables(str(root), env)
            s3_time, s3_out = time_tables(uri, env)
            for name, out in (("local", local_out), ("s3", s3_out)):
                if out.returncode != 0:
                    sys.exit(f"{name} round {round_index}: exit {out.returncode}\n{out.stderr[-2000:]}")
            if s3_out.stdout != local_out.stdout:
                sys.exit("the S3 store printed other tables than the local store")
            local_s.append(local_time)
            s3_s.append(s3_time)
            print(f"round {round_index + 1}: local {local_time:.2f} s, s3 {s3_time:.2f} s")
    tables = local_out.stdout.count("**Table ")
    local_median, s3_median = statistics.median(local_s), statistics.median(s3_s)
    print(f"pgsim tables ({tables} tables, identical output) on the 1M-row synthetic store, median of {ROUNDS} "
          f"alternated rounds: local disk {local_median:.2f} s, S3 (moto on 127.0.0.1) {s3_median:.2f} s "
          f"-> S3 / local = {s3_median / local_median:.2f}x")


if __name__ == "__main__":
    main()
