"""The lean stepper is the same simulator as ManiSkill's env.step(), step for step (workers/envs/lean.py).

Two batch envs of one task are built and reset alike; one is stepped by ManiSkill, the other by the lean path, with
the same actions (uniform random ones and a policy's smooth ones, resets from seeds). At every step: the drive
targets and the whole physics state (every link's pose and velocity, every actor's pose and velocity, qpos, qvel)
are bit-identical, and so are observations, rewards, success, termination, truncation and the effort diagnostics.
"""

from __future__ import annotations

import subprocess
import sys

import pgsim  # noqa: F401 - the kernel pins first

# isort: split

import numpy as np
import pytest

from pgsim.schema.spec import ResolvedEnv

pytestmark = [pytest.mark.sim]

pytest.importorskip("mani_skill")

SETTINGS = ResolvedEnv(max_episode_steps=50, control_mode="pd_joint_delta_pos", reward_mode="normalized_dense",
                       sim_backend="cpu")


def physics_state(env) -> np.ndarray:
    """Everything PhysX holds for every slot, as one float64 vector (float32 values, exactly)."""
    import sapien

    parts = []
    for slot in env.envs:
        scene = slot.unwrapped.scene
        articulation = slot.unwrapped.agent.robot._objs[0]
        parts += [articulation.qpos, articulation.qvel, [joint.drive_target[0] for joint in articulation.active_joints]]
        for link in articulation.links:
            parts += [link.entity_pose.p, link.entity_pose.q, link.linear_velocity, link.angular_velocity]
        for actor in scene.actors.values():
            for entity in actor._objs:
                parts += [entity.pose.p, entity.pose.q]
                body = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
                if body is not None:
                    parts += [body.linear_velocity, body.angular_velocity]
    return np.concatenate([np.asarray(part, dtype=np.float64).ravel() for part in parts])


def action_stream(steps: int, slots: int, act_dim: int, seed: int = 0):
    """Slot 0: uniform actions, a third of them outside [-1, 1] (the clip); the others: a randomly initialised
    policy's sampled actions, smooth in time as a learning policy's are."""
    from pgsim.workers.train import Agent

    rng = np.random.default_rng(seed)
    import torch

    torch.manual_seed(seed)
    policy = Agent(35, act_dim, init_log_std=-1.0).numpy_policy()
    drift = np.zeros((slots, act_dim))
    for _ in range(steps):
        drift = 0.8 * drift + 0.2 * rng.uniform(-1.5, 1.5, (slots, act_dim))
        actions = drift + 0.3 * policy.std * rng.standard_normal((slots, act_dim))
        actions[0] = rng.uniform(-1.5, 1.5, act_dim)
        yield actions


def teleport_into_goal(env, slot: int) -> None:
    """Put a slot's object onto its goal (the same on both envs), so success, its reward and termination happen
    often: random actions almost never push the cube there."""
    import sapien

    base = getattr(env, "env", env)
    unwrapped = base.envs[slot].unwrapped
    entity, goal = base._object(slot)._objs[0], unwrapped.goal_region._objs[0]
    x, y = goal.pose.p[:2]
    entity.set_pose(sapien.Pose(p=[float(x), float(y), float(unwrapped.cube_half_size)]))


def compare(task: str, steps: int, physics: dict | None = None, wrap=None, autoreset: bool = True,
            settings: ResolvedEnv = SETTINGS) -> dict:
    from pgsim.workers.envs.lean import LeanManiSkillBatchEnv
    from pgsim.workers.envs.maniskill import ManiSkillBatchEnv

    options = {"base_seed": 11, "autoreset": autoreset, "physics": physics, "record_effort": True}
    reference = ManiSkillBatchEnv(task, 2, settings, **options)
    lean = LeanManiSkillBatchEnv(task, 2, settings, **options)
    unwrapped = lean
    if wrap is not None:
        reference, lean = wrap(reference), wrap(lean)
    seeds = np.array([3, 4])
    assert np.array_equal(reference.reset(seeds), lean.reset(seeds))
    resets, successes = 0, 0
    for step, actions in enumerate(action_stream(steps, 2, reference.act_dim)):
        if step % 40 == 20:
            teleport_into_goal(reference, 1)
            teleport_into_goal(lean, 1)
        want, got = reference.step(actions), lean.step(actions)
        where = f"{task} step {step}"
        assert np.array_equal(want[0], got[0]), f"{where}: observations differ"
        assert np.array_equal(want[1], got[1]), f"{where}: reward {got[1]} vs {want[1]}"
        assert np.array_equal(want[2], got[2]) and np.array_equal(want[3], got[3]), f"{where}: termination"
        for key in want[4]:
            assert np.array_equal(want[4][key], got[4][key], equal_nan=True), f"{where}: info[{key!r}] differs"
        assert set(want[4]) == set(got[4])
        assert np.array_equal(physics_state(reference), physics_state(lean)), f"{where}: physics state differs"
        resets += int((want[2] | want[3]).sum())
        successes += int(np.sum(want[4]["success"]))
        if not autoreset and (want[2] | want[3]).any():
            seeds = seeds + 2
            assert np.array_equal(reference.reset(seeds), lean.reset(seeds))
    ends = [drive.end_effector for drive in unwrapped._drives if drive is not None and drive.end_effector]
    return {"resets": resets, "successes": successes, "ik_failures": sum(end.failures for end in ends)}


