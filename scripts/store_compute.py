#!/usr/bin/env python
"""What a store's committed cells cost: cells done and core-hours per cell kind, per study, from the manifests.

    python scripts/store_compute.py results/paper                 # every study the store records
    python scripts/store_compute.py results/paper --study selection-65k

A cell's compute is its manifest's finished_at - started_at (the worker's wall time, one core per cell as the
paper studies declare); a cell two studies share counts in both. The audit's share of a study is what its audited
replays and audit cells cost against the rest (an audited replay renders and embeds its frames).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path


def compute(root: Path, study: str | None = None) -> dict[str, dict[str, list[float]]]:
    """study -> kind -> the wall seconds of each committed cell of that kind ('replay (audited)' apart)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from pgsim.store.files import Store

    store = Store(str(root))
    found: dict[str, dict[str, list[float]]] = {}
    for name in store.studies() if study is None else [study]:
        kinds: dict[str, list[float]] = defaultdict(list)
        for cell_id, kind in store.study_cells(name).items():
            manifest = store.read_manifest(cell_id)
            if manifest is None:
                continue
            if manifest.finished_at is None or manifest.started_at is None:
                continue
            label = "replay (audited)" if kind == "replay" and manifest.embeddings else kind
            kinds[label].append(manifest.finished_at - manifest.started_at)
        found[name] = dict(kinds)
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("store", type=Path)
    parser.add_argument("--study")
    parser.add_argument("--format", choices=("text", "json"), default="text")
    args = parser.parse_args(argv)
    found = compute(args.store, args.study)
    if args.format == "json":
        print(json.dumps({name: {kind: {"cells": len(s), "core_hours": sum(s) / 3600} for kind, s in kinds.items()}
                          for name, kinds in found.items()}, indent=1, sort_keys=True))
        return 0
    for name, kinds in found.items():
        total = sum(sum(s) for s in kinds.values())
        audit = sum(sum(s) for kind, s in kinds.items() if kind in ("replay (audited)", "audit"))
        parts = ", ".join(f"{kind} {len(s):,} cells {sum(s) / 3600:.2f} h" for kind, s in sorted(kinds.items()))
        share = f"; audit share {audit / total:.1%}" if audit else ""
        print(f"{name}: {sum(len(s) for s in kinds.values()):,} cells done, {total / 3600:.2f} core-hours "
              f"({parts}){share}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
