"""`replay.policy: mean | sample` and `replay.horizon: full | until_success` (docs/spec.md, "Replay settings")."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from conftest import result_rows, run_in_process, write_spec
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.workers.envs.point_mass import PointMass1D
from pgsim.workers.replay import episode_lengths, episode_metrics, rollout_episodes
from pgsim.workers.train import Agent

pytestmark = [pytest.mark.slow]


def spec_with(tmp_path, replay_lines: str = "", name: str = "tiny"):
    folder = tmp_path / name
    folder.mkdir()
    path = write_spec(folder, methods="[vanilla]", seeds="[0]", budgets="[512]")
    path.write_text(path.read_text().replace("  episodes: 4\n", "  episodes: 4\n" + replay_lines))
    return path


def ids(path, kind: str) -> set[str]:
    return {cell.cell_id for cell in expand_cells(load_spec(path)) if cell.kind == kind}


def test_the_defaults_leave_every_id_as_it_was_and_other_values_enter_the_replay_identity(tmp_path):
    plain = spec_with(tmp_path)
    explicit = spec_with(tmp_path, "  policy: mean\n  horizon: full\n", "explicit")
    sampled = spec_with(tmp_path, "  policy: sample\n", "sampled")
    stopped = spec_with(tmp_path, "  horizon: until_success\n", "stopped")
    assert ids(explicit, "replay") == ids(plain, "replay")
    for path, key, value in ((sampled, "policy", "sample"), (stopped, "horizon", "until_success")):
        assert ids(path, "train") == ids(plain, "train")  # the train cells are shared
        assert ids(path, "replay").isdisjoint(ids(plain, "replay"))
        replays = [cell.identity for cell in expand_cells(load_spec(path)) if cell.kind == "replay"]
        assert all(identity[key] == value for identity in replays)
    defaults = [cell.identity for cell in expand_cells(load_spec(plain)) if cell.kind == "replay"]
    assert not any("policy" in identity or "horizon" in identity for identity in defaults)


@pytest.mark.parametrize("line, expected", [
    ("  policy: greedy\n", "replay.policy: unknown replay policy 'greedy'; expected one of mean, sample"),
    ("  horizon: first_success\n",
     "replay.horizon: unknown replay horizon 'first_success'; expected one of full, until_success"),
])
def test_an_unknown_replay_setting_is_one_line_naming_the_allowed_values_and_exit_2(tmp_path, line, expected):
    path = spec_with(tmp_path, line)
    result = CliRunner().invoke(app, ["validate", str(path)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{path}: {expected}"), lines


def constant_push(force: float, log_std: float = 0.0) -> Agent:
    """A policy whose mean action is `force` whatever it sees (the toy's full push crosses the goal and
    overshoots it, docs/results.md, "The toy")."""
    agent = Agent(3, 1, init_log_std=log_std)
    with torch.no_grad():
        agent.actor_mean[-1].weight.zero_()
        agent.actor_mean[-1].bias.fill_(force)
    return agent.eval()


SEEDS = np.array([11, 12, 13, 14, 15])


def test_sampled_actions_are_seeded_by_the_episode_alone_and_the_mean_policy_is_unchanged():
    agent = constant_push(0.3, log_std=-1.0)
    mean = rollout_episodes(agent, PointMass1D(5, autoreset=False), SEEDS)
    assert np.all(mean["action"] == np.float64(np.float32(0.3)))  # the deterministic mean, as before
    sampled = rollout_episodes(agent, PointMass1D(5, autoreset=False), SEEDS, policy_mode="sample")
    again = rollout_episodes(agent, PointMass1D(2, autoreset=False), SEEDS, policy_mode="sample")  # other batches
    np.testing.assert_array_equal(sampled["action"], again["action"])
    noise = sampled["action"] - mean["action"]
    assert np.all(np.abs(noise) > 0) and 0.2 < noise.std() < 0.6  # std exp(-1) ~ 0.37
    assert len({tuple(episode[:, 0]) for episode in sampled["action"]}) == 5  # each episode its own draws


def test_until_success_ends_each_episode_at_its_first_success_and_measures_the_steps_it_ran():
    agent = constant_push(1.0)  # crosses the goal: success once, never stable
    full_run = rollout_episodes(agent, PointMass1D(5, autoreset=False), SEEDS)
    full = episode_metrics(full_run, "energy", plausible_speed=0.6)
    stopped_run = rollout_episodes(agent, PointMass1D(2, autoreset=False), SEEDS, stop_at_success=True)
    stopped = episode_metrics(stopped_run, "energy", plausible_speed=0.6, stop_at_success=True)
    lengths = np.argmax(full_run["success"], axis=1) + 1
    one_env = PointMass1D(5, autoreset=False)
    one_batch = rollout_episodes(agent, one_env, SEEDS, stop_at_success=True)
    assert (one_env.elapsed == lengths.max()).all() and lengths.max() < 50  # stopped once all its episodes ended
    for key, values in episode_metrics(one_batch, "energy", 0.6, stop_at_success=True).items():
        np.testing.assert_array_equal(values, stopped[key], err_msg=key)  # batches that stopped apart: padded
    recomputed = episode_metrics(full_run, "energy", plausible_speed=0.6, stop_at_success=True)
    for key, values in stopped.items():  # ... and what they skipped was never read
        np.testing.assert_array_equal(values, recomputed[key], err_msg=key)
    assert full["success_once"].all() and not full["stable_success"].any() and (full["length"] == 50).all()
    assert stopped["length"].tolist() == lengths.tolist() and (lengths < 50).all()
    assert stopped["success_once"].all() and stopped["success_at_end"].all()  # the last step run is the success
    assert not stopped["stable_success"].any()
    for episode, length in enumerate(lengths):
        np.testing.assert_allclose(stopped["task_return"][episode], full_run["reward"][episode, :length].sum())
        np.testing.assert_allclose(stopped["peak_speed"][episode], full_run["speed"][episode, :length].max())
    np.testing.assert_allclose(stopped["cost_return"], lengths * 1.0)  # energy of a unit action, per step run
    np.testing.assert_allclose(stopped["action_energy"], 1.0)


def test_until_success_stable_holds_only_where_the_window_is_the_success_step():
    success = np.array([[1, 1, 1, 1, 1, 1, 1, 1],  # in the goal from its first step: stops there, L = 1
                        [0, 0, 0, 1, 1, 1, 1, 1],  # held over the final five under the full horizon
                        [0, 0, 0, 0, 0, 0, 0, 0]], dtype=bool)  # never: runs the whole horizon
    trajectory = {"action": np.ones((3, 8, 1)), "reward": np.arange(24.0).reshape(3, 8), "success": success,
                  "torque": np.ones((3, 8, 1)), "joint_velocity": np.ones((3, 8, 1)), "speed": np.full((3, 8), 0.3)}
    full = episode_metrics(trajectory, "energy", plausible_speed=0.6)
    stopped = episode_metrics(trajectory, "energy", plausible_speed=0.6, stop_at_success=True)
    assert episode_lengths(success).tolist() == [1, 4, 8] == stopped["length"].tolist()
    assert full["stable_success"].tolist() == [True, True, False]
    assert stopped["stable_success"].tolist() == [True, False, False]
    assert stopped["success_at_end"].tolist() == [True, True, False]
    assert stopped["task_return"].tolist() == [0.0, 8 + 9 + 10 + 11, sum(range(16, 24))]
    assert stopped["plausible"].tolist() == [True, False, False]


def test_a_toy_study_under_both_settings_runs_and_writes_the_steps_it_ran(tmp_path):
    path = spec_with(tmp_path, "  policy: sample\n  horizon: until_success\n  trajectories: 2\n")
    run_in_process(load_spec(path), tmp_path / "a")
    run_in_process(load_spec(path), tmp_path / "b")
    rows = result_rows(tmp_path / "a", "episodes")
    assert rows and rows == result_rows(tmp_path / "b", "episodes")  # sampled replays are bit-reproducible
    episodes = [dict(row) for row in rows]
    assert len(episodes) == 4 * 6 and any(row["success_once"] for row in episodes)
    for row in episodes:  # an episode that succeeded ran to its success, the others the whole horizon
        assert row["success_at_end"] == row["success_once"]
        assert (row["length"] < 50) if row["success_once"] else (row["length"] == 50)
    traced = pq.read_table(next((tmp_path / "a" / "trajectories").rglob("*nominal*/*.parquet"))).to_pylist()
    lengths = {row["episode"]: row["length"] for row in episodes if row["variant"] == "nominal"}
    for episode in (0, 1):
        assert max(row["step"] for row in traced if row["episode"] == episode) == lengths[episode]


def test_the_report_header_names_the_replay_settings_of_the_stored_spec(tmp_path):
    from pgsim.analysis.replay_settings import replay_settings_text
    from pgsim.analysis.report import build_report
    from pgsim.store.files import Store
    from pgsim.store.synthetic import write_synthetic_store

    root = str(tmp_path / "store")
    write_synthetic_store(root, tasks=["PushCube-v1"], seeds=range(2), episodes=4, train_iterations=2)
    store = Store(root)
    assert replay_settings_text(store, "synthetic").startswith("unknown")  # no stored spec: said, not guessed
    store.write_bytes(store.paths.study_spec("synthetic"), b"study: synthetic\nreplay: {episodes: 4}\n")
    assert replay_settings_text(store, "synthetic").startswith("policy mean (the policy's deterministic mean action); "
                                                               "horizon full")
    store.write_bytes(store.paths.study_spec("synthetic"),
                      b"study: synthetic\nreplay: {policy: sample, horizon: until_success}\n")
    header = build_report(store, "synthetic").html.split("</table>", 1)[0]
    assert ("<td>Replay</td><td>policy sample (actions drawn from the policy, noise seeded by each episode&#x27;s "
            "seed); horizon until_success (each episode ends at its first success); every table and figure</td>"
            in header)


def test_other_settings_draw_the_default_replays_episodes_so_a_comparison_is_paired(tmp_path):
    """Replays under sample and sample + until_success both draw the very episodes of the default replay of their
    checkpoint: the same episode seeds and noise streams, so event success (which stopping cannot change) is equal
    episode by episode. (Sampled actions: the tiny vanilla run's mean policy reaches the goal in no episode.)"""
    from pgsim.schema.cells import draw_id

    plain = spec_with(tmp_path)
    sampled = spec_with(tmp_path, "  policy: sample\n", "sampled")
    stopped = spec_with(tmp_path, "  policy: sample\n  horizon: until_success\n", "stopped")
    by_key = {}
    for path in (plain, sampled, stopped):
        for cell in expand_cells(load_spec(path)):
            if cell.kind == "replay":
                by_key.setdefault((cell.identity["train_cell_id"], cell.identity["family"]), []).append(cell)
    for default, *others in by_key.values():
        assert draw_id(default.cell_id, default.identity) == default.cell_id  # the default draws from its own id
        for other in others:
            assert other.identity["paired_draws"] and draw_id(other.cell_id, other.identity) == default.cell_id
    outcome = {}
    for path in (sampled, stopped):
        run_in_process(load_spec(path), tmp_path / f"{path.parent.name}-store")
        outcome[path] = sorted((row["train_cell_id"], row["variant"], row["episode"], row["episode_seed"],
                                row["success_once"])
                               for row in map(dict, result_rows(tmp_path / f"{path.parent.name}-store", "episodes")))
    assert outcome[sampled] == outcome[stopped] and any(entry[-1] for entry in outcome[sampled])
