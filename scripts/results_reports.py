"""The evidence bundles of the committed result store: `pgsim report` of each whole study in results/paper, written
to results/reports/<study>.html (issue 19: the bundle is committed beside the store it was built from).

    python scripts/results_reports.py                 # every whole study (every cell it expands to is committed)
    python scripts/results_reports.py paper-131k      # the ones named

A study with cells still to run gets no bundle (its tables would change as it fills); tests/test_committed_store.py
checks that each committed bundle shows the rows the store now holds for its study.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STORE = ROOT / "results" / "paper"
REPORTS = ROOT / "results" / "reports"


def whole_studies(store_root: Path) -> list[str]:
    """Studies of the store whose every cell is committed (a manifest for each of its study_cells)."""
    from pgsim.store.files import Store

    store = Store(str(store_root))
    committed = store.committed_cell_ids()
    return [name for name in store.studies() if set(store.study_cells(name)) <= committed]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("studies", nargs="*", help="studies to write (default: every whole study)")
    args = parser.parse_args(argv)
    whole = whole_studies(STORE)
    studies = args.studies or whole
    partial = [name for name in studies if name not in whole]
    if partial:
        parser.error(f"not whole in {STORE}: {', '.join(partial)} (run them first: pgsim run dags/NAME.yaml)")
    REPORTS.mkdir(parents=True, exist_ok=True)
    for name in studies:
        out = REPORTS / f"{name}.html"
        done = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "report", "--store", str(STORE), "--study",
                               name, "--out", str(out)], capture_output=True, text=True)
        if done.returncode:
            sys.stderr.write(done.stderr)
            return done.returncode
        missing = sum(line.startswith("missing evidence:") for line in done.stderr.splitlines())
        print(f"{out.relative_to(ROOT)}: {out.stat().st_size / 2**20:.1f} MB, {missing} missing-evidence items")
    return 0


if __name__ == "__main__":
    sys.exit(main())
