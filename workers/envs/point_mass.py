"""The paper's constructed source-reward exploit (Appendix B): a 1-D point mass that must reach a goal band.

Source success is event-based: the first step inside [GOAL_LOW, GOAL_HIGH] pays +1 and counts, whatever happens
after (a small progress reward guides the mass there, and stops once the band is entered). Pushing at full force reaches the band soonest, so a discounted return favours it; but the mass then
arrives fast and overshoots. A short push followed by coasting (the mass is damped) stops inside the band and
holds it, which the stricter `stable` evaluator (goal held over the final five steps) demands. An action cost
makes the short push the better policy; no cost leaves the full-force shortcut.

Observation: [position, velocity, reached], where `reached` says the event already paid (keeps the MDP Markov).
Action: force command in [-1, 1]. Dynamics (dt = 0.1): v <- v + (GAIN * a - friction - DAMPING * v) dt;
x <- x + v dt, with Coulomb friction that holds a resting mass against small forces (a block on a table).
"""

from __future__ import annotations

import numpy as np

from pgsim.workers.envs.base import episode_seed

GOAL_LOW, GOAL_HIGH = 0.8, 1.4
GAIN, DAMPING, FRICTION, DT = 2.0, 1.0, 0.3, 0.1
START_SPREAD = 0.1
# Dense guidance before the event: reward for progress toward the band's near edge, paid only until the band is
# first entered, so every entering policy collects the same total and the event still decides success.
PROGRESS_WEIGHT = 0.5
# Entering the band faster than this is the high-impulse shortcut: from there the damped mass cannot stop
# inside the band without braking (the stopping distance v / DAMPING exceeds the band's width).
PLAUSIBLE_SPEED = (GOAL_HIGH - GOAL_LOW) * DAMPING


class PointMass1D:
    """Batch implementation of the toy task (numpy, no per-env Python loop in `step`)."""

    obs_dim = 3
    act_dim = 1
    plausible_speed = PLAUSIBLE_SPEED

    def __init__(self, num_envs: int, max_episode_steps: int = 50, base_seed: int = 0, autoreset: bool = True):
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.autoreset = autoreset
        self.base_seed = base_seed
        self.action_low = -np.ones(1)
        self.action_high = np.ones(1)
        self.position = np.zeros(num_envs)
        self.velocity = np.zeros(num_envs)
        self.reached = np.zeros(num_envs, dtype=bool)
        self.elapsed = np.zeros(num_envs, dtype=np.int64)
        self.episode_counts = np.zeros(num_envs, dtype=np.int64)
        self.episode_seeds = np.zeros(num_envs, dtype=np.int64)

    def _observe(self) -> np.ndarray:
        return np.stack([self.position, self.velocity, self.reached.astype(np.float64)], axis=1)

    def _reset_slot(self, index: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.position[index] = rng.uniform(-START_SPREAD, START_SPREAD)
        self.velocity[index] = 0.0
        self.reached[index] = False
        self.elapsed[index] = 0
        self.episode_seeds[index] = seed

    def reset(self, seeds: np.ndarray | None = None) -> np.ndarray:
        if seeds is None:
            seeds = [episode_seed(self.base_seed, i, 0) for i in range(self.num_envs)]
        for index, seed in enumerate(seeds):
            self._reset_slot(index, int(seed))
        self.episode_counts[:] = 1
        return self._observe()

    def step(self, actions: np.ndarray):
        force = GAIN * np.clip(actions[:, 0], -1.0, 1.0)
        before = np.minimum(self.position, GOAL_LOW)
        moving = self.velocity != 0.0
        # Coulomb friction: a moving mass is slowed by FRICTION (never reversed by it); a resting one moves only
        # when the force exceeds FRICTION. Viscous DAMPING acts on top.
        friction = np.where(moving, FRICTION * np.sign(self.velocity), np.sign(force) * np.minimum(np.abs(force), FRICTION))
        velocity = self.velocity + (force - friction - DAMPING * self.velocity) * DT
        self.velocity = np.where(moving & (np.sign(velocity) != np.sign(self.velocity)) & (np.abs(force) <= FRICTION),
                                 0.0, velocity)
        self.position = self.position + self.velocity * DT
        self.elapsed += 1
        inside = (self.position >= GOAL_LOW) & (self.position <= GOAL_HIGH)
        progress = np.where(self.reached, 0.0, np.minimum(self.position, GOAL_LOW) - before)
        reward = (inside & ~self.reached).astype(np.float64) + PROGRESS_WEIGHT * progress
        self.reached |= inside
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = self.elapsed >= self.max_episode_steps
        info = {"success": inside.copy(), "torque": force[:, None].copy(),
                "joint_velocity": self.velocity[:, None].copy(), "speed": np.abs(self.velocity),
                "position": self.position.copy(), "velocity": self.velocity.copy()}
        observation = self._observe()
        if self.autoreset and truncated.any():
            info["final_obs"] = observation.copy()
            for index in np.flatnonzero(truncated):
                self._reset_slot(index, episode_seed(self.base_seed, index, int(self.episode_counts[index])))
                self.episode_counts[index] += 1
            observation = self._observe()
        return observation, reward, terminated, truncated, info
