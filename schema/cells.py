"""Cells and their identity: a cell id is the hash of the canonical, fully resolved cell, and nothing else.

A training run is one (task, method, seed, PPO and env settings); its budgets are checkpoints along it, cut every
`ppo.checkpoint_every` env steps. A **train cell** is one segment of a run: it continues the run from the previous
checkpoint (its one dependency, the train cell of the segment before) to `budget`, and commits the checkpoint there
together with the state the next segment resumes from. A **replay cell** replays the checkpoint of one train cell
under one family (all its variants).

No study name is hashed: a study is a named selection of cells (the store's `study_cells`), so two studies that
ask for the same run or the same replay share one cell, and a study asking for a larger budget than any before it
trains only the segments no study has trained yet. The canonical form is JSON with sorted keys and no spaces, so key
order and formatting in the YAML never change an id; every value that changes results (method with its defaults
filled in, PPO and env settings, the checkpoint boundary, variants, episode count, worker semantics version) does.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

from pgsim.schema.audit_spec import AuditConfig
from pgsim.schema.cell_models import CellPayload
from pgsim.schema.registry import WORKER_SEMANTICS_VERSION, known_task, mesh_identity
from pgsim.schema.spec import CellKind, ReplayConfig, StudySpec

ID_LENGTH = 20  # hex characters of sha256: 80 bits, collision-free for any grid a person can run


@dataclass(frozen=True, slots=True)
class Cell:
    """One unit of work. `identity` is what is hashed. `parent` is the identity of the train cell a replay
    evaluates (its id is in the replay's identity, so the parent's content is too; the worker checks the hash)."""

    cell_id: str
    kind: CellKind
    identity: dict[str, Any]
    deps: tuple[str, ...] = ()
    parent: dict[str, Any] | None = field(default=None, compare=False)
    # Where this machine keeps inputs the identity names by digest (e.g. the CLIP weights file): not hashed, since
    # the same bytes at another path give the same results; the worker checks the digest.
    locations: dict[str, str] | None = field(default=None, compare=False)
    # How this cell's work is run, where that cannot change its results (ManiSkill's `stepper`): not hashed.
    runtime: dict[str, str] | None = field(default=None, compare=False)

    @property
    def train(self) -> dict[str, Any]:
        """The identity of the train cell this replay evaluates (its `parent`); a train cell's own identity."""
        if self.kind == "train":
            return self.identity
        if self.parent is None:
            raise LookupError(f"{self.kind} cell {self.cell_id} has no train cell")
        return self.parent

    @property
    def steps(self) -> int:
        """Env steps this cell trains (a train cell's segment); 0 for the others."""
        if self.kind != "train":
            return 0
        steps: int = self.identity["ppo"]["checkpoint_every"]
        return steps

    @property
    def run_id(self) -> str | None:
        identity = self.parent if self.kind == "replay" else self.identity
        return None if identity is None or identity.get("kind") != "train" else run_id_of(identity)

    def payload(self) -> CellPayload:
        """What a worker receives: the cell typed (its identity validated into its kind's model)."""
        return CellPayload.model_validate({
            "cell_id": self.cell_id, "kind": self.kind, "identity": self.identity, "parent": self.parent,
            "deps": self.deps, "locations": self.locations or {}, "runtime": self.runtime or {}})


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def hash_canonical(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:ID_LENGTH]


def cell_id_of(identity: dict[str, Any]) -> str:
    """Reference definition of a cell id; `expand_cells` builds the same string faster from fragments."""
    return hash_canonical(canonical_json(identity))


def draw_id(cell_id: str, identity: dict[str, Any]) -> str:
    """The id a replay's episode seeds are drawn from: the replay's own id, or, for a replay whose identity says
    `paired_draws`, the id of the same replay at the default policy and horizon, so both draw the same episodes
    (the same initial states; with `policy: sample`, the same noise streams too)."""
    if not identity.get("paired_draws"):
        return cell_id
    return cell_id_of({key: value for key, value in identity.items() if key not in ReplayConfig.SETTING_KEYS})


