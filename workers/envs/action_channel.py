"""Generic action-channel perturbation around any batch env: train-time DR and the action replay families.

The executed action is  clip(scale * a + bias + noise * N(0, 1))  with `scale` drawn per episode from
[scale_low, scale_high]. Each episode's random numbers come from a generator seeded by that episode's own seed,
so a replayed episode gets the same perturbation however episodes are batched.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class ActionChannel:
    def __init__(self, env, *, scale: Sequence[float] = (1.0, 1.0), noise: float = 0.0, bias: float = 0.0):
        self.env = env
        self.scale_range = (float(scale[0]), float(scale[1]))
        self.noise = float(noise)
        self.bias = float(bias)
        self.scales = np.ones(env.num_envs)
        self.rngs: list[np.random.Generator] = []

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def identity(self) -> bool:
        return self.scale_range == (1.0, 1.0) and self.noise == 0.0 and self.bias == 0.0

    def _start_episode(self, index: int | np.integer) -> None:
        rng = np.random.default_rng([int(self.env.episode_seeds[index]), 0xAC7])
        low, high = self.scale_range
        self.scales[index] = low if low == high else rng.uniform(low, high)
        self.rngs[index] = rng

    def reset(self, seeds=None):
        observation = self.env.reset(seeds)
        self.rngs = [None] * self.env.num_envs
        for index in range(self.env.num_envs):
            self._start_episode(index)
        return observation

    def perturb(self, actions: np.ndarray) -> np.ndarray:
        if self.identity:
            return actions
        executed = self.scales[:, None] * actions + self.bias
        if self.noise:
            executed = executed + self.noise * np.stack([rng.standard_normal(actions.shape[1]) for rng in self.rngs])
        return np.clip(executed, self.env.action_low, self.env.action_high)

    def step(self, actions: np.ndarray):
        result = self.env.step(self.perturb(actions))
        done = result[2] | result[3]
        if done.any() and getattr(self.env, "autoreset", True):
            for index in np.flatnonzero(done):
                self._start_episode(index)
        return result
