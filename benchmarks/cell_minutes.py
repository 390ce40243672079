"""Minutes for one 131,072-step training cell of each ManiSkill task on this machine (default PPO settings, one
torch thread, CPU simulator), plus the replay of that checkpoint under nominal + action_shift (6 variants x 20
episodes), each timed separately. Run with --tasks to pick a subset; cells of different tasks run one at a time."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pgsim.schema.registry import DEFAULT_VARIANTS, MANISKILL_ENV_DEFAULTS
from pgsim.schema.spec import PPOConfig, ResolvedMethod
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
from pgsim.workers.replay import rollout_episodes
from pgsim.workers.train import load_checkpoint, train_segment

METHOD = {"name": "energy", "cost": "energy", "lambda": 0.05, "dr": None}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tasks", default="PushCube-v1,PullCube-v1,PokeCube-v1")
    parser.add_argument("--steps", type=int, default=131072)
    args = parser.parse_args()
    ppo = PPOConfig(checkpoint_every=args.steps)  # one segment: what one train cell of this size runs
    torch.set_num_threads(ppo.torch_threads)
    for task in args.tasks.split(","):
        started = time.perf_counter()
        env = ManiSkillBatchEnv(task, ppo.num_envs, dict(MANISKILL_ENV_DEFAULTS), base_seed=0)
        output = train_segment(env, ppo, ResolvedMethod.model_validate(METHOD), 0, 0, None, lambda row: None)
        trained = time.perf_counter() - started
        del env
        started = time.perf_counter()
        agent = load_checkpoint(output.checkpoint)
        replay_env = ManiSkillBatchEnv(task, 4, dict(MANISKILL_ENV_DEFAULTS), autoreset=False)
        variants = DEFAULT_VARIANTS["nominal"] + DEFAULT_VARIANTS["action_shift"]
        seeds = np.array([episode_seed("minutes", i) for i in range(20 * len(variants))])
        rollout_episodes(agent, replay_env, seeds)  # same episode count; action variants cost the same steps
        replayed = time.perf_counter() - started
        print(f"{task}: train {args.steps:,} steps {trained / 60:.1f} min ({args.steps / trained:.0f} steps/s); "
              f"replay nominal + action_shift ({len(seeds)} episodes) {replayed / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
