"""ManiSkill3 worker speed, each ratio measured side by side in one run on the same task and control mode.

1. PPO training steps/s vs the raw simulator stepping the same batch env with random actions (goal >= 0.85).
2. Replay episodes/s vs the raw simulator running the same episodes (same seeds, same length) (goal >= 0.9).
3. Two train cells on the 2-core local Ray cluster: aggregate env steps/s vs one cell alone (goal >= 1.7). Both
   sides run the same Ray task in the same (pre-started) worker processes: scene build, one untimed PPO iteration,
   a file barrier, then the timed steps; reported as steady state and end to end (set-up included), in alternated
   alone/together rounds, medians. The machine's 2 cores are shared, so each round also prints the CPU share every
   timed cell got, and steps per busy CPU-second (alone vs together: what two cells cost each other, whatever else
   ran). An earlier version timed each side once, one after the other, with nothing to show what else was running:
   it printed a ratio of 2.59 on two cores, which no fair measurement can give.

Scene builds happen before each timer starts, on both sides of a ratio, and the process is warmed up first:
torch imports its compiler stack (~1.6 s) the first time an optimizer is built, a one-off per worker process that
a 131k-step cell amortises but a short benchmark would charge to PPO.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
import torch

from pgsim.orchestrator.executors import start_local_ray
from pgsim.schema.registry import MANISKILL_ENV_DEFAULTS
from pgsim.schema.spec import PPOConfig, ResolvedMethod
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.envs.maniskill import ManiSkillBatchEnv
from pgsim.workers.replay import rollout_episodes
from pgsim.workers.train import Agent, train_segment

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
    ppo = PPOConfig(checkpoint_every=steps)
    torch.set_num_threads(ppo.torch_threads)
    warm_up()
    env = ManiSkillBatchEnv(task, ppo.num_envs, SETTINGS, base_seed=0)
    env.reset()
    raw = RawStepper(ManiSkillBatchEnv(task, ppo.num_envs, SETTINGS, base_seed=1))
    batch = ppo.batch_size
    started = time.perf_counter()
    train_segment(env, ppo, ResolvedMethod.model_validate(METHOD), 0, 0, None, lambda row: raw.run(batch))
    ppo_s = time.perf_counter() - started - raw.seconds
    trained, raw_rate = steps / ppo_s, steps / raw.seconds
    print(f"{task} training: PPO {trained:.0f} steps/s vs raw simulator {raw_rate:.0f} steps/s "
          f"(random actions, {ppo.num_envs} envs, {steps} steps, interleaved per iteration) "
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


def wait_at_barrier(folder: str, name: str, parties: int, timeout_s: float = 600.0) -> None:
    """Mark `name` ready in `folder`, then wait until `parties` cells are ready, so every cell of a round starts its
    clock within a few milliseconds of the others and the timed windows overlap whole."""
    open(os.path.join(folder, f"{name}.ready"), "w").close()
    deadline = time.monotonic() + timeout_s
    while len([entry for entry in os.listdir(folder) if entry.endswith(".ready")]) < parties:
        if time.monotonic() > deadline:
            raise TimeoutError(f"barrier {folder}: fewer than {parties} cells ready after {timeout_s:.0f} s")
        time.sleep(0.005)


def timed_cell(task: str, seed: int, steps: int, barrier: str, parties: int) -> dict[str, float]:
    """One train cell as a Ray task, the same code on both sides of the ratio: scene build and one untimed PPO
    iteration (the warm-up), the barrier, then `steps` timed steps of a fresh training run on the same envs."""
    method = ResolvedMethod.model_validate(METHOD)
    warm = PPOConfig()
    warm = warm.model_copy(update={"checkpoint_every": warm.batch_size})
    torch.set_num_threads(warm.torch_threads)
    warm_up()
    env = ManiSkillBatchEnv(task, warm.num_envs, SETTINGS, base_seed=seed)
    env.reset()
    train_segment(env, warm, method, seed, 0, None, lambda row: None)
    wait_at_barrier(barrier, str(seed), parties)
    started, cpu_started = time.time(), time.process_time()
    train_segment(env, PPOConfig(checkpoint_every=steps), method, seed, 0, None, lambda row: None)
    finished = time.time()
    return {"started": started, "finished": finished, "cpu_seconds": time.process_time() - cpu_started}


def run_round(remote, task: str, seeds: list[int], steps: int) -> dict[str, float]:
    """Run len(seeds) cells at once; aggregate steps/s over the common timed window (steady state) and from
    submission to the last result (end to end: scene builds and warm-up included, the same work on both sides)."""
    import ray

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as barrier:
        submitted = time.time()
        spans = ray.get([remote.remote(task, seed, steps, barrier, len(seeds)) for seed in seeds])
        returned = time.time()
    total = steps * len(seeds)
    window = max(span["finished"] for span in spans) - min(span["started"] for span in spans)
    cpu_seconds = sum(span["cpu_seconds"] for span in spans)
    return {"steady": total / window, "end_to_end": total / (returned - submitted),
            "per_cpu_second": total / cpu_seconds, "cores": cpu_seconds / window / len(seeds),
            "load": max(load_before, os.getloadavg()[0])}


def compare_two_cells(task: str, steps: int, rounds: int) -> None:
    """Both sides are Ray tasks on the same 2-CPU local cluster running `timed_cell`: one cell alone, then two at
    once, alternated `rounds` times so a change in load from elsewhere on the machine hits both sides."""
    import ray

    start_local_ray(num_cpus=2)  # the private loopback-only cluster `pgsim run` starts
    remote = ray.remote(num_cpus=1)(timed_cell)
    run_round(remote, task, [98, 99], 1024)  # starts and warms both worker processes; not timed
    alone, together = [], []
    for index in range(rounds):
        alone.append(run_round(remote, task, [2 * index], steps))
        together.append(run_round(remote, task, [2 * index + 100, 2 * index + 101], steps))
    ray.shutdown()
    for index, (one, two) in enumerate(zip(alone, together)):
        print(f"  round {index + 1}: alone {one['steady']:.0f} steps/s steady, {one['end_to_end']:.0f} end to end "
              f"({one['cores']:.2f} cores busy, load {one['load']:.1f}); two cells {two['steady']:.0f} steady, "
              f"{two['end_to_end']:.0f} end to end ({two['cores']:.2f} cores busy per cell, load {two['load']:.1f})")
    measures = (("steady", "steady state, timed after an identical warm-up", "steps/s aggregate", "goal >= 1.7"),
                ("end_to_end", "end to end, scene builds and warm-up included", "steps/s aggregate", "goal >= 1.7"),
                ("per_cpu_second", "per busy CPU-second: what two cells cost each other", "steps/CPU-s",
                 "1.00 = nothing; the 1.7 goal on two free cores needs >= 0.85"))
    for measure, label, unit, goal in measures:
        alone_rate = float(np.median([one[measure] for one in alone]))
        together_rate = float(np.median([two[measure] for two in together]))
        ratio = together_rate / alone_rate
        suspect = " -- above 2 on 2 cores: load changed between the sides, rerun" if ratio > 2.0 else ""
        print(f"{task} two cells on the 2-core local cluster ({label}): {together_rate:.0f} {unit} vs "
              f"{alone_rate:.0f} alone -> ratio {ratio:.2f} ({goal}; torch threads 1 per cell; median of "
              f"{rounds} rounds){suspect}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--steps", type=int, default=8192)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=2, help="alone/two-cells rounds, alternated")
    parser.add_argument("--skip-ray", action="store_true")
    args = parser.parse_args()
    compare_training(args.task, args.steps)
    compare_replay(args.task, args.episodes)
    if not args.skip_ray:
        compare_two_cells(args.task, args.steps, args.rounds)


if __name__ == "__main__":
    main()
