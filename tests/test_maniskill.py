"""The ManiSkill3 worker on the real CPU simulator: every family changes the simulation, seeds reproduce."""

import numpy as np
import pytest
import torch  # noqa: F401 - loaded before SAPIEN, as the workers do
from conftest import result_rows, run_in_process
from pydantic import ValidationError

from pgsim.schema.cells import expand_cells
from pgsim.schema.registry import DEFAULT_VARIANTS, MANISKILL_ENV_DEFAULTS, PHYSICS_FAMILIES
from pgsim.schema.spec import parse_spec
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
from pgsim.workers.replay import replay_checkpoint
from pgsim.workers.train import Agent

pytestmark = [pytest.mark.sim]

SETTINGS = dict(MANISKILL_ENV_DEFAULTS)


def cube_trajectory(physics: dict | None, task: str = "PushCube-v1", steps: int = 15) -> np.ndarray:
    """The cube's positions under zero actions, after the same kick and drop for every variant."""
    env = ManiSkillBatchEnv(task, 1, SETTINGS, physics=physics, autoreset=False)
    env.reset([7])
    cube = env._object(0)
    pose = cube.pose
    position = pose.p.clone()
    position[..., 2] += 0.05  # dropped from 5 cm, so restitution has a landing to act on
    cube.set_pose(type(pose).create_from_pq(position, pose.q))
    cube.set_linear_velocity(torch.tensor([[0.6, 0.0, -1.0]]))  # and slid, so friction and damping act
    positions = []
    for _ in range(steps):
        env.step(np.zeros((1, env.act_dim)))
        positions.append(cube.pose.p.numpy().reshape(-1).copy())
    return np.array(positions)


def test_nominal_is_reproducible():
    np.testing.assert_array_equal(cube_trajectory(None), cube_trajectory(None))


@pytest.mark.parametrize("family", PHYSICS_FAMILIES)
def test_every_physics_variant_changes_the_simulation(family):
    nominal = cube_trajectory(None)
    for variant in DEFAULT_VARIANTS[family]:
        physics = {k: v for k, v in variant.items() if k != "name"}
        shifted = cube_trajectory(physics)
        assert np.abs(shifted - nominal).max() > 1e-4, (family, variant)


def test_material_change_leaves_the_table_alone():
    env = ManiSkillBatchEnv("PushCube-v1", 1, SETTINGS, physics={"static_friction": 1.5, "dynamic_friction": 1.5},
                            autoreset=False)
    env.reset([3])
    import sapien

    frictions = set()
    for actor in env.envs[0].unwrapped.scene.actors.values():
        for entity in actor._objs:
            for component in entity.components:
                if isinstance(component, sapien.physx.PhysxRigidBaseComponent):
                    for shape in component.collision_shapes:
                        frictions.add((actor.name, round(shape.physical_material.static_friction, 3)))
    cube = [f for name, f in frictions if name == env._object(0).name]
    others = [f for name, f in frictions if name != env._object(0).name]
    assert cube == [1.5] and others and 1.5 not in others


def test_worker_refuses_a_gpu_backend_the_spec_would_refuse_too():
    with pytest.raises(ValidationError):
        ManiSkillBatchEnv("PushCube-v1", 1, {**SETTINGS, "sim_backend": "physx_cuda"})


def replay_cell(family: str, episodes: int = 2) -> dict:
    spec = parse_spec({"study": "ms", "tasks": ["PushCube-v1"], "methods": ["energy"], "seeds": [0],
                       "budgets": [256], "ppo": {"num_envs": 2, "num_steps": 128, "num_minibatches": 2,
                                                 "checkpoint_every": 256},
                       "replay": {"families": [family], "episodes": episodes}})
    return next(c for c in expand_cells(spec) if c.kind == "replay").payload()


@pytest.mark.parametrize("family", ["nominal", "true_friction", "geometry"])
def test_one_episode_seed_gives_bit_identical_rows_twice(family):
    torch.manual_seed(0)
    agent = Agent(35, 8, 64)
    cell = replay_cell(family)
    # Same cell, same batch layout (a fixed function of the task): the layout is part of the worker's semantics,
    # because a policy forward pass on a batch of two may round differently from one on a batch of one.
    first = replay_checkpoint(agent, cell, max_slots=1)
    second = replay_checkpoint(agent, cell, max_slots=1)
    drop = lambda rows: [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]  # noqa: E731
    assert drop(first) == drop(second)
    assert all(row["torque_abs"] > 0 and row["length"] == 50 for row in first)


def test_train_and_replay_a_maniskill_cell(tmp_path):
    spec = parse_spec({"study": "ms", "tasks": ["PullCube-v1"], "methods": ["l1"], "seeds": [1], "budgets": [256],
                       "ppo": {"num_envs": 2, "num_steps": 128, "num_minibatches": 2, "update_epochs": 1,
                               "checkpoint_every": 256},
                       "replay": {"families": ["nominal", "restitution"], "episodes": 2}})
    run_in_process(spec, tmp_path)
    rows = [dict(row) for row in result_rows(tmp_path, "episodes")]
    assert len(rows) == 2 + 2 * len(DEFAULT_VARIANTS["restitution"])
    assert {row["variant"] for row in rows} == {"nominal", "restitution_0.5", "restitution_0.9"}
    assert all(row["cost"] == "l1" and row["action_l1"] > 0 and row["torque_power"] >= 0 for row in rows)
    assert len(result_rows(tmp_path, "train_log")) == 1


