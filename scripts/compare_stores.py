"""Compare what two stores committed for the cells they share: the same cell id must mean the same bytes.

    .venv/bin/python scripts/compare_stores.py STORE_A STORE_B

For every cell id committed in both: a train cell's checkpoint and resume-state digests, a replay cell's `episodes`
rows and every cell's `train_log` rows (timing columns left out). Prints the counts, the first differences, and the
wall time both stores' cells took (from their manifests); exit 1 if anything differs. Used for the lean stepper's
check at scale (dags/stepper-maniskill.yaml into one store, dags/stepper-lean.yaml into another: same ids).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pgsim  # noqa: F401 - the kernel pins first

# isort: split

import pyarrow.parquet as pq

from pgsim.schema.cells import canonical_json
from pgsim.schema.tables import TIMING_COLUMNS


def manifests(root: Path) -> dict[str, dict]:
    return {path.stem: json.loads(path.read_text()) for path in (root / "manifests").glob("*.json")}


def rows(root: Path, manifest: dict, table: str) -> list[str]:
    out = []
    for part in manifest.get("parts", []):
        if f"{table}/" not in part:
            continue
        data = pq.read_table(root / part[part.index(f"{table}/"):], partitioning=None)  # wherever the store is now
        keep = [name for name in data.column_names if name not in TIMING_COLUMNS[table]]
        out.extend(canonical_json(row) for row in data.select(keep).to_pylist())
    return sorted(out)


def main() -> int:
    if len(sys.argv) != 3:
        sys.exit("usage: python scripts/compare_stores.py STORE_A STORE_B")
    a_root, b_root = Path(sys.argv[1]), Path(sys.argv[2])
    a, b = manifests(a_root), manifests(b_root)
    shared = sorted(set(a) & set(b))
    same = {"train": 0, "replay": 0}
    differ: list[str] = []
    wall = {"a": 0.0, "b": 0.0}
    for cell_id in shared:
        kind = a[cell_id]["kind"]
        wall["a"] += a[cell_id]["finished_at"] - a[cell_id]["started_at"]
        wall["b"] += b[cell_id]["finished_at"] - b[cell_id]["started_at"]
        if kind == "train":
            keys = [key for key in ("checkpoints", "resume") if a[cell_id].get(key) != b[cell_id].get(key)]
            if rows(a_root, a[cell_id], "train_log") != rows(b_root, b[cell_id], "train_log"):
                keys.append("train_log rows")
        else:
            same = rows(a_root, a[cell_id], "episodes") == rows(b_root, b[cell_id], "episodes")
            keys = [] if same else ["episodes rows"]
        if keys:
            differ.append(f"{kind} cell {cell_id}: {', '.join(keys)} differ")
        else:
            same[kind] = same.get(kind, 0) + 1
    print(f"{len(shared)} cells in both ({len(a)} in {a_root}, {len(b)} in {b_root}): "
          f"{same['train']} train and {same['replay']} replay cells identical, {len(differ)} differ")
    for line in differ[:10]:
        print("  " + line)
    print(f"cell wall time: {wall['a'] / 60:.1f} min in {a_root}, {wall['b'] / 60:.1f} min in {b_root} "
          f"({wall['a'] / max(wall['b'], 1e-9):.2f}x)")
    return 1 if differ or not shared else 0


if __name__ == "__main__":
    sys.exit(main())
