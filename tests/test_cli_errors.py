"""One error model (pgsim.errors): every `pgsim` command given a bad input of each kind prints what is wrong on
stderr, one line per problem, exits 2, and shows no traceback. The real CLI in a subprocess, on the committed
store (read only) or on nothing at all; no server is started (a bad dashboard address is a closed local port)."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
PGSIM = str(Path(sys.executable).with_name("pgsim"))
PAPER = str(ROOT / "results" / "paper")


def closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]  # closed again once the probe is: a refused connection, at once


BAD_SPEC = "study: bad\ntasks: [PushCube-v1]\nmethods: [no_such_method]\nseeds: [0]\nbudgets: [512]\n"
CASES = {
    # a spec that does not validate, or is not there
    "validate: unknown method": ["validate", "{spec}"],
    "validate: no file": ["validate", "{tmp}/missing.yaml"],
    "run: unknown method": ["run", "{spec}", "--store", "{tmp}/store"],
    "plan: unknown method": ["plan", "{spec}"],
    "submit: unknown method": ["submit", "{spec}", "--address", "http://127.0.0.1:{port}", "--store", "{tmp}/s"],
    # a store that is not there
    "status: no store": ["status", "--store", "{tmp}/none"],
    "resume: no store": ["resume", "--store", "{tmp}/none"],
    "query: no store": ["query", "SELECT 1", "--store", "{tmp}/none"],
    "tables: no store": ["tables", "--store", "{tmp}/none"],
    "report: no store": ["report", "--store", "{tmp}/none", "--out", "{tmp}/r.html"],
    "figures: no store": ["figures", "--store", "{tmp}/none", "--out", "{tmp}/figs"],
    "verdict: no store": ["verdict", "--store", "{tmp}/none", "--method", "pg"],
    # a study the store does not hold
    "status: unknown study": ["status", "--store", PAPER, "--study", "nope"],
    "query: unknown study": ["query", "SELECT 1", "--store", PAPER, "--study", "nope"],
    "tables: unknown study": ["tables", "--store", PAPER, "--study", "nope"],
    "verdict: unknown study": ["verdict", "--store", PAPER, "--study", "nope", "--method", "pg"],
    "figures: unknown study": ["figures", "--store", PAPER, "--study", "nope", "--out", "{tmp}/figs"],
    "report: unknown study": ["report", "--store", PAPER, "--study", "nope", "--out", "{tmp}/r.html"],
    # several studies and none named
    "tables: several studies": ["tables", "--store", PAPER],
    # what the study lacks, or a value of the wrong kind
    "tables: unknown budget": ["tables", "--store", PAPER, "--study", "stepper-lean", "--budget", "7"],
    "tables: bad format": ["tables", "--store", PAPER, "--study", "stepper-lean", "--format", "xml"],
    "verdict: unknown method": ["verdict", "--store", PAPER, "--study", "stepper-lean", "--method", "nope"],
    "query: a refused statement": ["query", "COPY episodes TO '{tmp}/out.csv'", "--store", PAPER, "--study",
                                   "stepper-lean"],
    "query: bad SQL": ["query", "SELECT no_such_column FROM episodes", "--store", PAPER, "--study", "stepper-lean"],
    # a ledger or cluster that cannot be reached
    "status: bad ledger URL": ["status", "--store", PAPER, "--study", "stepper-lean", "--ledger", "nosuchdb://x"],
    "jobs: nothing listening": ["jobs", "--address", "http://127.0.0.1:{port}"],
    "logs: nothing listening": ["logs", "raysubmit_x", "--address", "http://127.0.0.1:{port}"],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_bad_input_is_one_line_and_exit_2(tmp_path, case):
    spec = tmp_path / "bad.yaml"
    spec.write_text(BAD_SPEC)
    argv = [part.format(spec=spec, tmp=tmp_path, port=closed_port()) for part in CASES[case]]
    done = subprocess.run([PGSIM, *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [line for line in done.stderr.splitlines() if line.strip() and not line.startswith("note:")]
    assert done.returncode == 2, f"{case}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
    assert "Traceback" not in done.stderr + done.stdout, f"{case}:\n{done.stderr}"
    assert len(lines) == 1, f"{case}: {len(lines)} lines on stderr:\n{done.stderr}"
    assert len(lines[0]) > 20, f"{case}: {lines[0]!r} says too little"
