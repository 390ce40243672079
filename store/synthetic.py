"""A synthetic store: `episodes` and `train_log` parts with the real schemas and layout, the study's
`study_cells` and the format marker, for tests, benchmarks and trying the analysis without training anything;
with `audit=` also the visual audit's `visual_costs`, `manifolds` and `frames` parts and the study's spec (its
`audit:` section says which encoder is the primary one, and the selection's pool and alpha).

Success is drawn per episode from a per-(task, method, seed) skill that each replay variant degrades, so
methods, seeds and families differ the way real studies do. Nothing here is a result: the numbers are random
draws, and every test that uses them recomputes its expectations from the rows.

Each call writes one study (several calls may write several studies, or add cells to one). Its ids are digests
of the study name and the grid, so the draws of two calls are always their own cells; a real store shares the
cells of studies that ask for the same runs. A run's train cells here are one segment per budget (a real run
has one per `ppo.checkpoint_every` steps).

    python -m pgsim.store.synthetic DIR --episodes 75 --seeds 10    # ~1,000,000 episode rows
    python -m pgsim.store.synthetic DIR --audit                       # with visual costs, manifolds, frames

`write_known_store` is the other writer: checkpoints whose rates and costs the caller gives exactly (the first
round(rate x episodes) episodes of each variant succeed), for tests whose expected answer is worked out by hand.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pgsim.schema.cells import Cell
from pgsim.schema.registry import DEFAULT_VARIANTS, METHODS, STABLE_WINDOW
from pgsim.store.files import Store

SYNTHETIC_TASKS = ("PushCube-v1", "PullCube-v1", "PokeCube-v1")
SYNTHETIC_METHODS: tuple[dict[str, Any], ...] = (
    *({"name": name, **spec} for name, spec in METHODS.items()),
    {"name": "energy@0.02", "cost": "energy", "lambda": 0.02, "dr": None},
    {"name": "energy@0.1", "cost": "energy", "lambda": 0.10, "dr": None},
)
SYNTHETIC_FAMILIES = tuple(family for family in DEFAULT_VARIANTS if family != "nominal_heldout")
"""Every family but the held-out nominal replay, which a caller asks for (`families=`) where selection needs it."""

# Mean skill per method (logit scale): roughly the paper's ordering on PushCube, to make tables look alive.
_SKILL = {"vanilla": -2.0, "smooth": -1.5, "dr": -2.2, "pg": -0.8, "pg+dr": -2.5, "l1": -0.2, "energy": 0.6,
          "energy@0.02": -2.4, "energy@0.1": 0.3}
_COST_OF = {"none": None, "norm": "action_norm", "l1": "action_l1", "energy": "action_energy",
            "delta": "action_delta", "visual": None}  # a visual cost is in the reward, not in cost_return


def _digest(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _variant_penalty(family: str, index: int) -> float:
    if family in ("nominal", "nominal_heldout"):
        return 0.0
    return 0.25 + 0.2 * index + (0.4 if family in ("action_ood", "geometry") else 0)


def write_synthetic_store(root: str, *, study: str = "synthetic", tasks: Sequence[str] = SYNTHETIC_TASKS,
                          methods: Sequence[dict[str, Any]] = SYNTHETIC_METHODS, seeds: Sequence[int] = range(5),
                          budgets: Sequence[int] = (131072,), families: Sequence[str] = SYNTHETIC_FAMILIES,
                          episodes: int = 20, stable_rate: float = 0.0, train_iterations: int = 8,
                          rng: np.random.Generator | None = None,
                          audit: SyntheticAudit | None = None) -> dict[str, int]:
    """Write one part per (train cell, family), one train_log part per train cell (a run's segment ending at a
    budget) and study `study`'s study_cells part; returns row counts.

    `stable_rate` is the chance that a successful episode also holds the goal (0 reproduces the paper's all-zero
    stable-final-state evaluator). `audit`: also score every nominal episode with each of its encoders (costs
    drawn from their own generator, so the other rows are the same draws as without), and write the audit parts
    and the study's spec (`write_audit`). A method may carry `steps_per_s`, its train_log timing (default 800).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    store = Store(root)
    counts = {"episodes": 0, "train_log": 0, "parts": 0}
    cells: list[Cell] = []
    nominal_parts: list[tuple[list[dict[str, Any]], list[dict[str, float | None]]]] = []
    audit_rng = np.random.default_rng(int(_digest(study, "audit")[:8], 16))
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
                                    "cost_scale": method.get("cost_scale", "step"), "seed": int(seed),
                                    "budget": int(budget), "family": family,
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
                        if audit is not None and family == "nominal":
                            nominal_parts.append((rows, _draw_costs(rows, audit, audit_rng)))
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
                        "clip_fraction": float(rng.uniform(0, 0.2)),
                        "steps_per_s": float(method.get("steps_per_s", 800.0))}
                       for i in range(train_iterations)]
                counts["train_log"] += _write_segments(store, log, segments, cells)
    if audit is not None:
        counts.update(write_audit(store, study, nominal_parts, audit, cells))
        _write_spec(store, study, tasks, [m["name"] for m in methods], seeds, budgets, families, audit)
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


