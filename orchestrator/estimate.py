"""What a set of studies costs before it runs: cells, what they share, what a store already has, env steps still to
train and an estimate of core-hours.

Pure functions over expanded cells (schema.cells), the set of committed cell ids and measured rates; reading a store
is cli_plan's job. Studies share cells by id (no study name is hashed), so the distinct cells of several studies are
what running all of them costs, and a study given after another pays only for the cells it adds.

The estimate is rate times work: a train cell costs its segment's env steps over the task's training steps/s plus
its start-up (building the simulator, resuming, writing the checkpoint), a replay cell its episodes (variants x
episodes) times the task's seconds per replayed episode, an audit cell a small default per replay it scores, each
times the CPUs its study declares for that kind of cell. Rates come from the store's own `train_log.steps_per_s` and
`episodes.wall_s` when it has rows for the task, else from the defaults below, and the plan says which. It counts
compute only: not the time a cell waits for its dependency or for a free core.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pgsim.schema.cells import Cell, expand_cells
from pgsim.schema.registry import task_info
from pgsim.schema.spec import StudySpec

# Defaults for the built-in tasks, measured once at main a667ade on this project's 2-core machine while other work
# ran on it (load ~3), so a store's own rates are better: the median per-iteration `steps_per_s` of one 16,384-step
# train segment (PPO defaults for ManiSkill, dags/toy.yaml's PPO for the toy) and the median `wall_s` of its
# nominal + action_shift replays (120 episodes), as a store gives them. PokeCube's peg makes it ~2.6x slower to
# step (checked again side by side with PushCube in one run: 0.38x both times). Other tasks (gym:<id>,
# maniskill:<id>) have no default: only what a store measured.
DEFAULT_TRAIN_STEPS_PER_S = {"PushCube-v1": 433.0, "PullCube-v1": 439.0, "PokeCube-v1": 166.0,
                             "PointMass1D-v0": 53000.0}
DEFAULT_REPLAY_S_PER_EPISODE = {"PushCube-v1": 0.117, "PullCube-v1": 0.139, "PokeCube-v1": 0.345,
                                "PointMass1D-v0": 0.0003}
# The lean stepper (workers/envs/lean.py, the default where it covers the task) over ManiSkill's env.step(): the
# defaults above are ManiSkill-stepper rates, and a cell the lean stepper runs is planned at them times these
# (train steps/s, replay episodes/s): benchmarks/lean_stepper.py's side-by-side PPO and replay ratios, measured on
# this 2-core machine with one niced study beside it.
DEFAULT_LEAN_SPEEDUP = {"PushCube-v1": (2.92, 3.03), "PullCube-v1": (2.57, 2.88), "PokeCube-v1": (4.42, 4.76)}
# What a train cell spends outside its PPO iterations (building the simulator, loading the resume state, writing
# the checkpoint and parts): the cell's wall time in the ledger minus its iterations' time, same runs (the toy's
# from a second segment in the same worker: the first cell of a worker process also pays its imports). No store
# column measures it, so it is always this default. (A replay's `wall_s` already includes its scene builds.)
DEFAULT_TRAIN_START_S = {"PushCube-v1": 8.0, "PullCube-v1": 12.0, "PokeCube-v1": 7.0, "PointMass1D-v0": 0.1}
# An audit cell reads two parts per replay it scores and runs one kNN pass over the embedded frames: cheap next to
# the replays that render and embed them (whose `wall_s` includes that). A rough figure per scored replay, not a
# measured rate: the toy's audit cell over 8 replays (96 episodes, 480 frames) took 0.12 s here
# (tests/test_audit_study.py); the kNN pass grows with frames squared, so a large ManiSkill fit set costs more.
DEFAULT_AUDIT_S_PER_REPLAY = 0.05
KIND_LABELS = {"maniskill": "ManiSkill CPU", "toy": "the toy", "gym": "gymnasium"}
DEFAULTS_MEASURED_AT = ("measured once at main a667ade on a 2-core machine with other work running "
                        "(orchestrator/estimate.py)")


@dataclass(frozen=True)
class Measured:
    """A rate measured in a store: its median value over `rows` rows of `cells` cells (a sample of `of_cells`)."""

    value: float
    rows: int
    cells: int
    of_cells: int

    def describe(self, what: str) -> str:
        sample = f", a sample of the {self.of_cells:,}" if self.of_cells > self.cells else ""
        cells = f"{self.cells:,} cell" + ("" if self.cells == 1 else "s")
        return f"measured in the store (median of {self.rows:,} {what} of {cells}{sample})"


@dataclass(frozen=True)
class TaskRate:
    """The rates one task's cells are estimated with, and where each came from."""

    task: str
    train_steps_per_s: float | None
    train_source: str
    replay_s_per_episode: float | None
    replay_source: str
    train_start_s: float = 0.0
    train_start_source: str = "none"
    stepper: str | None = None  # a ManiSkill task's stepper (its cells' runtime); None for the toy and gym

    @property
    def label(self) -> str:
        """The task as the plan names it: "PushCube-v1 (ManiSkill CPU, lean stepper)"."""
        return f"{self.task} ({task_label(self.task)}{'' if self.stepper is None else f', {self.stepper} stepper'})"

    def as_dict(self) -> dict[str, Any]:
        return {"task": self.task, "stepper": self.stepper, "train_steps_per_s": self.train_steps_per_s,
                "train_source": self.train_source,
                "train_start_s": self.train_start_s, "train_start_source": self.train_start_source,
                "replay_s_per_episode": self.replay_s_per_episode, "replay_source": self.replay_source}


