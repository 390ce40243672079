"""Expanding and hashing a 100,000-cell spec, on one core: prints cells/s, the goal, and the ratio to it.

Side by side: the fast fragment-based ids and the reference `cell_id_of(json.dumps(...))` on the same cells.
"""

from __future__ import annotations

import time

from pgsim.schema.cells import cell_id_of, expand_cells
from pgsim.schema.spec import parse_spec

SPEC = {
    "study": "big",
    "tasks": ["PointMass1D-v0"],
    "methods": ["vanilla", "smooth", "dr", "pg", "pg+dr", "l1", "energy", {"method": "energy", "lambda": 0.02},
                {"method": "energy", "lambda": 0.1}, {"method": "l1", "lambda": 0.1}],
    "seeds": list(range(2000)),  # x 10 methods x (2 train segments of 32768 + 3 replays) = 100,000 cells
    "budgets": [65536],
    "replay": {"families": ["nominal", "action_shift", "action_ood"]},
}


def main() -> None:
    started = time.perf_counter()
    spec = parse_spec(SPEC)
    cells = expand_cells(spec)
    elapsed = time.perf_counter() - started
    assert len(cells) == 100_000, len(cells)
    started = time.perf_counter()
    reference = [cell_id_of(cell.identity) for cell in cells]
    reference_elapsed = time.perf_counter() - started
    assert reference == [cell.cell_id for cell in cells]
    print(f"validate + expand + hash {len(cells):,} cells: {elapsed:.2f} s ({len(cells) / elapsed:,.0f} cells/s); "
          f"goal < 2 s: {2.0 / elapsed:.2f}x headroom")
    print(f"reference hashing (json.dumps per cell) of the same cells: {reference_elapsed:.2f} s; "
          f"fast path {reference_elapsed / elapsed:.2f}x faster end to end")


if __name__ == "__main__":
    main()
