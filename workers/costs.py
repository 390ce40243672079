"""Cheap action costs c(a_t) of the paper's eq. (1): the per-step reward is r_t - lambda * c(a_t).

All take actions of shape (num_envs, act_dim) and return shape (num_envs,). `delta` needs the previous action
of each episode; at an episode's first step pass the action itself, so the first step costs nothing. A custom
method's cost is the spec's own term (schema/custom_term.py), called the same way with the observations too.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pgsim.schema.custom_term import TermError, load_term


def action_cost(form: str, actions: np.ndarray, previous: np.ndarray) -> np.ndarray:
    # A visual method's term is added by workers/visual_reward.py; a custom one's by step_cost. Neither is an action
    # cost: replay records cost_return 0 for them.
    if form in ("none", "visual", "custom"):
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


StepCost = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def step_cost(method) -> StepCost:
    """c(actions, previous_actions, observations) -> (N,) for a ResolvedMethod: its action cost, or its custom term
    (loaded and checked against the digest in its identity: custom_term.TermError when the code differs)."""
    if method.term is None:
        form = method.cost
        return lambda actions, previous, observations: action_cost(form, actions, previous)
    path = method.term.path
    term = load_term(method.term.model_dump())

    def custom_cost(actions: np.ndarray, previous: np.ndarray, observations: np.ndarray) -> np.ndarray:
        costs = term(_read_only(actions), _read_only(previous), _read_only(observations))
        return checked_costs(path, costs, actions.shape[0])

    return custom_cost


def checked_costs(path: str, costs, count: int) -> np.ndarray:
    """A term's result as (count,) float64, or TermError saying what it returned instead."""
    try:
        values = np.asarray(costs, dtype=np.float64)
    except (TypeError, ValueError):
        raise TermError(f"term {path!r} returned {type(costs).__name__}, not {count} numbers") from None
    if values.shape != (count,):
        raise TermError(f"term {path!r} returned shape {values.shape}; expected ({count},): one cost per env")
    if not np.isfinite(values).all():
        raise TermError(f"term {path!r} returned a non-finite cost ({values[~np.isfinite(values)][0]})")
    return values


def _read_only(array: np.ndarray) -> np.ndarray:
    """A float64 view the term cannot write through (the trainer steps the env with the same actions)."""
    view = np.asarray(array, dtype=np.float64).view()
    view.flags.writeable = False
    return view
