"""Any gymnasium env with a Box action space as a batch env: N copies stepped in a loop, explicit seeds.

Used for spec tasks named `gym:<id>` (e.g. `gym:Pendulum-v1`). Success is read from `info["success"]` when the
env reports it; effort proxies use the executed action (no actuator model is known).
"""

from __future__ import annotations

from typing import cast

import gymnasium as gym
import numpy as np

from pgsim.workers.envs.base import SlotLoop


class GymBatchEnv(SlotLoop):
    plausible_speed = None

    def __init__(self, env_id: str, num_envs: int, max_episode_steps: int, base_seed: int = 0,
                 autoreset: bool = True):
        self.envs = [gym.make(env_id, max_episode_steps=max_episode_steps) for _ in range(num_envs)]
        space = self.envs[0].action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"gym:{env_id} has a {type(space).__name__} action space; PPO here needs a Box")
        self.num_envs = num_envs
        # a Space's shape is None only for spaces without one (Dict, Graph), which a flat observation never is
        self.obs_dim = int(np.prod(cast(tuple[int, ...], self.envs[0].observation_space.shape)))
        self.act_dim = int(np.prod(space.shape))
        self.action_low, self.action_high = space.low.astype(np.float64), space.high.astype(np.float64)
        self.max_episode_steps = max_episode_steps
        self.base_seed = base_seed
        self.autoreset = autoreset
        self.episode_counts = np.zeros(num_envs, dtype=np.int64)
        self.episode_seeds = np.zeros(num_envs, dtype=np.int64)

    def _reset_slot(self, index: int, seed: int) -> np.ndarray:
        self.episode_seeds[index] = seed
        observation, _ = self.envs[index].reset(seed=seed)
        return np.asarray(observation, dtype=np.float64).ravel()

    def step(self, actions: np.ndarray):
        observations, rewards, terminated, truncated, success, finals = [], [], [], [], [], {}
        for index, (env, action) in enumerate(zip(self.envs, actions)):
            observation, reward, term, trunc, info = env.step(action.reshape(env.action_space.shape))
            observation = np.asarray(observation, dtype=np.float64).ravel()
            success.append(bool(info.get("success", False)))
            if (term or trunc) and self.autoreset:
                finals[index] = observation
                observation = self._next_episode(index)
            observations.append(observation)
            rewards.append(float(reward))
            terminated.append(bool(term))
            truncated.append(bool(trunc))
        stacked = np.stack(observations)
        info = {"success": np.array(success), "torque": actions.copy(), "joint_velocity": np.zeros_like(actions),
                "speed": np.zeros(self.num_envs)}
        if finals:
            info["final_obs"] = self._final_observations(stacked, finals)
        return stacked, np.array(rewards), np.array(terminated), np.array(truncated), info