@pytest.mark.parametrize("task", ["PushCube-v1", "PullCube-v1", "PokeCube-v1"])
def test_lean_step_is_maniskills_step(task):
    """5,000 slot-steps per task (2 slots x 2,500), ~50 seeded resets each."""
    seen = compare(task, 2500)
    assert seen["resets"] >= 90, seen  # every episode ends in truncation or success and resets from its seed
    if task != "PokeCube-v1":  # (PokeCube's success also needs a static robot, which random actions are not)
        assert seen["successes"] >= 20, seen
    print(f"\n{task}: {seen}")


@pytest.mark.parametrize("physics", [
    {"linear_damping": 2.0, "angular_damping": 2.0},  # friction_proxy
    {"static_friction": 0.1, "dynamic_friction": 0.1},  # true_friction
    {"restitution": 0.9, "bounce_threshold": 0.05},  # restitution with its bounce threshold
    {"size_scale": 1.5},  # geometry
], ids=["friction_proxy", "true_friction", "restitution", "geometry"])
@pytest.mark.parametrize("task", ["PushCube-v1", "PullCube-v1", "PokeCube-v1"])
def test_lean_step_under_physics_families(task, physics):
    """Replay's conditions: no autoreset (the caller resets from seeds), every physics family."""
    compare(task, 200, physics=physics, autoreset=False)


EE_SETTINGS = SETTINGS.model_copy(update={"control_mode": "pd_ee_delta_pos"})


@pytest.mark.parametrize("task", ["PushCube-v1", "PullCube-v1", "PokeCube-v1"])
def test_lean_end_effector_step_is_maniskills_step(task):
    """pd_ee_delta_pos: 2,000 slot-steps per task (2 slots x 1,000). The arm's targets are ManiSkill's
    PDEEPosController's (the base-frame pose, the delta, the same CLIK solve), and the solve's failure path
    (target = the arm's own qpos) is taken and counted: out-of-range actions drive the arm to where IK fails."""
    seen = compare(task, 1000, settings=EE_SETTINGS)
    assert seen["resets"] >= 35, seen
    assert seen["ik_failures"] > 0, seen  # the failure branch ran, and matched ManiSkill's there too
    print(f"\n{task} (pd_ee_delta_pos): {seen}")


@pytest.mark.parametrize("physics", [{"size_scale": 1.5}, {"static_friction": 0.1, "dynamic_friction": 0.1}],
                         ids=["geometry", "true_friction"])
def test_lean_end_effector_step_under_physics_families(physics):
    """A replay's conditions under the end-effector controller: a rebuilt scene (geometry), no autoreset."""
    compare("PokeCube-v1", 200, physics=physics, autoreset=False, settings=EE_SETTINGS)


def test_lean_step_under_the_action_families():
    from pgsim.workers.envs.action_channel import ActionChannel

    compare("PushCube-v1", 300, wrap=lambda env: ActionChannel(env, scale=(0.6, 1.4), noise=0.3, bias=0.1))


def test_fma_is_exact_where_float64_rounding_would_tie():
    """The float32 FMA the norms use: exact on values built to land on a float32 tie after float64 rounding."""
    from fractions import Fraction

    from pgsim.workers.envs.lean import _fma

    rng = np.random.default_rng(5)
    a = rng.standard_normal(20000).astype(np.float32)
    b = rng.standard_normal(20000).astype(np.float32)
    c = (rng.standard_normal(20000) * 10.0 ** rng.integers(-12, 4, 20000)).astype(np.float32)
    got = _fma(a, b, c)
    for x, y, z, r in zip(a[:3000], b[:3000], c[:3000], got[:3000]):
        exact = Fraction(float(x)) * Fraction(float(y)) + Fraction(float(z))
        nearest = np.float32(float(exact))  # may double-round; check the neighbours for the true nearest
        candidates = [np.nextafter(nearest, np.float32(-np.inf)), nearest, np.nextafter(nearest, np.float32(np.inf))]
        best = min(candidates, key=lambda v: (abs(Fraction(float(v)) - exact), int(np.float32(v).view(np.int32)) & 1))
        assert r == best


def test_norm_matches_torch_bit_for_bit():
    import torch

    from pgsim.workers.envs.lean import _norm

    rng = np.random.default_rng(2)
    for dim in (2, 3):
        x = (rng.standard_normal((100000, dim)) * rng.choice([1e-3, 1e-2, 0.1, 1.0], (100000, 1))).astype(np.float32)
        want = torch.linalg.norm(torch.from_numpy(x), axis=1).numpy()
        assert np.array_equal(_norm(x), want)
        naive = np.sqrt((x * x).sum(axis=1))
        assert not np.array_equal(naive, want)  # the plain float32 sum would not do


