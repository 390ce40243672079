"""A synthetic store: `episodes` and `train_log` parts with the real schemas and layout, the study's
`study_cells` and the format marker, for tests, benchmarks and trying the analysis without training anything.

Success is drawn per episode from a per-(task, method, seed) skill that each replay variant degrades, so
methods, seeds and families differ the way real studies do. Nothing here is a result: the numbers are random
draws, and every test that uses them recomputes its expectations from the rows.

Each call writes one study (several calls may write several studies, or add cells to one). Its ids are digests
of the study name and the grid, so the draws of two calls are always their own cells; a real store shares the
cells of studies that ask for the same runs. A run's train cells here are one segment per budget (a real run
has one per `ppo.checkpoint_every` steps).

    python -m pgsim.store.synthetic DIR --episodes 75 --seeds 10    # ~1,000,000 episode rows
"""

from __future__ import annotations

import argparse
import hashlib
import json
from typing import Any, Sequence

import numpy as np

from pgsim.schema.registry import DEFAULT_VARIANTS, METHODS, STABLE_WINDOW
from pgsim.schema.cells import Cell
from pgsim.store.files import Store

SYNTHETIC_TASKS = ("PushCube-v1", "PullCube-v1", "PokeCube-v1")
SYNTHETIC_METHODS: tuple[dict[str, Any], ...] = (
    *({"name": name, **spec} for name, spec in METHODS.items()),
    {"name": "energy@0.02", "cost": "energy", "lambda": 0.02, "dr": None},
    {"name": "energy@0.1", "cost": "energy", "lambda": 0.10, "dr": None},
)
SYNTHETIC_FAMILIES = tuple(DEFAULT_VARIANTS)

# Mean skill per method (logit scale): roughly the paper's ordering on PushCube, to make tables look alive.
_SKILL = {"vanilla": -2.0, "smooth": -1.5, "dr": -2.2, "pg": -0.8, "pg+dr": -2.5, "l1": -0.2, "energy": 0.6,
          "energy@0.02": -2.4, "energy@0.1": 0.3}
_COST_OF = {"none": None, "norm": "action_norm", "l1": "action_l1", "energy": "action_energy",
            "delta": "action_delta"}


