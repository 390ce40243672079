"""The acceptance run of the toy study (Table VI): `dags/toy.yaml` through `pgsim run` on the local Ray cluster.

One spec for every method, nothing tuned per seed: vanilla must exploit the event-based source reward (source
>= 90%, target <= 10%) and the action-norm cost (pg) must hold the goal (target >= 80%, exploit <= 5%).
"""

import subprocess
import sys
from pathlib import Path

import duckdb
import pytest

from pgsim.analysis.tables import table_vi
from pgsim.store.duck import connect
from pgsim.store.files import Store

pytestmark = [pytest.mark.cluster]

ROOT = Path(__file__).resolve().parents[1]


def test_toy_study_reproduces_the_exploit_and_its_fix(tmp_path):
    store = tmp_path / "toy store"
    run = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "run", str(ROOT / "dags" / "toy.yaml"),
                          "--store", str(store), "--no-progress"], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    table = table_vi(connect(Store(str(store))))
    by_method = {row[0]: dict(zip(table.columns, row)) for row in table.rows}
    vanilla, pg = by_method["Vanilla RL"], by_method["PG-SimRL"]
    assert vanilla["Seeds"] == pg["Seeds"] == 5 and vanilla["Episodes"] == 100
    assert vanilla["Source"] >= 90 and vanilla["Target"] <= 10, vanilla
    assert pg["Target"] >= 80 and pg["Exploit"] <= 5, pg
    assert set(by_method) == {"Vanilla RL", "RL + smoothness", "Domain randomization", "PG-SimRL",
                              "PG-SimRL + domain randomization"}
    printed = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "tables", "--store", str(store)],
                             capture_output=True, text=True, check=True).stdout
    assert "| PG-SimRL |" in printed and "Exploit" in printed
    # every episode row is there once: 25 checkpoints x (1 nominal + 5 action_shift variants) x 20 episodes
    con = duckdb.connect()
    parts = str(store / "episodes" / "**" / "*.parquet")
    assert con.execute(f"SELECT count(*), count(DISTINCT (cell_id, episode)) FROM read_parquet('{parts}')"
                       ).fetchone() == (3000, 3000)
