"""The batch-environment interface the PPO trainer and the replay evaluator drive.

A batch env steps `num_envs` episodes at once with numpy arrays. Every episode starts from an explicit seed:
episode k of slot i in a training run gets `episode_seed(base_seed, i, k)`; a replay passes its own seeds. The
env resets a finished slot itself (same step) and returns the last observation of the finished episode in
`info["final_obs"]`, so PPO can bootstrap the value of a truncated episode.

Step `info` keys every env provides (arrays over envs):
  success         the success predicate now (e.g. inside the goal)
  speed           speed of the manipulated object
and, when the env records effort (always in replay, where autoreset is off):
  torque          actuator effort of the executed action, shape (num_envs, k)
  joint_velocity  actuator velocities, shape (num_envs, k)
and, where the task knows its progress coordinate (the toy; ManiSkill tasks in replay), for `trajectories`:
  position        the toy's x; a ManiSkill object's planar distance to its goal
  velocity        the toy's signed velocity; a ManiSkill object's speed
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np


def episode_seed(*parts: Any) -> int:
    """A 31-bit seed from any tuple of ids: stable across processes and Python versions (no hash())."""
    digest = hashlib.sha256(":".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


class BatchEnv(Protocol):
    num_envs: int
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    max_episode_steps: int
    plausible_speed: float | None
    episode_seeds: np.ndarray  # the seed of the episode each slot is running now

    def reset(self, seeds: np.ndarray | None = None) -> np.ndarray: ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]: ...


class RewardTerm(Protocol):
    """A training reward term computed from the env itself (workers/visual_reward.py VisualReward): reset after
    env.reset(), one cost per slot after every env.step(), and its log fields per PPO iteration."""

    def reset(self) -> None: ...

    def step(self, done: np.ndarray) -> np.ndarray: ...

    def log(self) -> dict[str, Any]: ...


class SlotLoop:
    """For batch envs that hold one simulator per slot and step them in a loop (ManiSkill CPU, gymnasium):
    seeded resets, and same-step autoreset of a finished slot with the next seed of that slot.

    Subclasses set num_envs, base_seed, episode_counts, episode_seeds, and implement `_reset_slot(index, seed)`.
    """

    num_envs: int
    base_seed: int
    episode_counts: np.ndarray
    episode_seeds: np.ndarray

    if TYPE_CHECKING:
        def _reset_slot(self, index: int, seed: int) -> np.ndarray: ...

    def reset(self, seeds: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        if seeds is None:
            seeds = [episode_seed(self.base_seed, i, 0) for i in range(self.num_envs)]
        self.episode_counts[:] = 1
        return np.stack([self._reset_slot(i, int(seed)) for i, seed in enumerate(seeds)])

    def _next_episode(self, index: int) -> np.ndarray:
        observation = self._reset_slot(index, episode_seed(self.base_seed, index, int(self.episode_counts[index])))
        self.episode_counts[index] += 1
        return observation

    @staticmethod
    def _final_observations(observations: np.ndarray, finals: dict[int, np.ndarray]) -> np.ndarray:
        """The batch's observations with each finished slot's last observation in place of its reset one."""
        final_obs = observations.copy()
        for index, observation in finals.items():
            final_obs[index] = observation
        return final_obs