@dataclass
class Cost:
    """The work of a set of cells: counts by kind, committed, env steps, episodes and estimated core-seconds."""

    cells: dict[str, int] = field(default_factory=dict)
    committed: int = 0
    train_steps: int = 0
    steps_to_train: int = 0
    episodes_to_replay: int = 0
    core_seconds: float = 0.0
    unestimated_cells: int = 0  # cells to run whose task has neither a measured nor a default rate
    retrained_cells: int = 0  # cells to run that retrain their run first (a pruned resume state or checkpoint)
    retrained_steps: int = 0  # the env steps they retrain, within steps_to_train

    @property
    def total(self) -> int:
        return sum(self.cells.values())

    def add(self, cell: Cell, committed: bool, seconds: float | None, retrain_steps: int = 0) -> None:
        """Count a cell; `retrain_steps`: env steps it retrains first (retrain_steps: what `pgsim prune` removed)."""
        self.cells[cell.kind] = self.cells.get(cell.kind, 0) + 1
        self.train_steps += cell.steps
        if committed:
            self.committed += 1
            return
        self.steps_to_train += cell.steps + retrain_steps
        self.retrained_cells += 1 if retrain_steps else 0
        self.retrained_steps += retrain_steps
        self.episodes_to_replay += replay_episodes(cell)
        if seconds is None:
            self.unestimated_cells += 1
        else:
            self.core_seconds += seconds

    def __iadd__(self, other: Cost) -> Cost:
        for kind, count in other.cells.items():
            self.cells[kind] = self.cells.get(kind, 0) + count
        self.committed += other.committed
        self.train_steps += other.train_steps
        self.steps_to_train += other.steps_to_train
        self.episodes_to_replay += other.episodes_to_replay
        self.core_seconds += other.core_seconds
        self.unestimated_cells += other.unestimated_cells
        self.retrained_cells += other.retrained_cells
        self.retrained_steps += other.retrained_steps
        return self

    def as_dict(self) -> dict[str, Any]:
        return {"cells": dict(self.cells), "total": self.total, "committed": self.committed,
                "train_steps": self.train_steps, "steps_to_train": self.steps_to_train,
                "episodes_to_replay": self.episodes_to_replay, "core_hours": self.core_seconds / 3600,
                "unestimated_cells": self.unestimated_cells, "retrained_cells": self.retrained_cells,
                "retrained_steps": self.retrained_steps}


@dataclass
class StudyEstimate:
    """One study's cost run on its own against the store, and what it shares with the other given studies."""

    study: str
    cost: Cost
    shared: int  # its cells that at least one other given study also has
    new: int  # its cells that no study given before it has: what it adds when the studies run in the given order
    shared_with: dict[str, int]  # other study -> cells both have

    def as_dict(self) -> dict[str, Any]:
        return {"study": self.study, **self.cost.as_dict(), "shared_with_others": self.shared,
                "new_after_earlier": self.new, "shared_with": dict(self.shared_with)}


@dataclass
class Estimate:
    studies: list[StudyEstimate]
    distinct: Cost  # every cell of the given studies once: what running them all costs
    separately: Cost  # the sum over the studies, each as if no other existed
    rates: list[TaskRate]

    @property
    def steps_ratio(self) -> float | None:
        """Distinct env steps over the steps of the studies summed: the pool's saving (1.0 = nothing shared)."""
        return self.distinct.train_steps / self.separately.train_steps if self.separately.train_steps else None

    @property
    def cells_ratio(self) -> float | None:
        return self.distinct.total / self.separately.total if self.separately.total else None

    def as_dict(self) -> dict[str, Any]:
        return {"studies": [study.as_dict() for study in self.studies], "distinct": self.distinct.as_dict(),
                "separately": self.separately.as_dict(), "steps_ratio": self.steps_ratio,
                "cells_ratio": self.cells_ratio, "rates": [rate.as_dict() for rate in self.rates],
                "defaults": DEFAULTS_MEASURED_AT}


