"""`dags/smoke.yaml` through `pgsim run` on the local Ray cluster: every ManiSkill task and every replay family.

The test runs the smoke grid's first seed only (its own study name, so the cells are smoke.yaml's first half):
the second seed ran the very same code paths and cost half of this test's two minutes; `benchmarks/smoke_study.py`
still times the whole grid against its goal."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytestmark = [pytest.mark.sim, pytest.mark.cluster]

ROOT = Path(__file__).resolve().parents[1]


def test_smoke_study_runs_every_task_and_family(tmp_path):
    store = tmp_path / "smoke store"
    spec = yaml.safe_load((ROOT / "dags" / "smoke.yaml").read_text())
    spec.update(study="smoke-seed-0", seeds=spec["seeds"][:1])
    spec_path = tmp_path / "smoke-seed-0.yaml"
    spec_path.write_text(yaml.safe_dump(spec))
    started = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(spec_path),
                          "--store", str(store), "--no-progress"], capture_output=True, text=True, timeout=1200)
    elapsed = time.perf_counter() - started
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    sql = ("SELECT task, family, count(*) AS n, count(DISTINCT variant) AS variants, "
           "bool_and(torque_abs > 0) AS effort FROM episodes GROUP BY ALL ORDER BY ALL")
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "query", sql, "--store", str(store),
                          "--format", "json"], capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout)
    variants = {"nominal": 1, "action_shift": 5, "action_ood": 5, "friction_proxy": 3, "true_friction": 3,
                "restitution": 2, "geometry": 3}
    assert {(r["task"], r["family"]) for r in rows} == {(t, f) for t in ("PushCube-v1", "PullCube-v1", "PokeCube-v1")
                                                        for f in variants}
    for row in rows:  # 2 methods x 1 seed x variants x 2 episodes
        assert row["variants"] == variants[row["family"]] and row["n"] == 4 * variants[row["family"]], row
        assert row["effort"], row
    sql = ("SELECT task, count(*) AS n, count(position) AS positioned, min(position) AS nearest, "
           "max(position) AS farthest, bool_or(in_goal) AS reached FROM trajectories GROUP BY task ORDER BY task")
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "query", sql, "--store", str(store),
                          "--format", "json"], capture_output=True, text=True, check=True)
    traced = json.loads(out.stdout)
    # one traced episode per variant: 22 variants x 2 methods x 1 seed x 50 steps, each step at a goal distance
    assert [row["task"] for row in traced] == ["PokeCube-v1", "PullCube-v1", "PushCube-v1"]
    for row in traced:
        assert row["n"] == row["positioned"] == sum(variants.values()) * 2 * 50, row
        assert 0 <= row["nearest"] < row["farthest"] < 1.0, row
    print(f"smoke study, seed 0: {elapsed:.0f} s (benchmarks/smoke_study.py times the whole grid against its goal)")
