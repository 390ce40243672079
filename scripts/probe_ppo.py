"""Probe PPO settings on one (task, method, seed) outside a study: train, then replay each checkpoint
deterministically on 60 nominal episodes and print success_once per budget as one JSON line.

    python scripts/probe_ppo.py PullCube-v1 l1 0
    python scripts/probe_ppo.py PullCube-v1 l1 0 --ppo '{"init_log_std": -0.5}' --env '{"control_mode": "pd_ee_delta_pos"}'

A quick way to ask "does this task learn with these settings?" before spending a grid on it; nothing is stored.
Settings are the study spec's `ppo` and `env` fields (validated the same way); the budget is cut at half and full.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from pgsim.schema.registry import MANISKILL_ENV_DEFAULTS, METHODS
from pgsim.schema.spec import EnvConfig, PPOConfig
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
from pgsim.workers.replay import rollout_episodes
from pgsim.workers.train import load_checkpoint, train_ppo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("task")
    parser.add_argument("method", choices=sorted(METHODS))
    parser.add_argument("seed", type=int)
    parser.add_argument("--steps", type=int, default=131072)
    parser.add_argument("--ppo", default="{}", help="JSON object of PPO settings (the spec's ppo field)")
    parser.add_argument("--env", default="{}", help="JSON object of env settings (the spec's env field)")
    parser.add_argument("--episodes", type=int, default=60)
    args = parser.parse_args()

    ppo = PPOConfig(**json.loads(args.ppo)).model_dump()
    env_settings = EnvConfig(**json.loads(args.env)).resolve(MANISKILL_ENV_DEFAULTS)
    method = {"name": args.method, **METHODS[args.method]}
    budgets = sorted({args.steps // 2, args.steps})
    started = time.perf_counter()
    env = ManiSkillBatchEnv(args.task, ppo["num_envs"], env_settings, base_seed=args.seed)
    checkpoints: dict[int, bytes] = {}
    log: list[dict] = []
    train_ppo(env, ppo, method, args.seed, budgets, lambda budget, data: checkpoints.update({budget: data}),
              log.append)
    del env
    replay_env = ManiSkillBatchEnv(args.task, 4, env_settings, autoreset=False)
    seeds = np.array([episode_seed("probe", i) for i in range(args.episodes)])
    success = {budget: float(rollout_episodes(load_checkpoint(checkpoints[budget]), replay_env, seeds)["success"]
                             .astype(bool).any(axis=1).mean()) for budget in budgets}
    print(json.dumps({"task": args.task, "method": args.method, "seed": args.seed, "ppo": json.loads(args.ppo),
                      "env": env_settings, "success_once": success,
                      "training_success_last_iteration": log[-1]["success_rate"],
                      "minutes": round((time.perf_counter() - started) / 60, 1)}))


if __name__ == "__main__":
    main()
