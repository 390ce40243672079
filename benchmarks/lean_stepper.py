"""The lean stepper vs ManiSkill's env.step(), each ratio measured side by side in one run (alternated rounds).

1. step(): lean vs ManiSkill on the same actions, each task (pd_joint_delta_pos, or --control-mode
   pd_ee_delta_pos), 4 slots, no autoreset (seeded resets outside the timers): goal >= 3x.
2. lean step() vs the bare physics floor (the time the same lean steps spend in `scene.px.step()` x sim/control):
   goal >= 0.6.
3. PPO training env steps/s (train_segment, the default 16 x 64 batch), lean vs ManiSkill: goal >= 2.5x.
4. Replay episodes/s (rollout_episodes, 4 slots, 50-step episodes), lean vs ManiSkill: goal >= 2.5x.
5. `pgsim plan` of the paper's studies under that controller: core-hours with every task on ManiSkill's step vs
   the lean stepper, from the rates measured in 3 and 4 (the joint-control studies, or paper-131k-ee).

    .venv/bin/python benchmarks/lean_stepper.py [--control-mode pd_ee_delta_pos] [--steps 400] [--rounds 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pgsim  # noqa: F401 - the kernel pins first

# isort: split

import numpy as np
import torch

from pgsim.orchestrator.estimate import Measured, estimate_studies
from pgsim.schema.spec import PPOConfig, ResolvedEnv, ResolvedMethod, load_spec
from pgsim.workers.envs.lean import LeanManiSkillBatchEnv
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
from pgsim.workers.replay import rollout_episodes
from pgsim.workers.train import Agent, train_segment

TASKS = ("PushCube-v1", "PullCube-v1", "PokeCube-v1")
SETTINGS = ResolvedEnv(max_episode_steps=50, control_mode="pd_joint_delta_pos", reward_mode="normalized_dense",
                       sim_backend="cpu")
ENVS = {"maniskill": ManiSkillBatchEnv, "lean": LeanManiSkillBatchEnv}
METHOD = ResolvedMethod.model_validate({"name": "energy", "cost": "energy", "lambda": 0.05, "dr": None})
PAPER = ("paper-131k", "budget-262k", "selection-65k", "energy-sweep", "dr-tuning")
STUDIES = {"pd_joint_delta_pos": PAPER, "pd_ee_delta_pos": ("paper-131k-ee",)}


class FloorTimed(LeanManiSkillBatchEnv):
    """The lean env, counting the seconds its substeps spend inside PhysX."""

    physics_seconds = 0.0

    def _simulate(self, px) -> None:
        started = time.perf_counter()
        super()._simulate(px)
        FloorTimed.physics_seconds += time.perf_counter() - started


def step_seconds(kind: str, task: str, steps: int, env=None) -> tuple[float, object]:
    env = env or ENVS[kind](task, 4, SETTINGS, autoreset=False)
    rng, seconds, episode = np.random.default_rng(0), 0.0, 0
    for _ in range(0, steps, 50):
        env.reset(np.arange(4) + 4 * episode)
        episode += 1
        actions = rng.uniform(-1, 1, (50, 4, env.act_dim))
        started = time.perf_counter()
        for action in actions:
            env.step(action)
        seconds += time.perf_counter() - started
    return seconds / (steps * 4), env


def train_rate(kind: str, task: str, steps: int) -> float:
    torch.manual_seed(0)
    ppo = PPOConfig(checkpoint_every=steps)
    env = ENVS[kind](task, ppo.num_envs, SETTINGS, base_seed=1)
    started = time.perf_counter()
    train_segment(env, ppo, METHOD, 0, 0, None, lambda row: None)
    return steps / (time.perf_counter() - started)


def replay_seconds(kind: str, task: str, episodes: int) -> float:
    torch.manual_seed(0)
    env = ENVS[kind](task, 4, SETTINGS, autoreset=False)
    agent = Agent(env.obs_dim, env.act_dim)
    started = time.perf_counter()
    rollout_episodes(agent, env, np.arange(episodes), policy_width=4)
    return (time.perf_counter() - started) / episodes


def core_hours(stepper: str, train: dict, replay: dict, studies: tuple[str, ...]) -> tuple[float, int]:
    dags = Path(__file__).resolve().parents[1] / "dags"
    specs = []
    for name in studies:
        spec = load_spec(dags / f"{name}.yaml")
        if stepper == "maniskill":
            spec = spec.model_copy(update={"env": spec.env.model_copy(update={"stepper": "maniskill"})})
        specs.append(spec)
    measured_train = {task: Measured(rate, 1, 1, 1) for task, rate in train.items()}
    measured_replay = {task: Measured(seconds, 1, 1, 1) for task, seconds in replay.items()}
    plan = estimate_studies(specs, set(), measured_train, measured_replay)
    return plan.distinct.core_seconds / 3600, plan.distinct.total


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=400, help="control steps per slot and round for ratio 1")
    parser.add_argument("--train-steps", type=int, default=4096)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--control-mode", choices=sorted(STUDIES), default="pd_joint_delta_pos")
    args = parser.parse_args()
    global SETTINGS
    SETTINGS = SETTINGS.model_copy(update={"control_mode": args.control_mode})
    torch.set_num_threads(1)
    rates: dict[str, dict[str, dict[str, float]]] = {"train": {"maniskill": {}, "lean": {}},
                                                      "replay": {"maniskill": {}, "lean": {}}}
    for task in TASKS:
        step = {"maniskill": [], "lean": [], "floor": []}
        envs: dict[str, object] = {"maniskill": None, "lean": None}
        floor_env = FloorTimed(task, 4, SETTINGS, autoreset=False)
        for _ in range(args.rounds):
            for kind in ("maniskill", "lean"):
                seconds, envs[kind] = step_seconds(kind, task, args.steps, envs[kind])
                step[kind].append(seconds)
            FloorTimed.physics_seconds = 0.0
            seconds, _ = step_seconds("lean", task, args.steps, floor_env)
            step["floor"].append(FloorTimed.physics_seconds / (args.steps * 4) / seconds)
        train = {kind: [] for kind in ENVS}
        replay = {kind: [] for kind in ENVS}
        for _ in range(args.rounds):
            for kind in ENVS:
                train[kind].append(train_rate(kind, task, args.train_steps))
                replay[kind].append(replay_seconds(kind, task, args.episodes))
        median = {name: float(np.median(values)) for name, values in {**step}.items()}
        for kind in ENVS:
            rates["train"][kind][task] = float(np.median(train[kind]))
            rates["replay"][kind][task] = float(np.median(replay[kind]))
        print(f"{task}: step() ManiSkill {median['maniskill'] * 1e3:.3f} ms, lean {median['lean'] * 1e3:.3f} ms per "
              f"slot-step: {median['maniskill'] / median['lean']:.2f}x (goal >= 3); physics floor / lean step "
              f"{median['floor']:.2f} (goal >= 0.6)")
        print(f"  PPO training: ManiSkill {rates['train']['maniskill'][task]:.0f}, lean "
              f"{rates['train']['lean'][task]:.0f} env steps/s: "
              f"{rates['train']['lean'][task] / rates['train']['maniskill'][task]:.2f}x (goal >= 2.5)")
        print(f"  replay: ManiSkill {1 / rates['replay']['maniskill'][task]:.1f}, lean "
              f"{1 / rates['replay']['lean'][task]:.1f} episodes/s: "
              f"{rates['replay']['maniskill'][task] / rates['replay']['lean'][task]:.2f}x (goal >= 2.5)")
    # A plan's rates are per task, not per controller: each controller's own studies are planned at its rates.
    studies = STUDIES[args.control_mode]
    before, cells = core_hours("maniskill", rates["train"]["maniskill"], rates["replay"]["maniskill"], studies)
    after, _ = core_hours("lean", rates["train"]["lean"], rates["replay"]["lean"], studies)
    print(f"pgsim plan of {', '.join(studies)} ({cells:,} distinct cells): {before:.1f} core-hours on ManiSkill's "
          f"step, {after:.1f} on the lean stepper ({before / after:.2f}x), at the rates measured above")


if __name__ == "__main__":
    main()
