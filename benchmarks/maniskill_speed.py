"""ManiSkill3 worker speed, each ratio measured side by side in one process on the same task and control mode.

1. PPO training steps/s vs the raw simulator stepping the same batch env with random actions (goal >= 0.85).
2. Replay episodes/s vs the raw simulator running the same episodes (same seeds, same length) (goal >= 0.9).
3. Two train cells on the 2-core local Ray cluster: aggregate env steps/s vs one cell alone (goal >= 1.7).

Scene builds happen before each timer starts, on both sides of a ratio, and the process is warmed up first:
torch imports its compiler stack (~1.6 s) the first time an optimizer is built, a one-off per worker process that
a 131k-step cell amortises but a short benchmark would charge to PPO.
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


class RawStepper:
    """The bare ManiSkill envs (no pgsim wrapper): random actions, a seeded reset when an episode ends."""

    def __init__(self, env: ManiSkillBatchEnv):
        self.env, self.rng, self.step_index, self.seconds = env, np.random.default_rng(0), 0, 0.0
        for index, gym_env in enumerate(env.envs):
            gym_env.reset(seed=index)

    def run(self, steps: int) -> None:
        started = time.perf_counter()
        for _ in range(steps // self.env.num_envs):
            self.step_index += 1
            for index, gym_env in enumerate(self.env.envs):
                action = self.rng.uniform(-1, 1, size=self.env.act_dim).astype(np.float32)
                _, _, terminated, truncated, _ = gym_env.step(action)
                if bool(terminated.any()) or bool(truncated.any()):
                    gym_env.reset(seed=1000 * self.step_index + index)
        self.seconds += time.perf_counter() - started


def warm_up() -> None:
    torch.optim.Adam(torch.nn.Linear(1, 1).parameters())


def compare_training(task: str, steps: int) -> None:
    """Interleaved: after every PPO iteration the raw side steps as many env steps on its own copy of the batch
    env, so load from anything else on the machine hits both sides alike."""
    ppo = PPOConfig().model_dump()
    torch.set_num_threads(ppo["torch_threads"])
    warm_up()
    env = ManiSkillBatchEnv(task, ppo["num_envs"], SETTINGS, base_seed=0)
    env.reset()
    raw = RawStepper(ManiSkillBatchEnv(task, ppo["num_envs"], SETTINGS, base_seed=1))
    batch = ppo["num_envs"] * ppo["num_steps"]
    started = time.perf_counter()
    train_ppo(env, ppo, METHOD, 0, [steps], lambda budget, data: None, lambda row: raw.run(batch))
    ppo_s = time.perf_counter() - started - raw.seconds
    trained, raw_rate = steps / ppo_s, steps / raw.seconds
    print(f"{task} training: PPO {trained:.0f} steps/s vs raw simulator {raw_rate:.0f} steps/s "
          f"(random actions, {ppo['num_envs']} envs, {steps} steps, interleaved per iteration) "
          f"-> ratio {trained / raw_rate:.2f} (goal >= 0.85)")


def compare_replay(task: str, episodes: int, slots: int = 4) -> None:
    torch.manual_seed(0)
    env = ManiSkillBatchEnv(task, slots, SETTINGS, autoreset=False)
    agent = Agent(env.obs_dim, env.act_dim, 64)
    seeds = np.array([episode_seed("bench", i) for i in range(episodes)])
    env.reset(seeds[:slots])  # warm up once on both sides
    rng = np.random.default_rng(0)
    replay_s = raw_s = 0.0
    for start in range(0, episodes, slots):  # interleaved per batch of episodes, same seeds, same length
        batch = seeds[start:start + slots]
        started = time.perf_counter()
        rollout_episodes(agent, env, batch)
        replay_s += time.perf_counter() - started
        started = time.perf_counter()
        slots_used = env.envs[:len(batch)]
        for gym_env, seed in zip(slots_used, batch):  # the bare ManiSkill envs, stepped in the batch's order
            gym_env.reset(seed=int(seed))
        for _ in range(env.max_episode_steps):
            for gym_env in slots_used:
                gym_env.step(rng.uniform(-1, 1, size=env.act_dim).astype(np.float32))
        raw_s += time.perf_counter() - started
    print(f"{task} replay: {episodes / replay_s:.2f} episodes/s vs raw simulator {episodes / raw_s:.2f} episodes/s "
          f"(same {episodes} seeds, 50 steps) -> ratio {raw_s / replay_s:.2f} (goal >= 0.9)")


def compare_two_cells(task: str, steps: int) -> None:
    import ray

    ppo = PPOConfig().model_dump()

    def one_cell(seed: int, budget: int) -> tuple[float, float]:
        """Training start and end times (scene builds before the clock, as on the other ratios)."""
        torch.set_num_threads(ppo["torch_threads"])
        warm_up()
        env = ManiSkillBatchEnv(task, ppo["num_envs"], SETTINGS, base_seed=seed)
        env.reset()
        started = time.time()
        train_ppo(env, ppo, METHOD, seed, [budget], lambda budget, data: None, lambda row: None)
        return started, time.time()

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(one_cell)
    ray.get([remote.remote(98, ppo["num_envs"] * ppo["num_steps"]), remote.remote(99, ppo["num_envs"] * ppo["num_steps"])])  # start both workers before timing
    started, finished = ray.get(remote.remote(0, steps))
    alone = steps / (finished - started)
    spans = ray.get([remote.remote(1, steps), remote.remote(2, steps)])
    together = 2 * steps / (max(end for _, end in spans) - min(start for start, _ in spans))
    ray.shutdown()
    print(f"{task} two cells on the 2-core local cluster: {together:.0f} steps/s aggregate vs {alone:.0f} alone "
          f"-> ratio {together / alone:.2f} (goal >= 1.7; torch threads 1 per cell)")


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