def run_id_of(train_identity: dict[str, Any]) -> str:
    """The id of the training run a train cell is a segment of: its identity without the budget."""
    run = {key: value for key, value in train_identity.items() if key != "budget"}
    return hash_canonical(canonical_json({**run, "kind": "run"}))


def segment_identity(train_identity: dict[str, Any], budget: int) -> dict[str, Any]:
    """The identity of the same run's train cell that ends at `budget` (a checkpoint boundary)."""
    return {**train_identity, "budget": budget}


def previous_budgets(train_identity: dict[str, Any]) -> list[int]:
    """Checkpoint boundaries before this train cell's budget, latest first (where a resume can start)."""
    every = train_identity["ppo"]["checkpoint_every"]
    return list(range(train_identity["budget"] - every, 0, -every))


def _object_from_fragments(fragments: dict[str, str]) -> str:
    """Canonical JSON of a mapping whose values are already canonical JSON strings (same as canonical_json)."""
    return "{" + ",".join(f"{json.dumps(key)}:{fragments[key]}" for key in sorted(fragments)) + "}"


def expand_cells(spec: StudySpec) -> list[Cell]:
    """All cells of a study, train cells first (each run's segments in order); a replay cell depends on the train
    cell of its checkpoint, a train cell on the segment before it.

    A method with a visual cost (clip_reward) trains against a manifold fit from other checkpoints of the study, so
    its cells come after those: the other methods' train and replay cells, then the audit cells that fit the
    visual methods' manifolds, then the visual methods' train and replay cells (each of their train cells also
    depends on its manifold's audit cell), then the study's audit cells. The list is always in dependency order.

    Shared fragments (method, PPO and env settings, variants) are serialized once, so a 100,000-cell grid
    expands in about a second.
    """
    version = json.dumps(WORKER_SEMANTICS_VERSION)
    ppo_dict = spec.ppo.model_dump()
    ppo = canonical_json(ppo_dict)
    every = spec.ppo.checkpoint_every
    boundaries = list(range(every, max(spec.budgets) + 1, every))
    replayed = set(spec.budgets)
    methods = [(m, canonical_json(m)) for m in spec.resolved_methods() if "visual" not in m]
    visual_methods = [m for m in spec.resolved_methods() if "visual" in m]
    families = [(name, variants, canonical_json(variants))
                for name, variants in spec.replay.resolved_families().items()]
    episodes = json.dumps(spec.replay.episodes)
    frames_dict = None if spec.replay.frames is None else spec.replay.frames.model_dump()
    extras: dict[str, str] = {} if frames_dict is None else {"frames": canonical_json(frames_dict)}  # absent when off
    replay_extras: dict[str, Any] = {} if frames_dict is None else {"frames": frames_dict}
    traced = spec.replay.trajectories
    if traced:  # absent when off, as frames
        extras["trajectories"] = json.dumps(traced)
        replay_extras["trajectories"] = traced
    for key, value in spec.replay.identity_extras().items():  # policy, horizon: absent at their defaults
        extras[key] = json.dumps(value)
        replay_extras[key] = value
    train_kind, replay_kind = json.dumps("train"), json.dumps("replay")
    audit = spec.audit
    audited = set() if audit is None else set(audit.audited_families(list(spec.replay.families)))
    audit_dict = None if audit is None else _replay_audit(audit)
    clip_path = None if audit is None or "clip" not in audit.encoders else audit.clip_path()
    locations = None if clip_path is None else {"clip_checkpoint": clip_path}

    def expand_run(task: str, env_dict: dict[str, Any], run_fragments: dict[str, str], method: dict[str, Any],
                   seed: int, train_cells: list[Cell], replay_cells: list[Cell], extra_deps: tuple[str, ...] = (),
                   train_locations: dict[str, str] | None = None) -> None:
        """The train cells of one run (segment by segment) and the replay cells of its replayed checkpoints."""
        previous: tuple[str, ...] = ()
        for budget in boundaries:
            budget_json = json.dumps(budget)
            train_id = hash_canonical(_object_from_fragments({**run_fragments, "budget": budget_json}))
            identity = {"kind": "train", "task": task, "method": method, "seed": seed, "budget": budget,
                        "ppo": ppo_dict, "env": env_dict, "version": WORKER_SEMANTICS_VERSION}
            train_cells.append(Cell(train_id, "train", identity, previous + extra_deps, locations=train_locations,
                                    runtime=runtimes[task]))
            previous = (train_id,)
            if budget not in replayed:
                continue
            for family, variants, variants_json in families:
                replay_fragments = {"budget": budget_json, "episodes": episodes, "family": json.dumps(family),
                                    "kind": replay_kind, "train_cell_id": json.dumps(train_id),
                                    "variants": variants_json, "version": version, **extras}
                audit_extra = {"audit": audit_dict} if family in audited else {}
                if audit_extra:
                    replay_fragments["audit"] = canonical_json(audit_dict)
                replay_id = hash_canonical(_object_from_fragments(replay_fragments))
                replay_cells.append(Cell(replay_id, "replay", {
                    "kind": "replay", "train_cell_id": train_id, "budget": budget, "family": family,
                    "variants": variants, "episodes": spec.replay.episodes,
                    "version": WORKER_SEMANTICS_VERSION, **replay_extras, **audit_extra}, (train_id,),
                    identity, locations if audit_extra else None, runtimes[task]))

    def run_fragments(env: str, method_json: str, seed: int, task_json: str) -> dict[str, str]:
        return {"env": env, "kind": train_kind, "method": method_json, "ppo": ppo, "seed": json.dumps(seed),
                "task": task_json, "version": version}

    # what steps each task's simulator: how its cells run, not what they compute (so not in any id)
    steppers = {task: spec.env.stepper_for(task) for task in spec.tasks}
    runtimes = {task: None if stepper is None else {"stepper": stepper} for task, stepper in steppers.items()}
    train_cells: list[Cell] = []
    replay_cells: list[Cell] = []
    for task in spec.tasks:
        env_dict = spec.env.resolve(known_task(task))
        env = canonical_json(env_dict)
        task_json = json.dumps(task)
        for method, method_json in methods:
            for seed in spec.seeds:
                expand_run(task, env_dict, run_fragments(env, method_json, seed, task_json), method, seed,
                           train_cells, replay_cells)
    manifold_cells: dict[str, Cell] = {}
    visual_train: list[Cell] = []
    visual_replay: list[Cell] = []
    for task in spec.tasks:
        env_dict = spec.env.resolve(known_task(task))
        env = canonical_json(env_dict)
        task_json = json.dumps(task)
        for method in visual_methods:
            assert audit is not None  # the spec requires an audit of a study with a visual method
            manifold = _manifold_cell(audit, task, method["visual"]["manifold"], replay_cells)
            manifold_cells.setdefault(manifold.cell_id, manifold)
            cell_method = {**method, "visual": _visual_term(audit, method["visual"]["stride"], manifold.cell_id)}
            method_json = canonical_json(cell_method)
            train_locations = locations if audit.encoder == "clip" else None
            for seed in spec.seeds:
                expand_run(task, env_dict, run_fragments(env, method_json, seed, task_json), cell_method, seed,
                           visual_train, visual_replay, (manifold.cell_id,), train_locations)
    audit_cells = [] if audit is None else expand_audit_cells(spec, replay_cells + visual_replay)
    audit_cells = [cell for cell in audit_cells if cell.cell_id not in manifold_cells]
    return train_cells + replay_cells + list(manifold_cells.values()) + visual_train + visual_replay + audit_cells


