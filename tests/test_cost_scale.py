"""`cost_scale: step | episode_mean`: how lambda * c(a_t) reaches PPO's per-step reward (docs/spec.md, "Cost scale").

Toy task, one 512-step segment per run. With a 32-step horizon (a power of two) lambda * (c / 32) and (lambda / 32) * c
round identically, so episode_mean at lambda 1.6 must train the very bits of step at lambda 0.05: that pins the
delivery to lambda * c(a_t) / T at every step, not a penalty at the episode's end.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import run_in_process, write_spec
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import ResolvedMethod, load_spec

pytestmark = [pytest.mark.slow]

HORIZON_32 = "env:\n  max_episode_steps: 32\n"


def train_ids(spec) -> dict[str, str]:
    return {cell.identity["method"]["name"]: cell.cell_id for cell in expand_cells(spec) if cell.kind == "train"}


def test_step_is_the_default_and_leaves_every_id_as_it_was(tmp_path):
    plain = train_ids(load_spec(write_spec(tmp_path, "plain", methods="[energy, l1]", seeds="[0]", budgets="[512]")))
    spelled = train_ids(load_spec(write_spec(
        tmp_path, "spelled", seeds="[0]", budgets="[512]",
        methods="[{method: energy, cost_scale: step}, {method: l1, cost_scale: step}]")))
    assert spelled == plain  # writing the default changes nothing, not even the names
    mean = load_spec(write_spec(tmp_path, "mean", seeds="[0]", budgets="[512]",
                                methods="[energy, {method: energy, cost_scale: episode_mean}, "
                                        "{method: l1, lambda: 0.1, cost_scale: episode_mean}]"))
    methods = {m["name"]: m for m in mean.resolved_methods()}
    assert list(methods) == ["energy", "energy@episode_mean", "l1@0.1@episode_mean"]
    assert "cost_scale" not in methods["energy"] and methods["energy@episode_mean"]["cost_scale"] == "episode_mean"
    ids = train_ids(mean)
    assert ids["energy"] == plain["energy"] and ids["energy@episode_mean"] != plain["energy"]
    typed = ResolvedMethod.model_validate(methods["energy"])
    assert typed.cost_scale == "step" and "cost_scale" not in typed.model_dump(by_alias=True)
    assert ResolvedMethod.model_validate(methods["energy@episode_mean"]).model_dump(by_alias=True)[
        "cost_scale"] == "episode_mean"


def test_episode_mean_pays_lambda_times_cost_over_the_horizon_at_every_step(tmp_path):
    methods = ("[{name: per-step, cost: energy, lambda: 0.05}, {name: big-step, cost: energy, lambda: 1.6}, "
               "{name: mean, cost: energy, lambda: 1.6, cost_scale: episode_mean}]")
    spec = load_spec(write_spec(tmp_path, "scale", methods=methods, seeds="[0]", budgets="[512]", extra=HORIZON_32))
    cells, manifests = run_in_process(spec, tmp_path / "store")
    bits = {cell.identity["method"]["name"]: (manifests[cell.cell_id].checkpoints["512"],
                                              manifests[cell.cell_id].resume)
            for cell in cells if cell.kind == "train"}
    assert bits["mean"] == bits["per-step"]  # 1.6 * (c / 32) == 0.05 * c, bit for bit
    assert bits["mean"] != bits["big-step"]  # and the scale did change training


@pytest.mark.parametrize("methods, expected", [
    ("[{method: energy, cost_scale: per_episode}]",
     "methods[0].cost_scale: unknown cost_scale 'per_episode'; expected one of step, episode_mean"),
    ("[{method: dr, cost_scale: episode_mean}]",
     "methods[0]: cost_scale episode_mean scales an action cost, and this method has none (cost form 'none')"),
])
def test_a_bad_cost_scale_is_one_line_and_exit_2(tmp_path, methods, expected):
    path = write_spec(tmp_path, methods=methods)
    result = CliRunner().invoke(app, ["validate", str(path)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{path}: {expected}"), lines


def test_the_cost_scale_study_holds_both_scales_of_energy_and_l1_on_pushcube():
    spec = load_spec(Path(__file__).resolve().parents[1] / "dags" / "cost-scale.yaml")
    methods = {m["name"]: m for m in spec.resolved_methods()}
    assert {"energy", "l1", "energy@episode_mean", "l1@episode_mean"} <= set(methods)
    assert spec.tasks == ["PushCube-v1"] and spec.seeds == [0, 1, 2, 3, 4] and spec.budgets == [131072]
    assert {m.get("cost_scale", "step") for m in methods.values() if m["cost"] != "none"} == {"step", "episode_mean"}


def test_the_tables_tell_the_two_scales_apart_by_the_rows_cost_scale(tmp_path):
    """Table VII lists the episode_mean runs beside energy; Table VIII's lambda sweep (step scale) leaves them out
    rather than calling them the same training as energy. The rows' cost_scale says which is which, not the name:
    `mean-energy` is named by hand."""
    import numpy as np

    from pgsim.store.synthetic import write_synthetic_store

    methods = [{"name": name, "cost": cost, "lambda": lam, "dr": None, "cost_scale": scale}
               for name, cost, lam, scale in (
        ("vanilla", "none", 0.0, "step"), ("pg", "norm", 0.05, "step"), ("l1", "l1", 0.05, "step"),
        ("energy", "energy", 0.05, "step"), ("mean-energy", "energy", 0.05, "episode_mean"),
        ("l1@episode_mean", "l1", 0.05, "episode_mean"))]
    write_synthetic_store(str(tmp_path), tasks=["PushCube-v1"], methods=methods, seeds=range(3), episodes=4,
                          families=["nominal", "action_shift"], rng=np.random.default_rng(3))
    result = CliRunner().invoke(app, ["tables", "--store", str(tmp_path), "--only", "VII,VIII", "--format", "csv"])
    assert result.exit_code == 0, result.output
    vii, viii = result.stdout.strip().split("\n\n")[:2]
    assert [line.split(",")[1] for line in vii.splitlines()[1:]] == [
        "Vanilla RL", "PG-SimRL", "Action L1", "Action energy", "l1@episode_mean", "mean-energy"]
    assert viii.splitlines()[0] == "Task,PG norm,Action L1,Energy 0.05"
    assert "episode_mean" not in viii and "train with the same cost form" not in result.output
    query = CliRunner().invoke(app, ["query", "--store", str(tmp_path), "--format", "csv", "SELECT method, "
                                     "any_value(cost_scale) AS s FROM episodes GROUP BY method ORDER BY method"])
    assert query.exit_code == 0, query.output
    assert query.stdout.split() == ["method,s", "energy,step", "l1,step", "l1@episode_mean,episode_mean",
                                    "mean-energy,episode_mean", "pg,step", "vanilla,step"]


def test_a_part_written_before_the_cost_scale_column_reads_it_from_the_methods_name(tmp_path):
    """Parts that predate episodes.cost_scale (schema.tables.ADDED_COLUMNS) lack it: the view reads it from the
    name the spec gave an unnamed method at another scale, beside new parts that hold it, even when no part has it."""
    import numpy as np
    import pyarrow.parquet as pq

    from pgsim.store.duck import connect
    from pgsim.store.files import Store
    from pgsim.store.synthetic import write_synthetic_store

    methods = [{"name": name, "cost": "energy", "lambda": 0.05, "dr": None, "cost_scale": scale}
               for name, scale in (("energy", "step"), ("energy@episode_mean", "episode_mean"))]
    write_synthetic_store(str(tmp_path), tasks=["PushCube-v1"], methods=methods, seeds=range(2), episodes=2,
                          families=["nominal"], rng=np.random.default_rng(0))
    parts = sorted(tmp_path.joinpath("episodes").rglob("*.parquet"))

    def scales() -> list[tuple]:
        return connect(Store(str(tmp_path))).execute(
            "SELECT method, cost_scale, count(*) FROM episodes GROUP BY ALL ORDER BY ALL").fetchall()

    assert scales() == [("energy", "step", 4), ("energy@episode_mean", "episode_mean", 4)]
    for part in parts:  # every part as an earlier pgsim wrote it: no cost_scale column
        data = pq.read_table(part, partitioning=None)
        pq.write_table(data.drop_columns(["cost_scale"]), part)
    assert scales() == [("energy", "step", 4), ("energy@episode_mean", "episode_mean", 4)]
    # One new part beside the old ones: its stored value is what it reads, whatever the name says.
    part = next(part for part in parts if set(pq.read_table(part, partitioning=None).column("method").to_pylist())
                == {"energy"})
    data = pq.read_table(part, partitioning=None)
    pq.write_table(data.append_column("cost_scale", pa_strings(["episode_mean"] * data.num_rows)), part)
    assert scales() == [("energy", "episode_mean", 2), ("energy", "step", 2),
                        ("energy@episode_mean", "episode_mean", 4)]


def pa_strings(values: list[str]):
    import pyarrow as pa

    return pa.array(values, pa.string())