# -- the visual audit -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SyntheticAudit:
    """What a synthetic store's audit holds: per nominal episode a cost from each encoder (`encoder` fills
    episodes.visual_cost), the fit-set record, PNG frames of the first `saved_episodes` episodes per checkpoint,
    and the `audit:` section of the recorded spec."""

    encoder: str = "efficientnet_lite0"
    compare: tuple[str, ...] = ("frame_diff",)
    pool: tuple[str, ...] | None = None
    alpha: float = 0.05
    k: int = 5
    fit_success: str = "success_once"
    every: int = 10
    frames: int = 3
    """embedded (and saved) frames per episode: steps every, 2*every, ..."""
    size: int = 16
    saved_episodes: int = 1

    @property
    def encoders(self) -> tuple[str, ...]:
        return (self.encoder, *self.compare)


def _draw_costs(rows: list[dict[str, Any]], audit: SyntheticAudit,
                rng: np.random.Generator) -> list[dict[str, float | None]]:
    """Each episode's cost per encoder: failures and transient successes (not held) cost more, the compared
    encoders more noisily; the primary encoder's cost is also the row's visual_cost (what the view shows)."""
    costs: list[dict[str, float | None]] = []
    for row in rows:
        fails, transient = not row["success_once"], row["success_once"] and not row["stable_success"]
        costs.append({name: float(max(0.0, 0.8 + 0.5 * fails + 0.2 * transient + rng.normal(0.0, 0.15 * (i + 1))))
                      for i, name in enumerate(audit.encoders)})
        row["visual_cost"] = costs[-1][audit.encoder]
    return costs