def _visual_term(audit: AuditConfig, stride: int, manifold_cell_id: str) -> dict[str, Any]:
    """A visual method's term as its train cells hold it (schema.spec.VisualTerm): the study's primary audit
    encoder at the audit's frame size and batch, against the manifold of one audit cell (its id: content)."""
    return {"stride": stride, "encoder": audit.encoder, "weights": audit.weights()[audit.encoder],
            "size": audit.size, "batch": audit.batch, "manifold_cell_id": manifold_cell_id,
            "meshes": mesh_identity(audit.meshes)}


def _manifold_cell(audit: AuditConfig, task: str, source: dict[str, Any], replay_cells: list[Cell]) -> Cell:
    """The audit cell a visual method's manifold comes from: fit from (and scoring) the nominal replays of the
    `source` method's checkpoints of `task` at the source budget, with the primary encoder."""
    nominal = sorted(cell.cell_id for cell in replay_cells
                     if cell.identity["family"] == "nominal" and cell.identity["budget"] == source["budget"]
                     and cell.train["task"] == task and cell.train["method"]["name"] == source["method"])
    return audit_cell(audit, task, source["budget"], audit.encoder, nominal, nominal)


def _replay_audit(audit: AuditConfig) -> dict[str, Any]:
    """What an audited replay adds to its identity: how it renders, and which encoders (with weights) embed."""
    return {"encoders": audit.encoders, "weights": audit.weights(), "size": audit.size, "every": audit.every,
            "saved_episodes": audit.saved_episodes, "batch": audit.batch, "meshes": mesh_identity(audit.meshes)}


