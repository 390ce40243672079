"""How the tables write numbers, seed sets, labels and the phrases of their messages. Pure text, no store."""

from __future__ import annotations

import json
from collections.abc import Iterable

import numpy as np

from pgsim.analysis.stats import mean_and_sd


def settled(value: float) -> float:
    """`value` without its last bits' noise. DuckDB sums an average's rows in whatever order its threads finish, so
    a rate that is exactly 36.25 comes back as 36.25 +- 1 ulp from one query to the next, and printing it at one
    decimal would then give 36.2 on one run and 36.3 on another; rounded to 9 decimals first, it prints the same."""
    return round(value, 9) if np.isfinite(value) else value


def pm(mean: float, sd: float | None, digits: int = 1) -> str:
    """'12.5 ± 3.0', or the mean alone when the sd is undefined (one seed)."""
    if sd is None or np.isnan(sd):
        return f"{settled(mean):.{digits}f}"
    return f"{settled(mean):.{digits}f} ± {settled(sd):.{digits}f}"


def pct_pm(values: Iterable[float]) -> str:
    """% mean ± sample sd across seeds of fractions."""
    mean, sd = mean_and_sd(list(values))
    return pm(100 * mean, 100 * sd)


def signed(fraction: float) -> str:
    """A fraction as signed percentage points: '+3.1'."""
    return f"{round(settled(100 * fraction), 1) + 0.0:+.1f}"  # + 0.0 turns a rounded -0.0 into 0.0


def delta_text(bootstrap) -> str:
    """'+3.1 [-0.4, +6.9]': a paired bootstrap's mean delta and interval, in pp."""
    return f"{signed(bootstrap.mean_delta)} [{signed(bootstrap.low)}, {signed(bootstrap.high)}]"


def seed_list(seeds: Iterable[int]) -> str:
    """0,1,2: every seed, ascending."""
    return ",".join(str(s) for s in sorted(seeds))


def seed_ranges(seeds: Iterable[int]) -> str:
    """0-4, or 0-2,5,7-9: the compact form messages and Table X use."""
    ordered = sorted(seeds)
    parts: list[list[int]] = []
    for seed in ordered:
        if parts and seed == parts[-1][1] + 1:
            parts[-1][1] = seed
        else:
            parts.append([seed, seed])
    return ",".join(f"{a}" if a == b else f"{a}-{b}" for a, b in parts)


def join_and(items: list[str], word: str = "and") -> str:
    """'a', 'a and b', 'a, b and c' (or with `word` 'or')."""
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + f" {word} " + items[-1]


def dr_label(dr: str) -> str:
    """A method's train-time DR (its JSON spec) as Table XXI names it: 'Domain rand.(0.9-1.1,n=0.02)'."""
    spec = json.loads(dr)
    low, high = spec.get("scale", [1.0, 1.0])
    return f"Domain rand.({low:g}-{high:g},n={spec.get('noise', 0.0):g})"


def lambda_label(lam: float) -> str:
    """0.05, or 0.125 where two decimals would round it."""
    return f"{lam:.2f}" if round(lam, 2) == lam else f"{lam:g}"


def of_study(study: str | None) -> str:
    """' of study 'x'' for a message, or nothing when all studies are in scope."""
    return f" of study {study!r}" if study else ""


def at_budget(budget: int | None) -> str:
    """' at 131,072 steps' for a message, or nothing when every budget is in scope."""
    return f" at {budget:,} steps" if budget is not None else ""


def pct(fraction: float) -> str:
    """A fraction as a percentage with one decimal: '36.2' (settled first, see `settled`)."""
    return f"{settled(100 * fraction):.1f}"