def _png(shade: int, size: int) -> bytes:
    from PIL import Image

    frame = np.full((size, size, 3), shade % 256, dtype=np.uint8)
    frame[size // 4: size // 2, size // 4: size // 2] = (255 - shade % 256, 40, 90)
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return buffer.getvalue()


def write_audit(store: Store, study: str,
                nominal_parts: list[tuple[list[dict[str, Any]], list[dict[str, Any]]]],
                audit: SyntheticAudit, cells: list[Cell]) -> dict[str, int]:
    """The audit's parts for the nominal episodes `nominal_parts` ((rows, costs per encoder) per replay cell): one
    audit cell per (task, budget, encoder) with its visual_costs part and its manifolds part (one row per
    checkpoint with a fit-success episode), and one frames part per replay cell. Appends the audit cells."""
    counts = {"visual_costs": 0, "manifolds": 0, "frames": 0}
    groups: dict[tuple[str, int], list[tuple[list[dict[str, Any]], list[dict[str, Any]]]]] = {}
    for rows, costs in nominal_parts:
        groups.setdefault((rows[0]["task"], rows[0]["budget"]), []).append((rows, costs))
        saved = [row for row in rows if row["episode"] < audit.saved_episodes]
        frames = [{key: row[key] for key in ("cell_id", "task", "method", "seed", "budget", "family", "variant",
                                             "episode")} | {"step": (i + 1) * audit.every,
                                                            "png": _png(40 * row["seed"] + 60 * i, audit.size)}
                  for row in saved for i in range(audit.frames)]
        if frames:
            store.write_part("frames", frames, rows[0]["cell_id"])
            counts["frames"] += len(frames)
    for (task, budget), parts in groups.items():
        for encoder in audit.encoders:
            audit_id = _digest(study, "audit", task, budget, encoder)[:20]
            scored, fit = [], []
            for rows, costs in parts:
                fitted = [row for row in rows if row[audit.fit_success]]
                if fitted:
                    fit.append((rows[0], len(fitted)))
                scored += [{"cell_id": audit_id, "replay_cell_id": row["cell_id"],
                            **{key: row[key] for key in ("train_cell_id", "task", "method", "seed", "budget",
                                                         "family", "variant", "episode")},
                            "encoder": encoder, "frames": audit.frames, "in_fit": bool(row[audit.fit_success]),
                            "visual_cost": cost[encoder]} for row, cost in zip(rows, costs)]
            store.write_part("visual_costs", scored, audit_id)
            counts["visual_costs"] += len(scored)
            if fit:
                store.write_part("manifolds", [
                    {"cell_id": audit_id, "task": task, "budget": budget, "encoder": encoder, "k": audit.k,
                     "fit_success": audit.fit_success, "train_cell_id": row["train_cell_id"], "method": row["method"],
                     "seed": row["seed"], "fit_episodes": n, "fit_frames": n * audit.frames, "distance_mean": 1.0,
                     "distance_sd": 0.25} for row, n in fit], audit_id)
                counts["manifolds"] += len(fit)
            cells.append(Cell(audit_id, "audit", {}))
    return counts


def _method_entry(name: str) -> str | dict[str, Any]:
    """A spec's methods entry for a synthetic method name: built-ins by name, energy@L as energy at lambda L."""
    if name in METHODS:
        return name
    base, _, lam = name.partition("@")
    if base in METHODS and lam:
        return {"method": base, "name": name, "lambda": float(lam)}
    return {"name": name, "cost": "none"}


def _write_spec(store: Store, study: str, tasks: Sequence[str], methods: Sequence[str], seeds: Sequence[int],
                budgets: Sequence[int], families: Sequence[str], audit: SyntheticAudit) -> None:
    """The study's spec as the store records it (JSON is YAML), so a reader finds the audit's settings there."""
    section = {"encoder": audit.encoder, "compare": list(audit.compare), "k": audit.k, "every": audit.every,
               "size": audit.size, "fit_success": audit.fit_success, "saved_episodes": audit.saved_episodes,
               "selection": {"pool": None if audit.pool is None else list(audit.pool), "alpha": audit.alpha}}
    spec = {"study": study, "tasks": list(tasks), "methods": [_method_entry(m) for m in dict.fromkeys(methods)],
            "seeds": sorted({int(s) for s in seeds}), "budgets": sorted({int(b) for b in budgets}),
            "replay": {"families": list(dict.fromkeys(families))}, "audit": section}
    store.write_bytes(store.paths.study_spec(study), (json.dumps(spec, indent=1) + "\n").encode())


# -- checkpoints with given rates ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class KnownCheckpoint:
    """One checkpoint of `write_known_store` whose numbers are the caller's: in every variant of a family the
    first round(rate x episodes) episodes succeed (success_once), and so on."""

    task: str
    method: str
    seed: int
    success: dict[str, float]
    """family -> success_once rate of each of its variants (nominal is the source)"""
    stable: float = 0.0
    """share of the nominal episodes that hold the goal (the first ones; at most the nominal success rate)"""
    held_out_stable: float = 0.0
    """the same for the nominal_heldout episodes (when `success` names that family)"""
    cost: float | dict[str, float] | None = None
    """every nominal episode's visual cost, per encoder (a number: the same for every encoder; None: no cost)"""
    episode_costs: dict[str, Sequence[float | None]] | None = None
    """per encoder, each nominal episode's cost (overrides `cost` for that encoder)"""
    exploit: Sequence[bool] | None = None
    """each nominal episode's exploit column, as the toy measures it (None: null, as ManiSkill tasks)"""
    budget: int = 65536


def _first(rate: float, episodes: int, what: str) -> int:
    count = round(rate * episodes)
    if abs(count - rate * episodes) > 1e-9:
        raise ValueError(f"{what}: rate {rate} is not a whole number of {episodes} episodes")
    return count


def _known_rows(point: KnownCheckpoint, family: str, study: str, episodes: int) -> list[dict[str, Any]]:
    method = METHODS.get(point.method, {"cost": "none", "lambda": 0.0, "dr": None})
    train_cell = _digest(study, point.task, point.method, point.seed, point.budget)[:20]
    successes = _first(point.success[family], episodes, f"{point.method} seed {point.seed} {family}")
    held = {"nominal": point.stable, "nominal_heldout": point.held_out_stable}
    stable = (_first(held[family], episodes, f"{point.method} seed {point.seed} {family} stable")
              if family in held else 0)
    if stable > successes:
        raise ValueError(f"{point.method} seed {point.seed}: {family} stable rate above its success rate")
    rows = []
    for variant in DEFAULT_VARIANTS[family]:
        for episode in range(episodes):
            rows.append({
                "cell_id": _digest(train_cell, family)[:20], "train_cell_id": train_cell,
                "run_id": _digest(study, point.task, point.method, point.seed)[:20], "task": point.task,
                "method": point.method, "cost": method["cost"], "lambda": float(method["lambda"]),
                "dr": None if method["dr"] is None else json.dumps(method["dr"], sort_keys=True),
                "cost_scale": "step", "seed": point.seed, "budget": point.budget, "family": family,
                "variant": variant["name"],
                "shift_scale": float(variant.get("scale", 1.0)), "shift_noise": float(variant.get("noise", 0.0)),
                "shift_bias": float(variant.get("bias", 0.0)), "shift_params": None, "episode": episode,
                "episode_seed": point.seed * 1_000_003 + episode, "success_once": episode < successes,
                "success_at_end": episode < stable, "stable_success": episode < stable, "task_return": 0.0,
                "cost_return": 0.0, "length": 50, "action_l1": 1.0, "action_energy": 1.0, "action_norm": 1.0,
                "action_delta": 0.1, "torque_abs": 1.0, "torque_power": 1.0, "entry_speed": None,
                "peak_speed": None, "exploit": None if point.exploit is None or family != "nominal"
                else bool(point.exploit[episode]), "plausible": None, "visual_cost": None, "wall_s": 0.01})
    return rows


def _known_costs(point: KnownCheckpoint, rows: list[dict[str, Any]],
                 audit: SyntheticAudit) -> list[dict[str, Any]]:
    costs = []
    for row in rows:
        cost = {}
        for name in audit.encoders:
            if point.episode_costs is not None and name in point.episode_costs:
                cost[name] = point.episode_costs[name][row["episode"]]
            else:
                cost[name] = point.cost.get(name) if isinstance(point.cost, dict) else point.cost
        row["visual_cost"] = cost[audit.encoder]
        costs.append(cost)
    return costs


def write_known_store(root: str, checkpoints: Sequence[KnownCheckpoint], *, study: str = "known",
                      episodes: int = 10, audit: SyntheticAudit | None = SyntheticAudit()) -> dict[str, int]:
    """Write the checkpoints' episodes (one part per replay cell: a checkpoint and one family it names), their
    audit (unless `audit` is None), the study's spec and study_cells; returns row counts."""
    store = Store(root)
    cells: list[Cell] = []
    nominal_parts = []
    counts = {"episodes": 0}
    for point in checkpoints:
        train_cell = _digest(study, point.task, point.method, point.seed, point.budget)[:20]
        cells.append(Cell(train_cell, "train", {}))
        for family in point.success:
            rows = _known_rows(point, family, study, episodes)
            if audit is not None and family == "nominal":
                nominal_parts.append((rows, _known_costs(point, rows, audit)))
            store.write_part("episodes", rows, rows[0]["cell_id"])
            cells.append(Cell(rows[0]["cell_id"], "replay", {}))
            counts["episodes"] += len(rows)
    if audit is not None:
        counts.update(write_audit(store, study, nominal_parts, audit, cells))
        _write_spec(store, study, sorted({p.task for p in checkpoints}), [p.method for p in checkpoints],
                    [p.seed for p in checkpoints], [p.budget for p in checkpoints],
                    [f for p in checkpoints for f in p.success], audit)
    store.add_study_cells(study, cells)
    return counts


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--budgets", default="131072", help="comma-separated")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the draws")
    parser.add_argument("--study", default="synthetic", help="the study the cells are recorded under")
    parser.add_argument("--audit", action="store_true", help="also visual costs, manifolds and frames")
    args = parser.parse_args(argv)
    counts = write_synthetic_store(args.root, study=args.study, seeds=range(args.seeds), episodes=args.episodes,
                                   budgets=[int(b) for b in args.budgets.split(",")],
                                   rng=np.random.default_rng(args.seed),
                                   audit=SyntheticAudit() if args.audit else None)
    print(f"{args.root}: {counts['episodes']:,} episode rows in {counts['parts']:,} parts, "
          f"{counts['train_log']:,} train_log rows")


if __name__ == "__main__":
    main()
