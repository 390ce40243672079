"""Golden digests: one tiny train cell and its replay per task, hashed (checkpoint, resume state, rows).

A cell id promises its results: two runs of one id must give the same bytes. `tests/test_golden.py` reruns these
cells and compares them with `tests/golden_digests.json`, so a change that alters results without bumping
WORKER_SEMANTICS_VERSION (schema/registry.py) fails the suite. After a deliberate change of results: bump the
version, then rewrite the file with

    .venv/bin/python tests/golden.py --write

The digests hold on one machine and, across machines, where the arithmetic fingerprint matches (see README,
"Determinism"): `tests/golden_digests.json` records the fingerprint it was written under.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import pgsim  # noqa: F401 - first: the kernel pins must be set before numpy and torch load

# isort: split

import pyarrow.parquet as pq

from pgsim.schema.cells import canonical_json, expand_cells
from pgsim.schema.registry import WORKER_SEMANTICS_VERSION
from pgsim.schema.spec import parse_spec
from pgsim.schema.tables import digest_columns

GOLDEN_FILE = Path(__file__).with_name("golden_digests.json")

TOY_PPO = {"num_envs": 4, "num_steps": 16, "num_minibatches": 2, "update_epochs": 2, "checkpoint_every": 128}
MANISKILL_PPO = {"num_envs": 2, "num_steps": 8, "num_minibatches": 2, "update_epochs": 2, "checkpoint_every": 32}
MANISKILL_GOLDEN = {"ppo": MANISKILL_PPO, "budgets": [64],
                    "replay": {"families": {"nominal": None,
                                            "true_friction": {"variants": [{"name": "friction_0.8",
                                                                            "static_friction": 0.8,
                                                                            "dynamic_friction": 0.8}]}},
                               "episodes": 1}}
# The ManiSkill goldens run on the default stepper (lean) against digests recorded under ManiSkill's own env.step()
# before the lean stepper existed: the same ids and the same bytes (the stepper is not part of an id).
GOLDEN_SPECS = {
    "PointMass1D-v0": {"ppo": TOY_PPO, "budgets": [256], "replay": {"families": ["nominal"], "episodes": 3}},
    **{task: MANISKILL_GOLDEN for task in ("PushCube-v1", "PullCube-v1", "PokeCube-v1")},
}


def golden_spec(task: str, env: dict | None = None):
    return parse_spec({"study": f"golden-{task}", "tasks": [task], "methods": ["energy"], "seeds": [7],
                       **GOLDEN_SPECS[task], **({"env": env} if env else {})})


def _rows_digest(files: list[Path], table: str) -> str:
    rows = []
    for file in files:
        data = pq.read_table(file, partitioning=None)
        keep = digest_columns(table, data.column_names)  # the recorded columns: none added since
        rows.extend(canonical_json(row) for row in data.select(keep).to_pylist())
    return hashlib.sha256("\n".join(sorted(rows)).encode()).hexdigest()


def task_digests(task: str, env: dict | None = None) -> dict[str, str]:
    """Run the golden cells of one task (with `env` settings over the golden spec's) into a fresh store; digests of
    what they committed."""
    from pgsim.workers.run import run_cell

    cells, manifests = expand_cells(golden_spec(task, env)), {}
    with tempfile.TemporaryDirectory() as root:
        for cell in cells:
            manifests[cell.cell_id] = run_cell(cell.payload(), root, {dep: manifests[dep] for dep in cell.deps})
        last_train = [cell for cell in cells if cell.kind == "train"][-1]
        digests = {"cell_ids": hashlib.sha256(" ".join(cell.cell_id for cell in cells).encode()).hexdigest(),
                   "checkpoint": next(iter(manifests[last_train.cell_id].checkpoints.values())),
                   "resume": manifests[last_train.cell_id].resume}
        for table in ("train_log", "episodes"):
            digests[table] = _rows_digest(sorted(Path(root, table).rglob("*.parquet")), table)
    return digests


def all_digests() -> dict[str, dict[str, str]]:
    return {task: task_digests(task) for task in GOLDEN_SPECS}


def main() -> None:
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/golden.py --write   (rewrites tests/golden_digests.json)")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from arith_fingerprint import fingerprint

    GOLDEN_FILE.write_text(json.dumps({"worker_semantics_version": WORKER_SEMANTICS_VERSION,
                                       "arithmetic_fingerprint": fingerprint(), "digests": all_digests()},
                                      indent=2, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN_FILE}")


if __name__ == "__main__":
    main()
