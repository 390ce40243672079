"""ManiSkill3 worker speed, each ratio measured side by side in one process on the same task and control mode.

1. PPO training steps/s vs the raw simulator stepping the same batch env with random actions (goal >= 0.85).
2. Replay episodes/s vs the raw simulator running the same episodes (same seeds, same length) (goal >= 0.9).
3. Two train cells on the 2-core local Ray cluster: aggregate env steps/s vs one cell alone (goal >= 1.7).

Scene builds happen before each timer starts, on both sides of a ratio.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import torch

from pgsim.schema.registry import MANISKILL_ENV_DEFAULTS
from pgsim.schema.spec import PPOConfig
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
from pgsim.workers.replay import rollout_episodes
from pgsim.workers.train import Agent, train_ppo

SETTINGS = dict(MANISKILL_ENV_DEFAULTS)
METHOD = {"name": "energy", "cost": "energy", "lambda": 0.05, "dr": None}


def raw_steps_per_s(env: ManiSkillBatchEnv, steps: int) -> float:
    """The bare ManiSkill envs (no pgsim wrapper): random actions, a seeded reset when an episode ends."""
    rng = np.random.default_rng(0)
    for index, gym_env in enumerate(env.envs):
        gym_env.reset(seed=index)
    started = time.perf_counter()
    for step in range(steps // env.num_envs):
        for index, gym_env in enumerate(env.envs):
            _, _, terminated, truncated, _ = gym_env.step(rng.uniform(-1, 1, size=env.act_dim).astype(np.float32))
            if bool(terminated.any()) or bool(truncated.any()):
                gym_env.reset(seed=1000 * step + index)
    return steps / (time.perf_counter() - started)


def ppo_steps_per_s(env: ManiSkillBatchEnv, ppo: dict, steps: int) -> float:
    started = time.perf_counter()
    train_ppo(env, ppo, METHOD, 0, [steps], lambda budget, data: None, lambda row: None)
    return steps / (time.perf_counter() - started)


def compare_training(task: str, steps: int) -> None:
    ppo = PPOConfig().model_dump()
    torch.set_num_threads(ppo["torch_threads"])
    env = ManiSkillBatchEnv(task, ppo["num_envs"], SETTINGS, base_seed=0)
    raw = raw_steps_per_s(env, steps)
    trained = ppo_steps_per_s(env, ppo, steps)
    print(f"{task} training: PPO {trained:.0f} steps/s vs raw simulator {raw:.0f} steps/s "
          f"(random actions, {ppo['num_envs']} envs, {steps} steps) -> ratio {trained / raw:.2f} (goal >= 0.85)")


def compare_replay(task: str, episodes: int, slots: int = 4) -> None:
    torch.manual_seed(0)
    env = ManiSkillBatchEnv(task, slots, SETTINGS, autoreset=False)
    agent = Agent(env.obs_dim, env.act_dim, 64)
    seeds = np.array([episode_seed("bench", i) for i in range(episodes)])
    env.reset(seeds[:slots])  # warm up once on both sides
    started = time.perf_counter()
    rollout_episodes(agent, env, seeds)
    replay_s = time.perf_counter() - started
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for start in range(0, episodes, slots):  # the bare ManiSkill envs, same seeds, same length
        for gym_env, seed in zip(env.envs, seeds[start:start + slots]):
            gym_env.reset(seed=int(seed))
            for _ in range(env.max_episode_steps):
                gym_env.step(rng.uniform(-1, 1, size=env.act_dim).astype(np.float32))
    raw_s = time.perf_counter() - started
    print(f"{task} replay: {episodes / replay_s:.2f} episodes/s vs raw simulator {episodes / raw_s:.2f} episodes/s "
          f"(same {episodes} seeds, 50 steps) -> ratio {raw_s / replay_s:.2f} (goal >= 0.9)")


def compare_two_cells(task: str, steps: int) -> None:
    import ray

    ppo = PPOConfig().model_dump()

    def one_cell(seed: int) -> float:
        torch.set_num_threads(ppo["torch_threads"])
        env = ManiSkillBatchEnv(task, ppo["num_envs"], SETTINGS, base_seed=seed)
        return ppo_steps_per_s(env, ppo, steps)

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(one_cell)
    ray.get(remote.remote(99))  # start a worker process before timing
    started = time.perf_counter()
    ray.get(remote.remote(0))
    alone = steps / (time.perf_counter() - started)
    started = time.perf_counter()
    ray.get([remote.remote(1), remote.remote(2)])
    together = 2 * steps / (time.perf_counter() - started)
    ray.shutdown()
    print(f"{task} two cells on the 2-core local cluster: {together:.0f} steps/s aggregate vs {alone:.0f} alone "
          f"-> ratio {together / alone:.2f} (goal >= 1.7; includes each cell's scene builds)")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--steps", type=int, default=8192)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--skip-ray", action="store_true")
    args = parser.parse_args()
    compare_training(args.task, args.steps)
    compare_replay(args.task, args.episodes)
    if not args.skip_ray:
        compare_two_cells(args.task, args.steps)


if __name__ == "__main__":
    main()
