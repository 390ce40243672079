import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import result_rows, run_in_process, write_spec

from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec, parse_spec
from pgsim.workers.costs import action_cost
from pgsim.workers.envs.action_channel import ActionChannel
from pgsim.workers.envs.point_mass import GOAL_HIGH, GOAL_LOW, PointMass1D
from pgsim.workers.replay import episode_metrics
from pgsim.workers.train import Agent, compute_gae


def gae_reference(rewards, values, dones, next_value, next_done, gamma, lam):
    """Plain per-env, per-step loop: the definition, for checking the vectorized version."""
    steps, envs = rewards.shape
    advantages = np.zeros((steps, envs))
    for env in range(envs):
        running = 0.0
        for t in reversed(range(steps)):
            if t == steps - 1:
                non_terminal, following = 1.0 - next_done[env], next_value[env]
            else:
                non_terminal, following = 1.0 - dones[t + 1, env], values[t + 1, env]
            delta = rewards[t, env] + gamma * following * non_terminal - values[t, env]
            running = delta + gamma * lam * non_terminal * running
            advantages[t, env] = running
    return advantages


def test_gae_matches_plain_loop_reference():
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(17, 5)), rng.normal(size=(17, 5))
    dones = (rng.random((17, 5)) < 0.2).astype(float)
    next_value, next_done = rng.normal(size=5), np.array([0, 1, 0, 0, 1.0])
    advantages, returns = compute_gae(rewards, values, dones, next_value, next_done, 0.99, 0.95)
    np.testing.assert_allclose(advantages, gae_reference(rewards, values, dones, next_value, next_done, 0.99, 0.95))
    np.testing.assert_allclose(returns, advantages + values)


def test_gae_hand_computed_single_step():
    advantages, _ = compute_gae(np.array([[1.0]]), np.array([[0.5]]), np.zeros((1, 1)), np.array([2.0]),
                                np.array([0.0]), 0.9, 0.95)
    assert advantages[0, 0] == pytest.approx(1.0 + 0.9 * 2.0 - 0.5)


