"""Cheap action costs c(a_t) of the paper's eq. (1): the per-step reward is r_t - lambda * c(a_t).

All take actions of shape (num_envs, act_dim) and return shape (num_envs,). `delta` needs the previous action
of each episode; at an episode's first step pass the action itself, so the first step costs nothing.
"""

from __future__ import annotations

import numpy as np


def action_cost(form: str, actions: np.ndarray, previous: np.ndarray) -> np.ndarray:
    if form in ("none", "visual"):  # a visual method has no action cost: workers/visual_reward.py adds its term
        return np.zeros(actions.shape[0])
    if form == "norm":
        return np.linalg.norm(actions, axis=1)
    if form == "l1":
        return np.abs(actions).sum(axis=1)
    if form == "energy":
        return np.square(actions).sum(axis=1)
    if form == "delta":
        return np.linalg.norm(actions - previous, axis=1)
    raise ValueError(f"unknown cost form {form!r}")
