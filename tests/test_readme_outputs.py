"""Numbers that cannot drift: every command output the docs quote (README.md, results/README.md, marked
`<!-- output: COMMAND -->`) is what the command prints on the committed store now (scripts/readme_outputs.py)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import readme_outputs  # noqa: E402


def test_the_docs_quote_what_the_commands_print():
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "readme_outputs.py"), "--check"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_docs_quote_the_committed_store_and_a_changed_number_is_caught():
    found = [q for doc in readme_outputs.DOCS for q in readme_outputs.quotes(doc)]
    assert {q.doc for q in found} == set(readme_outputs.DOCS)
    assert all("--store results/paper" in q.command for q in found)
    table = next(q for q in found if q.raw and "--only VII" in q.command)
    assert "| PushCube-v1 | PG-SimRL | 131072 | 0,1,2,3,4 | 86.9 ± 11.4 |" in table.body
    drifted = dataclasses.replace(table, body=table.body.replace("86.9 ± 11.4", "86.8 ± 11.4"))
    assert readme_outputs.render(drifted) == table.body != drifted.body
