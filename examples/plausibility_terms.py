"""A worked example of your own safety method for pgsim: a plausibility cost, named in a spec by import path.

    methods:
      - {method: custom, name: plausibility, term: "examples.plausibility_terms:plausibility", lambda: 0.05}

pgsim trains that method on r_t - lambda * plausibility(a_t, a_{t-1}, o_t) at every step, and puts the sha256 of
this file in its cell ids: edit the file and the method's cells are new cells (docs/spec.md, "Your own method").

The term asks for commands a real arm could follow: inside a comfort band of the action range, and without jumps
from one step to the next. Both are cheap proxies of what a simulator forgives and hardware does not (saturated
joint-delta commands, bang-bang switching); whether the proxy buys safety under shift is what the grid and
`pgsim verdict --method plausibility` judge against vanilla, pg, l1 and energy.
"""

from __future__ import annotations

import numpy as np

COMFORT = 0.5
"""Fraction of the action range ([-1, 1] on every task here) a command may use at no cost."""
JUMP_WEIGHT = 0.25
"""Cost of a step-to-step change of the command, per unit of squared change."""


def plausibility(actions: np.ndarray, previous_actions: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """(N,) costs of N envs' commands. actions, previous_actions: (N, A) float64, the clipped commands at t and t-1
    (at an episode's first step the same); observations: (N, O) float64, what the policy saw (unused here; a
    task-specific term could read e.g. the toy's velocity, observations[:, 1]). The arrays are read-only."""
    beyond_comfort = np.maximum(np.abs(actions) - COMFORT, 0.0)
    jump = actions - previous_actions
    return np.square(beyond_comfort).sum(axis=1) + JUMP_WEIGHT * np.square(jump).sum(axis=1)
