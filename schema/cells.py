"""Cells and their identity: a cell id is the hash of the canonical, fully resolved cell.

A train cell is one PPO run of (task, method, seed) that cuts a checkpoint at every budget of the study. A replay
cell replays one of those checkpoints under one family (all its variants). The canonical form is JSON with sorted
keys and no spaces, so key order and formatting in the YAML never change an id; every value that changes results
(method with its defaults filled in, PPO and env settings, variants, episode count, worker semantics version)
does.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from pgsim.schema.registry import WORKER_SEMANTICS_VERSION, task_info
from pgsim.schema.spec import StudySpec

ID_LENGTH = 20  # hex characters of sha256: 80 bits, collision-free for any grid a person can run


@dataclass(frozen=True, slots=True)
class Cell:
    """One unit of work. `identity` is what is hashed; `labels` repeat facts of the parent for the rows."""

    cell_id: str
    kind: str  # "train" | "replay" | "noop"
    identity: dict[str, Any]
    labels: dict[str, Any] = field(default_factory=dict)
    deps: tuple[str, ...] = ()

    def payload(self) -> dict[str, Any]:
        """What a worker receives: plain JSON-able data."""
        return {"cell_id": self.cell_id, "kind": self.kind, "identity": self.identity, "labels": self.labels,
                "deps": list(self.deps)}


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def hash_canonical(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


def cell_id_of(identity: dict[str, Any]) -> str:
    """Reference definition of a cell id; `expand_cells` builds the same string faster from fragments."""
    return hash_canonical(canonical_json(identity))


def _object_from_fragments(fragments: dict[str, str]) -> str:
    """Canonical JSON of a mapping whose values are already canonical JSON strings (same as canonical_json)."""
    return "{" + ",".join(f"{json.dumps(key)}:{fragments[key]}" for key in sorted(fragments)) + "}"


def expand_cells(spec: StudySpec) -> list[Cell]:
    """All cells of a study, train cells first; a replay cell depends on the train cell of its checkpoint.

    Shared fragments (method, PPO and env settings, variants) are serialized once, so a 100,000-cell grid
    expands in about a second.
    """
    version = json.dumps(WORKER_SEMANTICS_VERSION)
    study = json.dumps(spec.study)
    ppo_dict = spec.ppo.model_dump()
    ppo = canonical_json(ppo_dict)
    budgets = canonical_json(spec.budgets)
    methods = [(m, canonical_json(m)) for m in spec.resolved_methods()]
    families = [(name, variants, canonical_json(variants)) for name, variants in spec.replay.resolved_families().items()]
    episodes = json.dumps(spec.replay.episodes)
    frames_dict = None if spec.replay.frames is None else spec.replay.frames.model_dump()
    frames = {} if frames_dict is None else {"frames": canonical_json(frames_dict)}  # absent when off: old ids hold
    traced = spec.replay.trajectories
    if traced:  # absent when off, as frames: ids of studies without it are unchanged
        frames["trajectories"] = json.dumps(traced)
    train_kind, replay_kind = json.dumps("train"), json.dumps("replay")

    train_cells: list[Cell] = []
    replay_cells: list[Cell] = []
    for task in spec.tasks:
        env_dict = spec.env.resolve(task_info(task))
        env = canonical_json(env_dict)
        task_json = json.dumps(task)
        for method, method_json in methods:
            for seed in spec.seeds:
                train_fragments = {"budgets": budgets, "env": env, "kind": train_kind, "method": method_json,
                                   "ppo": ppo, "seed": json.dumps(seed), "study": study, "task": task_json,
                                   "version": version}
                train_id = hash_canonical(_object_from_fragments(train_fragments))
                labels = {"study": spec.study, "task": task, "method": method, "seed": seed}
                train_cells.append(Cell(train_id, "train", {
                    "kind": "train", "study": spec.study, "task": task, "method": method, "seed": seed,
                    "budgets": list(spec.budgets), "ppo": ppo_dict, "env": env_dict,
                    "version": WORKER_SEMANTICS_VERSION}, labels))
                for budget in spec.budgets:
                    budget_json = json.dumps(budget)
                    for family, variants, variants_json in families:
                        replay_fragments = {"budget": budget_json, "episodes": episodes, "family": json.dumps(family),
                                            "kind": replay_kind, "study": study,
                                            "train_cell_id": json.dumps(train_id), "variants": variants_json,
                                            "version": version, **frames}
                        replay_id = hash_canonical(_object_from_fragments(replay_fragments))
                        replay_cells.append(Cell(replay_id, "replay", {
                            "kind": "replay", "study": spec.study, "train_cell_id": train_id, "budget": budget,
                            "family": family, "variants": variants, "episodes": spec.replay.episodes,
                            "version": WORKER_SEMANTICS_VERSION,
                            **({} if frames_dict is None else {"frames": frames_dict}),
                            **({"trajectories": traced} if traced else {})},
                            {**labels, "env": env_dict}, (train_id,)))
    return train_cells + replay_cells


def noop_cell(index: int, *, sleep_s: float = 0.0, fail: bool = False, study: str = "noop") -> Cell:
    """A cell that does nothing (or raises): for scheduler benchmarks and failure-handling tests."""
    identity = {"kind": "noop", "study": study, "index": index, "sleep_s": sleep_s, "fail": fail,
                "version": WORKER_SEMANTICS_VERSION}
    return Cell(cell_id_of(identity), "noop", identity, {"study": study})


def count_by_kind(cells: list[Cell]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for cell in cells:
        counts[cell.kind] = counts.get(cell.kind, 0) + 1
    return counts
