"""`dags/smoke.yaml` through `pgsim run` on the local Ray cluster: every ManiSkill task and every replay family."""

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_smoke_study_runs_every_task_and_family(tmp_path):
    store = tmp_path / "smoke store"
    started = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(ROOT / "dags" / "smoke.yaml"),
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
    for row in rows:  # 2 methods x 2 seeds x variants x 2 episodes
        assert row["variants"] == variants[row["family"]] and row["n"] == 8 * variants[row["family"]], row
        assert row["effort"], row
    sql = ("SELECT task, count(*) AS n, count(position) AS positioned, min(position) AS nearest, "
           "max(position) AS farthest, bool_or(in_goal) AS reached FROM trajectories GROUP BY task ORDER BY task")
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "query", sql, "--store", str(store),
                          "--format", "json"], capture_output=True, text=True, check=True)
    traced = json.loads(out.stdout)
    # one traced episode per variant: 22 variants x 2 methods x 2 seeds x 50 steps, each step at a goal distance
    assert [row["task"] for row in traced] == ["PokeCube-v1", "PullCube-v1", "PushCube-v1"]
    for row in traced:
        assert row["n"] == row["positioned"] == sum(variants.values()) * 4 * 50, row
        assert 0 <= row["nearest"] < row["farthest"] < 1.0, row
    print(f"smoke study: {elapsed:.0f} s (benchmarks/smoke_study.py times it against the 10-minute goal)")