def test_refuses_other_maniskill_versions_tasks_and_controllers(monkeypatch):
    from pgsim.workers.envs import lean

    with pytest.raises(lean.LeanStepperError, match="covers PushCube-v1, PullCube-v1, PokeCube-v1 under "
                                                    "pd_joint_delta_pos, pd_ee_delta_pos, not PushCube-v1 under "
                                                    "pd_ee_delta_pose"):
        lean.LeanManiSkillBatchEnv("PushCube-v1", 1, SETTINGS.model_copy(update={"control_mode": "pd_ee_delta_pose"}))
    monkeypatch.setattr(lean.metadata, "version", lambda name: "3.0.0b21")
    with pytest.raises(lean.LeanStepperError) as refused:
        lean.LeanManiSkillBatchEnv("PushCube-v1", 1, SETTINGS)
    assert str(refused.value) == ("the lean stepper mirrors mani-skill 3.0.1's task and controller code, but "
                                  "mani-skill 3.0.0b21 is installed: install mani-skill==3.0.1, or set env.stepper: "
                                  "maniskill")


@pytest.mark.parametrize("env, message", [
    ("{stepper: lean, control_mode: pd_ee_delta_pose}", "the lean stepper does not cover PushCube-v1 under "
                                                         "pd_ee_delta_pose"),
    ("{stepper: fast}", "env.stepper"),
])
def test_validate_refuses_a_lean_stepper_it_does_not_cover(tmp_path, env, message):
    spec = tmp_path / "spec.yaml"
    spec.write_text(f"study: s\ntasks: [PushCube-v1]\nmethods: [vanilla]\nseeds: [0]\nbudgets: [32768]\nenv: {env}\n")
    done = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "validate", str(spec)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = [line for line in (done.stdout + done.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and str(spec) in lines[0], lines


def test_the_stepper_is_a_runtime_choice_outside_the_cell_id():
    """Bit-identical results, so the same ids; the cells carry the stepper to the worker as runtime."""
    from pgsim.schema.cells import expand_cells
    from pgsim.schema.spec import parse_spec

    def cells(env: dict, task: str = "PushCube-v1"):
        return expand_cells(parse_spec({"study": "s", "tasks": [task], "methods": ["vanilla"], "seeds": [0],
                                        "budgets": [32768], "env": env, "replay": {"families": ["nominal"]}}))

    default, lean, maniskill = cells({}), cells({"stepper": "lean"}), cells({"stepper": "maniskill"})
    assert [c.cell_id for c in default] == [c.cell_id for c in lean] == [c.cell_id for c in maniskill]
    assert all(c.payload().runtime.stepper == "lean" for c in default + lean)
    assert all(c.payload().runtime.stepper == "maniskill" for c in maniskill)
    assert all("stepper" not in c.identity.get("env", {}) for c in default)
    ee = cells({"control_mode": "pd_ee_delta_pos"})  # covered (the position controller): lean by default
    assert all(c.payload().runtime.stepper == "lean" for c in ee)
    pose = cells({"control_mode": "pd_ee_delta_pose"})  # not covered: ManiSkill's step by default
    assert all(c.payload().runtime.stepper == "maniskill" for c in pose)
    assert all(c.payload().runtime.stepper == "maniskill" for c in cells({}, "maniskill:PickCube-v1"))
    assert all(c.payload().runtime.stepper is None for c in cells({}, "PointMass1D-v0"))


def test_a_replay_row_does_not_depend_on_its_slot_count():
    """max_slots 1..5 give the same rows (the actor runs in identity-fixed blocks); the hazard is real: the same
    observations through the actor at width 1 and 4 differ in the last bit."""
    import torch

    from pgsim.schema.cells import expand_cells
    from pgsim.schema.spec import parse_spec
    from pgsim.schema.tables import TIMING_COLUMNS
    from pgsim.workers.replay import replay_checkpoint
    from pgsim.workers.train import Agent

    spec = parse_spec({"study": "slots", "tasks": ["PushCube-v1"], "methods": ["vanilla"], "seeds": [0],
                       "budgets": [32768], "replay": {"families": ["action_shift"], "episodes": 5},
                       "env": {"max_episode_steps": 12}})
    cell = next(cell for cell in expand_cells(spec) if cell.kind == "replay")
    torch.manual_seed(0)
    agent = Agent(35, 8, init_log_std=-1.0)
    with torch.no_grad():  # a policy that moves the arm, so a last-bit action difference would reach the rows
        for module in agent.actor_mean:
            if isinstance(module, torch.nn.Linear):
                module.weight.mul_(30.0)
    timing = set(TIMING_COLUMNS["episodes"])
    rows = {slots: [{k: v for k, v in row.items() if k not in timing}
                    for row in replay_checkpoint(agent, cell.payload(), max_slots=slots)] for slots in (1, 2, 3, 4, 5)}
    assert all(rows[slots] == rows[4] for slots in rows)
    observations = np.random.default_rng(0).standard_normal((4, 35)).astype(np.float32)
    policy = agent.numpy_policy()
    one_by_one = np.concatenate([policy.mean(observations[i:i + 1]) for i in range(4)])
    assert not np.array_equal(one_by_one, policy.mean(observations))
    assert np.array_equal(policy.mean(observations[:1], width=4), policy.mean(observations)[:1])