def test_reused_scene_with_new_physics_equals_a_fresh_scene():
    """Replay sets damping and materials on a built scene instead of rebuilding it; that must not change results."""
    def run(env, seed=5):
        observation = env.reset([seed])
        cube = env._object(0)
        cube.set_linear_velocity(torch.tensor([[0.8, 0.0, 0.0]]))
        trajectory = [observation]
        for t in range(20):
            observation, *_ = env.step(np.full((1, env.act_dim), 0.2 * np.sin(t / 3)))
            trajectory.append(np.concatenate([observation, cube.pose.p.numpy()], axis=1))
        return np.concatenate(trajectory[1:])

    low = {"static_friction": 0.1, "dynamic_friction": 0.1}
    high = {"static_friction": 1.5, "dynamic_friction": 1.5}
    reused = ManiSkillBatchEnv("PushCube-v1", 1, SETTINGS, physics=low, autoreset=False)
    first = run(reused)
    reused.set_physics(high)
    np.testing.assert_array_equal(run(reused), run(ManiSkillBatchEnv("PushCube-v1", 1, SETTINGS, physics=high,
                                                                     autoreset=False)))
    assert np.abs(first - run(reused)).max() > 1e-4
    with pytest.raises(ValueError, match="changes the scene"):
        reused.set_physics({"size_scale": 1.5})


def test_replay_saves_small_frames_when_asked(tmp_path):
    import io

    import duckdb
    from PIL import Image

    spec = parse_spec({"study": "ms", "tasks": ["PokeCube-v1"], "methods": ["pg"], "seeds": [0], "budgets": [256],
                       "ppo": {"num_envs": 2, "num_steps": 128, "num_minibatches": 2, "update_epochs": 1,
                               "checkpoint_every": 256},
                       "replay": {"families": ["nominal"], "episodes": 2, "frames": {"every": 25, "size": 64}}})
    without = parse_spec({**spec.model_dump(by_alias=True), "replay": {"families": ["nominal"], "episodes": 2}})
    replay_ids = {c.cell_id for c in expand_cells(spec) if c.kind == "replay"}
    assert replay_ids.isdisjoint(c.cell_id for c in expand_cells(without))
    run_in_process(spec, tmp_path)
    parts = str(tmp_path / "frames" / "**" / "*.parquet")
    rows = duckdb.connect().execute(f"SELECT episode, step, png FROM read_parquet('{parts}') ORDER BY ALL").fetchall()
    assert [(episode, step) for episode, step, _ in rows] == [(0, 25), (0, 50), (1, 25), (1, 50)]
    image = Image.open(io.BytesIO(rows[0][2]))
    assert image.size == (64, 64) and np.asarray(image).std() > 0  # a real rendered scene, not a blank frame


def test_any_other_maniskill_task_by_prefix(tmp_path):
    spec = parse_spec({"study": "ms", "tasks": ["maniskill:PickCube-v1"], "methods": ["vanilla"], "seeds": [0],
                       "budgets": [256], "ppo": {"num_envs": 2, "num_steps": 128, "num_minibatches": 2,
                                                 "update_epochs": 1, "checkpoint_every": 256},
                       "replay": {"families": ["nominal"], "episodes": 1}})
    run_in_process(spec, tmp_path)
    (row,) = [dict(r) for r in result_rows(tmp_path, "episodes")]
    assert row["length"] == 50 and row["torque_abs"] > 0
    with pytest.raises(Exception, match="does not apply to task 'maniskill:PickCube-v1'"):
        parse_spec({**spec.model_dump(by_alias=True), "replay": {"families": ["true_friction"]}})


def test_probe_script_trains_replays_and_refuses_bad_settings():
    """scripts/probe_ppo.py end to end on a tiny budget: one JSON line with a success rate per budget, the env
    override applied; invalid PPO settings exit non-zero naming the field."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "probe_ppo.py"
    done = subprocess.run([sys.executable, str(script), "PushCube-v1", "l1", "0", "--steps", "2048", "--episodes",
                           "4", "--env", '{"control_mode": "pd_ee_delta_pos"}'], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["env"]["control_mode"] == "pd_ee_delta_pos"
    assert set(result["success_once"]) == {"1024", "2048"}
    assert all(0.0 <= value <= 1.0 for value in result["success_once"].values())
    bad = subprocess.run([sys.executable, str(script), "PushCube-v1", "l1", "0", "--ppo", '{"num_envs": 0}'],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "num_envs" in bad.stderr
    assert "--ppo: num_envs: Input should be greater than 0" in bad.stderr and "Traceback" not in bad.stderr


def test_the_import_heap_is_frozen_once_and_cell_envs_are_still_collected():
    """ManiSkill collects garbage whenever it builds a scene; the first env of a process freezes the heap that
    imports made (so those collections walk only newer objects), later envs freeze nothing more (the count only
    drops, as frozen objects are freed by reference counting), and a finished
    cell's envs are freed. Run in a fresh interpreter, whose heap no other test has touched."""
    import subprocess
    import sys

    script = """
import gc, weakref
import pgsim
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
settings = {"max_episode_steps": 50}
assert gc.get_freeze_count() == 0
first = ManiSkillBatchEnv("PushCube-v1", 1, settings)
frozen = gc.get_freeze_count()
assert frozen > 100_000, frozen
gone = weakref.ref(first.envs[0].unwrapped)
del first
second = ManiSkillBatchEnv("PushCube-v1", 1, settings)
gc.collect()
assert gc.get_freeze_count() <= frozen and gone() is None, (gc.get_freeze_count(), frozen, gone())
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stdout + out.stderr[-2000:]
