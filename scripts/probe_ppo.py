"""Probe PPO settings on one (task, method, seed) outside a study: train, then replay each checkpoint
deterministically on 60 nominal episodes and print success_once per budget as one JSON line.

    python scripts/probe_ppo.py PullCube-v1 l1 0
    python scripts/probe_ppo.py PullCube-v1 l1 0 --ppo '{"init_log_std": -0.5}' \\
        --env '{"control_mode": "pd_ee_delta_pos"}'

A quick way to ask "does this task learn with these settings?" before spending a grid on it; nothing is stored.
Settings are the study spec's `ppo` and `env` fields (validated the same way); the budget is cut at half and full.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from pydantic import ValidationError

from pgsim.schema.registry import METHODS, TASKS, task_info
from pgsim.schema.spec import EnvConfig, PPOConfig
from pgsim.workers.envs import make_env
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.replay import episode_metrics, rollout_episodes
from pgsim.workers.train import load_checkpoint, train_run


def settings(parser: argparse.ArgumentParser, option: str, text: str, model):
    """The --ppo / --env JSON validated by the spec's own model; a bad value is one line naming the field."""
    try:
        return model(**json.loads(text))
    except json.JSONDecodeError as exc:
        parser.error(f"{option}: not a JSON object ({exc.msg} at character {exc.pos})")
    except TypeError:
        parser.error(f"{option}: expected a JSON object such as '{{\"num_envs\": 8}}', got {text!r}")
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(part) for part in first["loc"])
        parser.error(f"{option}: {field}: {first['msg']} (got {first.get('input')!r})")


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

    info = task_info(args.task)
    if info is None:
        parser.error(f"task {args.task!r}: unknown; expected one of {', '.join(TASKS)} or a gym:/maniskill: id")
    try:
        ppo_settings = json.loads(args.ppo)
    except json.JSONDecodeError:
        ppo_settings = None  # settings() below says what is wrong with it
    if isinstance(ppo_settings, dict) and "checkpoint_every" not in ppo_settings:  # checkpoints at steps/2 and steps
        args.ppo = json.dumps({**ppo_settings, "checkpoint_every": args.steps // 2})
    ppo = settings(parser, "--ppo", args.ppo, PPOConfig).model_dump()
    env_settings = settings(parser, "--env", args.env, EnvConfig).resolve(info)
    method = {"name": args.method, **METHODS[args.method]}
    budgets = sorted({args.steps // 2, args.steps})
    started = time.perf_counter()
    checkpoints: dict[int, bytes] = {}
    log: list[dict] = []
    train_run(lambda base_seed: make_env(args.task, env_settings, num_envs=ppo["num_envs"], base_seed=base_seed),
              ppo, method, args.seed, budgets, lambda budget, data: checkpoints.update({budget: data}), log.append)
    replay_env = make_env(args.task, env_settings, num_envs=4, autoreset=False)
    seeds = np.array([episode_seed("probe", i) for i in range(args.episodes)])
    success = {}
    for budget in budgets:
        trajectory = rollout_episodes(load_checkpoint(checkpoints[budget]), replay_env, seeds)
        success[budget] = float(episode_metrics(trajectory, method["cost"], None)["success_once"].mean())
    print(json.dumps({"task": args.task, "method": args.method, "seed": args.seed, "ppo": json.loads(args.ppo),
                      "env": env_settings, "success_once": success,
                      "training_success_last_iteration": log[-1]["success_rate"],
                      "minutes": round((time.perf_counter() - started) / 60, 1)}))


if __name__ == "__main__":
    main()