def expand_audit_cells(spec: StudySpec, replay_cells: list[Cell]) -> list[Cell]:
    """One audit cell per (task, budget, encoder): it depends on every audited replay of that task and budget,
    fits the manifold from the successful nominal episodes of the `fit` replays (the fit methods' nominal
    replays), and scores every episode of the `scored` ones. Both lists are in the identity, so the fit set a
    cost was measured against is part of what its id means."""
    audit = spec.audit
    if audit is None:
        return []
    fit_methods = None if audit.fit_methods is None else set(audit.fit_methods)
    groups: dict[tuple[str, int], dict[str, list[str]]] = {}
    for cell in replay_cells:
        if "audit" not in cell.identity:
            continue
        key = (cell.train["task"], cell.identity["budget"])
        group = groups.setdefault(key, {"scored": [], "fit": []})
        group["scored"].append(cell.cell_id)
        if cell.identity["family"] == "nominal" and (fit_methods is None
                                                    or cell.train["method"]["name"] in fit_methods):
            group["fit"].append(cell.cell_id)
    return [audit_cell(audit, task, budget, encoder, group["fit"], group["scored"])
            for (task, budget), group in groups.items() for encoder in audit.encoders]


def audit_cell(audit: AuditConfig, task: str, budget: int, encoder: str, fit: list[str], scored: list[str]) -> Cell:
    """The audit cell that fits a manifold from the `fit` replays' successful nominal episodes and scores every
    episode of the `scored` ones (its dependencies) with one encoder."""
    identity = {"kind": "audit", "task": task, "budget": budget, "encoder": encoder,
                "weights": audit.weights()[encoder], "k": audit.k, "fit_success": audit.fit_success,
                "fit": sorted(fit), "scored": sorted(scored), "version": WORKER_SEMANTICS_VERSION}
    return Cell(cell_id_of(identity), "audit", identity, tuple(sorted(scored)))


def noop_cell(index: int, *, sleep_s: float = 0.0, fail: bool = False, study: str = "noop") -> Cell:
    """A cell that does nothing (or raises): for scheduler benchmarks and failure-handling tests. `study` only
    keeps the noop cells of different tests or benchmarks apart."""
    identity = {"kind": "noop", "study": study, "index": index, "sleep_s": sleep_s, "fail": fail,
                "version": WORKER_SEMANTICS_VERSION}
    return Cell(cell_id_of(identity), "noop", identity)


def count_by_kind(cells: list[Cell]) -> dict[CellKind, int]:
    counts: dict[CellKind, int] = {}
    for cell in cells:
        counts[cell.kind] = counts.get(cell.kind, 0) + 1
    return counts
