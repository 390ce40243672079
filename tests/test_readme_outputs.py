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


def test_every_whole_study_has_its_committed_bundle_showing_the_stores_rows():
    """results/reports/<study>.html (scripts/results_reports.py) for every whole study of results/paper, each
    showing the study and the row counts the store holds for it now: a store that gains or loses rows of a whole
    study without its bundle written again is caught."""
    import html
    import re

    import results_reports

    from pgsim.analysis.report import store_overview
    from pgsim.orchestrator.service import ledger_rows
    from pgsim.store.duck import connect
    from pgsim.store.files import Store

    store = Store(str(results_reports.STORE))
    whole = results_reports.whole_studies(results_reports.STORE)
    assert "paper-131k" in whole and "selection-65k" in whole
    rows = ledger_rows(store, None)
    for study in whole:
        path = results_reports.REPORTS / f"{study}.html"
        assert path.is_file(), f"{path} missing: python scripts/results_reports.py {study}"
        page = path.read_text()
        assert f"Evidence bundle of study &#x27;{study}&#x27;" in page
        shown = html.unescape(re.search(r"<tr><td>Rows</td><td>([^<]*)</td></tr>", page).group(1))
        con = connect(store, rows, study=study)
        _, counts = store_overview(con, study)
        assert shown == ", ".join(f"{view} {count:,}" for view, count in counts.items()), study