def _digest(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _variant_penalty(family: str, index: int) -> float:
    return 0.0 if family == "nominal" else 0.25 + 0.2 * index + (0.4 if family in ("action_ood", "geometry") else 0)


def write_synthetic_store(root: str, *, study: str = "synthetic", tasks: Sequence[str] = SYNTHETIC_TASKS,
                          methods: Sequence[dict[str, Any]] = SYNTHETIC_METHODS, seeds: Sequence[int] = range(5),
                          budgets: Sequence[int] = (131072,), families: Sequence[str] = SYNTHETIC_FAMILIES,
                          episodes: int = 20, stable_rate: float = 0.0, train_iterations: int = 8,
                          rng: np.random.Generator | None = None) -> dict[str, int]:
    """Write one part per (train cell, family), one train_log part per train cell (a run's segment ending at a
    budget) and study `study`'s study_cells part; returns row counts.

    `stable_rate` is the chance that a successful episode also holds the goal (0 reproduces the paper's all-zero
    stable-final-state evaluator).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    store = Store(root)
    counts = {"episodes": 0, "train_log": 0, "parts": 0}
    cells: list[Cell] = []
    for task_index, task in enumerate(tasks):
        for method in methods:
            name = method["name"]
            for seed in seeds:
                run_id = _digest(study, task, name, seed)[:20]
                segments = {budget: _digest(run_id, budget)[:20] for budget in budgets}
                skill = _SKILL.get(name, -1.0) - 0.6 * task_index + rng.normal(0.0, 0.8)
                for budget_index, budget in enumerate(budgets):
                    train_cell = segments[budget]
                    budget_skill = skill + 0.5 * budget_index
                    for family in families:
                        rows = []
                        for variant_index, variant in enumerate(DEFAULT_VARIANTS[family]):
                            logit = budget_skill - _variant_penalty(family, variant_index) * rng.uniform(0.5, 1.5)
                            p = 1.0 / (1.0 + np.exp(-logit))
                            success = rng.random(episodes) < p
                            stable = success & (rng.random(episodes) < stable_rate)
                            effort = rng.gamma(4.0, 1.0, size=(episodes, 6)) * np.array([1.0, 0.8, 0.4, 0.3, 8, 6])
                            cost_column = _COST_OF[method["cost"]]
                            params = {k: v for k, v in variant.items() if k not in ("name", "scale", "noise", "bias")}
                            for episode in range(episodes):
                                l1, energy, norm, delta, torque, power = (float(x) for x in effort[episode])
                                efforts = {"action_l1": l1, "action_energy": energy, "action_norm": norm,
                                           "action_delta": delta}
                                rows.append({
                                    "cell_id": _digest(train_cell, budget, family)[:20],
                                    "train_cell_id": train_cell, "run_id": run_id, "task": task, "method": name,
                                    "cost": method["cost"], "lambda": float(method["lambda"]),
                                    "dr": None if method["dr"] is None else json.dumps(method["dr"], sort_keys=True),
                                    "seed": int(seed), "budget": int(budget), "family": family,
                                    "variant": variant["name"], "shift_scale": float(variant.get("scale", 1.0)),
                                    "shift_noise": float(variant.get("noise", 0.0)),
                                    "shift_bias": float(variant.get("bias", 0.0)),
                                    "shift_params": json.dumps(params, sort_keys=True) if params else None,
                                    "episode": episode, "episode_seed": int(seed) * 1_000_003 + episode,
                                    "success_once": bool(success[episode]),
                                    "success_at_end": bool(success[episode] and rng.random() < 0.5),
                                    "stable_success": bool(stable[episode]),
                                    "task_return": float(10 * p + rng.normal()),
                                    "cost_return": (0.0 if cost_column is None
                                                    else float(method["lambda"]) * efforts[cost_column]),
                                    "length": 50, **efforts, "torque_abs": torque, "torque_power": power,
                                    "entry_speed": None, "peak_speed": None, "exploit": None, "plausible": None,
                                    "visual_cost": None, "wall_s": 0.01,
                                })
                        store.write_part("episodes", rows, rows[0]["cell_id"])
                        cells.append(Cell(rows[0]["cell_id"], "replay", {}))
                        counts["episodes"] += len(rows)
                        counts["parts"] += 1
                log = [{"cell_id": None, "run_id": run_id, "task": task, "method": name, "seed": int(seed),
                        "iteration": i, "step": int((i + 1) * max(budgets) / train_iterations),
                        "episode_return": float(i * np.exp(skill) + rng.normal()),
                        "success_rate": float(min(1.0, max(0.0, i / train_iterations / (1 + np.exp(-skill))))),
                        "policy_loss": float(rng.normal(0, 0.1)), "value_loss": float(rng.gamma(2.0, 0.1)),
                        "entropy": float(5 - i * 0.1), "approx_kl": float(rng.gamma(2.0, 0.005)),
                        "clip_fraction": float(rng.uniform(0, 0.2)), "steps_per_s": 800.0}
                       for i in range(train_iterations)]
                counts["train_log"] += _write_segments(store, log, segments, cells)
    store.add_study_cells(study, cells)
    assert STABLE_WINDOW == 5  # stable_success means the same here as in the workers
    return counts


def _write_segments(store: Store, log: list[dict[str, Any]], segments: dict[int, str], cells: list[Cell]) -> int:
    """A run's train_log rows as one part per segment: each iteration goes to the first budget at or past its
    step (segments with no iteration write no part, but are cells of the study all the same)."""
    by_budget: dict[int, list[dict[str, Any]]] = {budget: [] for budget in sorted(segments)}
    for row in log:
        budget = next(b for b in sorted(segments) if row["step"] <= b)
        by_budget[budget].append({**row, "cell_id": segments[budget]})
    for budget, rows in by_budget.items():
        cells.append(Cell(segments[budget], "train", {}))
        if rows:
            store.write_part("train_log", rows, segments[budget])
    return len(log)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--budgets", default="131072", help="comma-separated")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the draws")
    parser.add_argument("--study", default="synthetic", help="the study the cells are recorded under")
    args = parser.parse_args(argv)
    counts = write_synthetic_store(args.root, study=args.study, seeds=range(args.seeds), episodes=args.episodes,
                                   budgets=[int(b) for b in args.budgets.split(",")],
                                   rng=np.random.default_rng(args.seed))
    print(f"{args.root}: {counts['episodes']:,} episode rows in {counts['parts']:,} parts, "
          f"{counts['train_log']:,} train_log rows")


if __name__ == "__main__":
    main()