# -- the work of one cell ------------------------------------------------------------------------------------------
def cell_task(cell: Cell) -> str:
    """The task a train, replay or audit cell runs (a replay's is its parent run's)."""
    task: str = cell.train["task"] if cell.kind == "replay" else cell.identity["task"]
    return task


def cell_stepper(cell: Cell) -> str | None:
    """What steps a ManiSkill cell's simulator (its runtime, not its identity); None for the toy and gym tasks."""
    return (cell.runtime or {}).get("stepper")


def default_rates(task: str, stepper: str | None = None) -> tuple[float | None, float | None]:
    """(train steps/s, replay s per episode) a task is planned at without a store's rates, for its stepper."""
    train, replay = DEFAULT_TRAIN_STEPS_PER_S.get(task), DEFAULT_REPLAY_S_PER_EPISODE.get(task)
    if stepper == "lean" and task in DEFAULT_LEAN_SPEEDUP and train is not None and replay is not None:
        faster_train, faster_replay = DEFAULT_LEAN_SPEEDUP[task]
        train, replay = train * faster_train, replay / faster_replay
    return train, replay


def replay_episodes(cell: Cell) -> int:
    """Episodes a replay cell rolls out: every variant of its family, `episodes` each; 0 for the other kinds."""
    if cell.kind != "replay":
        return 0
    episodes: int = len(cell.identity["variants"]) * cell.identity["episodes"]
    return episodes


def cell_seconds(cell: Cell, rate: TaskRate | None, retrain_steps: int = 0) -> float | None:
    """Seconds one cell computes on the rates of its task (`retrain_steps` more env steps where it first retrains
    its run from an earlier step: a train cell after a pruned resume state, a replay of a pruned checkpoint); None
    when the task has no rate for its kind."""
    if cell.kind == "audit":
        return len(cell.identity["scored"]) * DEFAULT_AUDIT_S_PER_REPLAY
    if cell.kind == "train":
        if rate is None or rate.train_steps_per_s is None:
            return None
        return rate.train_start_s + (cell.steps + retrain_steps) / rate.train_steps_per_s
    if cell.kind == "replay":
        if rate is None or rate.replay_s_per_episode is None:
            return None
        retrain_s = 0.0
        if retrain_steps:
            if rate.train_steps_per_s is None:
                return None
            retrain_s = rate.train_start_s + retrain_steps / rate.train_steps_per_s
        return replay_episodes(cell) * rate.replay_s_per_episode + retrain_s
    return 0.0


# -- rates ---------------------------------------------------------------------------------------------------------
def task_rate(task: str, train: Measured | None, replay: Measured | None, stepper: str | None = None) -> TaskRate:
    """A task's rates: measured in the store where it has rows (whichever stepper ran them), else the task's
    default for its stepper (or none)."""
    label = task_label(task)
    default_train, default_replay = default_rates(task, stepper)
    steps_per_s = train.value if train else default_train
    if train:
        train_source = train.describe("PPO iterations")
    else:
        train_source = "default" if steps_per_s is not None else f"no rate: no train_log rows in the store, and " \
                                                                 f"{label} tasks have no default"
    seconds = replay.value if replay else default_replay
    if replay:
        replay_source = replay.describe("episodes")
    else:
        replay_source = "default" if seconds is not None else f"no rate: no episodes in the store, and {label} " \
                                                              "tasks have no default"
    start_s = DEFAULT_TRAIN_START_S.get(task, 0.0)
    start_source = "default" if task in DEFAULT_TRAIN_START_S else "none known, not counted"
    return TaskRate(task, steps_per_s, train_source, seconds, replay_source, start_s, start_source, stepper)


def task_label(task: str) -> str:
    """What kind of task it is, for people: ManiSkill CPU, the toy, gymnasium."""
    info = task_info(task)
    kind = "unknown" if info is None else info.kind
    return KIND_LABELS.get(kind, kind)


# -- the plan ------------------------------------------------------------------------------------------------------
def estimate_studies(specs: list[StudySpec], committed: set[str],
                     measured_train: dict[str, Measured] | None = None,
                     measured_replay: dict[str, Measured] | None = None) -> Estimate:
    """The plan of `specs` together against a store holding the `committed` cell ids and the measured rates
    (task -> Measured; none: an empty store). Specs are taken in the given order for `StudyEstimate.new`."""
    expanded = [expand_cells(spec) for spec in specs]
    return plan_cells([spec.study for spec in specs], expanded, [cpus_by_kind(spec) for spec in specs], committed,
                      measured_train or {}, measured_replay or {})


