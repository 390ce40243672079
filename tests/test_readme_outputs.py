"""Numbers that cannot drift: every command output the docs quote (README.md, results/README.md, docs/*.md, marked
`<!-- output: COMMAND -->`) is what the command prints now, on the committed store where it reads one
(scripts/readme_outputs.py)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import readme_outputs  # noqa: E402

pytestmark = [pytest.mark.slow]


def test_the_docs_quote_what_the_commands_print():
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "readme_outputs.py"), "--check"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_docs_quote_the_committed_store_and_a_changed_number_is_caught():
    found = [q for doc in readme_outputs.DOCS for q in readme_outputs.quotes(doc)]
    assert {"README.md", "results/README.md", "docs/usage.md"} <= {q.doc for q in found}
    assert sum("--store results/paper" in q.command for q in found) >= 3
    table = next(q for q in found if q.raw and "--only VII" in q.command)
    assert "| PushCube-v1 | PG-SimRL | 131072 | 0,1,2,3,4 | 86.9 ± 11.4 |" in table.body
    drifted = dataclasses.replace(table, body=table.body.replace("86.9 ± 11.4", "86.8 ± 11.4"))
    assert readme_outputs.render(drifted) == table.body != drifted.body


def test_store_compute_counts_the_committed_cells():
    import store_compute

    found = store_compute.compute(ROOT / "results" / "paper", "stepper-lean")["stepper-lean"]
    assert len(found["train"]) == 40 and len(found["replay"]) == 20  # 2 methods x 5 seeds x 4 segments; 2 families
    assert all(seconds > 0 for kind in found.values() for seconds in kind)