def test_numpy_policy_and_written_out_gaussian_match_torch():
    """The rollout's numpy forward passes equal the torch networks, its log-probs equal the update's, and the
    update's written-out Normal terms equal torch.distributions'."""
    import torch
    from torch.distributions.normal import Normal

    torch.manual_seed(3)
    agent = Agent(35, 8, 64, init_log_std=-0.4)
    with torch.no_grad():
        agent.actor_mean[-1].weight.mul_(100.0)  # a non-trivial mean (the init scales the last layer by 0.01)
        agent.actor_logstd.copy_(torch.linspace(-1.0, 0.5, 8).reshape(1, 8))
    obs = np.random.default_rng(0).normal(size=(16, 35)).astype(np.float32)
    policy = agent.numpy_policy()
    with torch.no_grad():
        x = torch.as_tensor(obs)
        torch_mean, torch_value = agent.actor_mean(x).numpy(), agent.critic(x).numpy()[:, 0]
    assert np.abs(torch_mean).max() > 0.1
    np.testing.assert_allclose(policy.mean(obs), torch_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(policy.value(obs), torch_value, rtol=1e-5, atol=1e-6)

    action, log_prob, value = policy.sample(obs, np.random.default_rng(1))
    np.testing.assert_allclose(value, torch_value, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        terms = agent.gaussian_terms(x, torch.as_tensor(action))
        reference = Normal(agent.actor_mean(x), agent.actor_logstd.expand(16, 8).exp())
        np.testing.assert_allclose(terms[0].numpy(), reference.log_prob(torch.as_tensor(action)).sum(1).numpy(),
                                   rtol=1e-5)
        np.testing.assert_allclose(terms[1].numpy(), reference.entropy().sum(1).numpy(), rtol=1e-6)
    np.testing.assert_allclose(log_prob, terms[0].numpy(), rtol=1e-5, atol=1e-5)

    # the noise is N(0, std) per dimension: 4,096 draws of one observation
    many = np.repeat(obs[:1], 4096, axis=0)
    draws, _, _ = policy.sample(many, np.random.default_rng(2))
    std = np.exp(np.linspace(-1.0, 0.5, 8))
    np.testing.assert_allclose(draws.std(axis=0) / std, 1.0, atol=0.05)
    assert np.all(np.abs(draws.mean(axis=0) - torch_mean[0]) < 4 * std / np.sqrt(4096))


def test_action_costs_hand_computed():
    actions, previous = np.array([[3.0, -4.0]]), np.array([[0.0, -4.0]])
    assert action_cost("norm", actions, previous)[0] == pytest.approx(5.0)
    assert action_cost("l1", actions, previous)[0] == pytest.approx(7.0)
    assert action_cost("energy", actions, previous)[0] == pytest.approx(25.0)
    assert action_cost("delta", actions, previous)[0] == pytest.approx(3.0)
    assert action_cost("none", actions, previous)[0] == 0.0


def drive(env, policy, steps=50):
    env.reset([11] * env.num_envs)
    positions, successes = [], []
    for t in range(steps):
        _, _, _, _, info = env.step(np.full((env.num_envs, 1), policy(t)))
        positions.append(env.position.copy())
        successes.append(info["success"])
    return np.array(positions)[:, 0], np.array(successes)[:, 0]


def test_toy_full_push_crosses_and_overshoots_short_push_holds():
    full_x, full_success = drive(PointMass1D(1, autoreset=False), lambda t: 1.0)
    assert full_success.any() and not full_success[-5:].any() and full_x[-1] > GOAL_HIGH
    short_x, short_success = drive(PointMass1D(1, autoreset=False), lambda t: 1.0 if t < 9 else 0.0)
    assert short_success[-5:].all() and GOAL_LOW <= short_x[-1] <= GOAL_HIGH


def test_toy_event_reward_pays_once_and_autoreset_uses_explicit_seeds():
    env = PointMass1D(2, max_episode_steps=10, base_seed=3)
    first = env.reset()
    total = np.zeros(2)
    for _ in range(9):
        _, reward, _, truncated, info = env.step(np.ones((2, 1)))
        total += reward
    assert not truncated.any()
    _, reward, _, truncated, info = env.step(np.ones((2, 1)))
    assert truncated.all() and "final_obs" in info
    assert env.episode_seeds.tolist() != [0, 0]
    again = PointMass1D(2, max_episode_steps=10, base_seed=3).reset()
    np.testing.assert_array_equal(first, again)


def test_action_channel_noise_depends_on_episode_seed_not_batching():
    def executed(seeds):
        env = ActionChannel(PointMass1D(len(seeds), autoreset=False), noise=0.3, scale=(0.7, 1.3))
        env.reset(seeds)
        return env.perturb(np.full((len(seeds), 1), 0.2))[:, 0]

    together = executed([5, 6, 7])
    alone = [executed([seed])[0] for seed in (5, 6, 7)]
    np.testing.assert_array_equal(together, alone)
    assert len(set(together.tolist())) == 3


def test_stable_and_exploit_metrics_from_trajectories():
    success = np.array([[0, 1, 1, 0, 0, 0, 0, 0],  # transient entry, fast
                        [0, 0, 0, 1, 1, 1, 1, 1]], dtype=bool)  # held over the final five
    trajectory = {"action": np.ones((2, 8, 1)), "reward": np.zeros((2, 8)), "success": success,
                  "torque": np.ones((2, 8, 1)), "joint_velocity": np.ones((2, 8, 1)),
                  "speed": np.array([[0.0, 1.5, 1.5, 1.5, 1.5, 1.5, 1.5, 1.5], [0.3] * 8])}
    metrics = episode_metrics(trajectory, "energy", plausible_speed=0.6)
    assert metrics["success_once"].tolist() == [True, True]
    assert metrics["stable_success"].tolist() == [False, True]
    assert metrics["success_at_end"].tolist() == [False, True]
    assert metrics["exploit"].tolist() == [True, False]
    assert metrics["plausible"].tolist() == [False, True]
    assert metrics["entry_speed"].tolist() == [1.5, 0.3]
    assert metrics["cost_return"].tolist() == [8.0, 8.0]


def run_study_in_process(spec_path, store_root):
    return run_in_process(load_spec(spec_path), store_root)


def test_same_cell_ids_give_bit_identical_rows_on_rerun(tmp_path):
    spec = write_spec(tmp_path, methods="[pg+dr, smooth]", seeds="[3]", budgets="[512, 1024]")
    cells_a, manifests_a = run_study_in_process(spec, tmp_path / "a")
    cells_b, manifests_b = run_study_in_process(spec, tmp_path / "b")
    assert [c.cell_id for c in cells_a] == [c.cell_id for c in cells_b]
    for table in ("episodes", "train_log"):
        rows_a, rows_b = result_rows(tmp_path / "a", table), result_rows(tmp_path / "b", table)
        assert rows_a and rows_a == rows_b
    train = [c for c in cells_a if c.kind == "train"]
    for cell in train:  # checkpoints too: same digest, so same bytes
        assert manifests_a[cell.cell_id].checkpoints == manifests_b[cell.cell_id].checkpoints
    # the two budgets are two segments of one run, with different checkpoints
    assert len(train) == 4 and len({cell.run_id for cell in train}) == 2
    assert len({digest for cell in train for digest in manifests_a[cell.cell_id].checkpoints.values()}) == 4
    episodes = pq.read_table(next((tmp_path / "a" / "episodes").rglob("*.parquet")))
    assert episodes.num_rows == 4 and len(set(episodes.column("episode_seed").to_pylist())) == 4


def test_ppo_runs_on_a_plain_gymnasium_env(tmp_path):
    spec = parse_spec({"study": "gym", "tasks": ["gym:Pendulum-v1"], "methods": ["energy"], "seeds": [0],
                       "budgets": [256], "env": {"max_episode_steps": 40},
                       "ppo": {"num_envs": 4, "num_steps": 64, "update_epochs": 1, "checkpoint_every": 256},
                       "replay": {"episodes": 2}})
    run_in_process(spec, tmp_path)
    rows = result_rows(tmp_path, "episodes")
    assert len(rows) == 2 * (1 + 5)  # nominal + five action_shift variants, two episodes each
    row = dict(rows[0])
    assert row["length"] == 40 and row["action_energy"] > 0 and row["success_once"] is False


def test_trajectories_trace_the_first_episodes_of_every_variant(tmp_path):
    (tmp_path / "plain").mkdir()
    plain = write_spec(tmp_path / "plain", methods="[vanilla]", seeds="[0]", budgets="[512]")
    spec_path = write_spec(tmp_path, methods="[vanilla]", seeds="[0]", budgets="[512]")
    spec_path.write_text(spec_path.read_text().replace("  episodes: 4\n", "  episodes: 4\n  trajectories: 2\n"))
    traced_ids = {c.cell_id for c in expand_cells(load_spec(spec_path)) if c.kind == "replay"}
    plain_ids = {c.cell_id for c in expand_cells(load_spec(plain)) if c.kind == "replay"}
    assert traced_ids.isdisjoint(plain_ids)  # tracing is part of a replay cell's identity
    run_study_in_process(spec_path, tmp_path / "store")
    steps = pq.read_table(next((tmp_path / "store" / "trajectories").rglob("*nominal*/*.parquet"))).to_pylist()
    assert {row["episode"] for row in steps} == {0, 1}
    assert sorted(row["step"] for row in steps if row["episode"] == 0) == list(range(1, 51))
    episodes = {row["episode"]: row for row in pq.read_table(
        next((tmp_path / "store" / "episodes").rglob("*nominal*/*.parquet"))).to_pylist()}
    for episode in (0, 1):
        mine = sorted((row for row in steps if row["episode"] == episode), key=lambda row: row["step"])
        assert any(row["in_goal"] for row in mine) == episodes[episode]["success_once"]
        assert all(row["in_goal"] for row in mine[-5:]) == episodes[episode]["stable_success"]
        inside = [GOAL_LOW <= row["position"] <= GOAL_HIGH for row in mine]
        assert inside == [row["in_goal"] for row in mine]
        # the peak traced speed is the episode's peak speed
        assert max(abs(row["velocity"]) for row in mine) == pytest.approx(episodes[episode]["peak_speed"])
    shift = pq.read_table(next((tmp_path / "store" / "trajectories").rglob("*action_shift*/*.parquet")))
    assert shift.num_rows == 5 * 2 * 50


def test_held_out_nominal_replay_is_the_nominal_conditions_on_other_draws(tmp_path):
    spec_path = write_spec(tmp_path, methods="[vanilla]", seeds="[0]", budgets="[512]")
    spec_path.write_text(spec_path.read_text().replace("[nominal, action_shift]", "[nominal, nominal_heldout]"))
    cells, _ = run_study_in_process(spec_path, tmp_path / "store")
    replays = {c.identity["family"]: c for c in cells if c.kind == "replay"}
    assert set(replays) == {"nominal", "nominal_heldout"}
    episodes = [dict(row) for row in result_rows(tmp_path / "store", "episodes")]
    rows = {family: [r for r in episodes if r["cell_id"] == cell.cell_id] for family, cell in replays.items()}
    nominal, held_out = rows["nominal"], rows["nominal_heldout"]
    assert len(nominal) == len(held_out) == 4 and {r["variant"] for r in held_out} == {"nominal_heldout"}
    # the same checkpoint, no action or physics shift, but episode seeds of its own
    assert {r["train_cell_id"] for r in nominal} == {r["train_cell_id"] for r in held_out}
    assert all(r["shift_scale"] == 1.0 and r["shift_noise"] == 0.0 and r["shift_bias"] == 0.0 and
               r["shift_params"] is None for r in held_out)
    assert {r["episode_seed"] for r in nominal}.isdisjoint({r["episode_seed"] for r in held_out})