def cpus_by_kind(spec: StudySpec) -> dict[str, float]:
    return {kind: request.num_cpus for kind, request in spec.resources.by_kind().items()}


ESTIMATED_KINDS = ("train", "replay", "audit")


def plan_cells(names: list[str], expanded: list[list[Cell]], cpus: list[dict[str, float]], committed: set[str],
               measured_train: dict[str, Measured], measured_replay: dict[str, Measured],
               retrain: dict[str, int] | None = None) -> Estimate:
    """The plan of expanded studies; `retrain`: train cell id -> env steps it retrains first (retrain_steps)."""
    retrain = retrain or {}
    keys = sorted({(cell_task(cell), cell_stepper(cell) or "") for cells in expanded for cell in cells
                   if cell.kind in ("train", "replay")})
    rates = {(task, stepper): task_rate(task, measured_train.get(task), measured_replay.get(task), stepper or None)
             for task, stepper in keys}
    owners = studies_by_cell(expanded)
    distinct, separately, studies = Cost(), Cost(), []
    for index, (name, cells) in enumerate(zip(names, expanded)):
        cost, shared, new = Cost(), 0, 0
        shared_with: dict[str, int] = {}
        for cell in cells:
            is_committed = cell.cell_id in committed
            rate = rates.get((cell_task(cell), cell_stepper(cell) or ""))  # (an audit cell needs none)
            extra = retrain.get(cell.cell_id, 0)
            seconds = cell_seconds(cell, rate, extra) if cell.kind in ESTIMATED_KINDS else 0.0
            seconds = None if seconds is None else seconds * cpus[index].get(cell.kind, 1.0)
            cost.add(cell, is_committed, seconds, extra)
            holders = owners[cell.cell_id]
            if len(holders) > 1:
                shared += 1
                for other in holders:
                    if other != index:
                        shared_with[names[other]] = shared_with.get(names[other], 0) + 1
            if holders[0] == index:  # the first study given that has it
                new += 1
                distinct.add(cell, is_committed, seconds, extra)
        separately += cost
        studies.append(StudyEstimate(name, cost, shared, new, shared_with))
    return Estimate(studies, distinct, separately, [rates[key] for key in keys])


def retrain_steps(cells: list[Cell], committed: set[str], resume_held: Callable[[str], bool],
                  checkpoint_held: Callable[[str], bool] | None = None) -> dict[str, int]:
    """Cell id -> the env steps it retrains before its own work, on a store `pgsim prune` thinned.

    A train cell to run whose earlier segments are committed retrains from the last of them whose resume state the
    store holds (`resume_held(committed train cell id)`) or from step 0 (workers.run._resume_point walks back the
    same way); cells whose segment before is not committed are left out: it runs first and commits its state. A
    replay cell to run whose committed train cell's checkpoint the store no longer holds (`checkpoint_held`)
    retrains that segment, and the ones before it back to a held state (workers.run._recompute_checkpoint): counted
    on the first such replay of each checkpoint, which puts it back for the others."""
    by_id = {cell.cell_id: cell for cell in cells if cell.kind == "train"}

    def walk_back(previous: Cell | None) -> int:
        walked = 0
        while previous is not None and previous.cell_id in committed and not resume_held(previous.cell_id):
            walked += previous.steps
            previous = by_id.get(previous.deps[0]) if previous.deps else None
        return walked

    retrain = {}
    for cell in by_id.values():
        if cell.cell_id in committed or not cell.deps or cell.deps[0] not in committed:
            continue
        if walked := walk_back(by_id.get(cell.deps[0])):
            retrain[cell.cell_id] = walked
    if checkpoint_held is None:
        return retrain
    recomputed: set[str] = set()
    for cell in cells:
        if cell.kind != "replay" or cell.cell_id in committed or not cell.deps:
            continue
        train = by_id.get(cell.deps[0])
        if train is None or train.cell_id not in committed or train.cell_id in recomputed:
            continue
        if not checkpoint_held(train.cell_id):
            recomputed.add(train.cell_id)
            retrain[cell.cell_id] = train.steps + walk_back(by_id.get(train.deps[0]) if train.deps else None)
    return retrain


def studies_by_cell(expanded: list[list[Cell]]) -> dict[str, list[int]]:
    """Cell id -> the indexes of the studies that have it, in the given order (each once)."""
    owners: dict[str, list[int]] = {}
    for index, cells in enumerate(expanded):
        for cell in cells:
            holders = owners.setdefault(cell.cell_id, [])
            if not holders or holders[-1] != index:
                holders.append(index)
    return owners


def median(values: list[float]) -> float:
    ordered = sorted(values)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else (ordered[middle - 1] + ordered[middle]) / 2
