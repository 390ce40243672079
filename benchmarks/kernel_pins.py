"""What the kernel pins (pgsim/arithmetic.py) cost: one PushCube train segment with and without them, alternated
side by side in fresh processes; prints the wall-time ratio pinned / unpinned (goal: <= 1.05).

    .venv/bin/python benchmarks/kernel_pins.py [--steps 8192] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

CELL = """
import time{pins}
from pgsim.schema.registry import MANISKILL_ENV_DEFAULTS
from pgsim.schema.spec import PPOConfig, ResolvedMethod
from pgsim.workers.envs import make_env
from pgsim.workers.train import train_segment
env = make_env("PushCube-v1", dict(MANISKILL_ENV_DEFAULTS), num_envs=16, base_seed=0)
started = time.perf_counter()
method = ResolvedMethod(name="energy", cost="energy", **{{"lambda": 0.05}})
train_segment(env, PPOConfig(checkpoint_every={steps}), method, 0, 0, None, lambda row: None)
print(time.perf_counter() - started)
"""


def timed(steps: int, pinned: bool) -> float:
    from pgsim.arithmetic import PINS

    env = {key: value for key, value in os.environ.items() if key not in PINS}
    # unpinned: numpy and torch load before pgsim can set anything, so they keep their own kernel choice
    code = CELL.format(pins="" if pinned else "\nimport numpy, torch", steps=steps)
    if pinned:
        code = "import pgsim\n" + code
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=8192)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    pinned, unpinned = [], []
    for _ in range(args.rounds):
        unpinned.append(timed(args.steps, False))
        pinned.append(timed(args.steps, True))
    print(f"PushCube {args.steps}-step segment: pinned {min(pinned):.1f} s, unpinned {min(unpinned):.1f} s "
          f"(best of {args.rounds}, alternated) -> ratio {min(pinned) / min(unpinned):.3f} (goal <= 1.05)")


if __name__ == "__main__":
    main()
