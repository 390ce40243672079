"""The use cases, below both the CLI and the Python API: load a study, plan studies against a store, run or resume a
study into a store with its ledger, open a store checked for what the caller will do, pick the study a reader
shows (store.files.resolve_study, re-exported), read the ledger's rows.

Errors are PgsimErrors (one line each): the CLI prints them (cli_common.Commands), a notebook gets them raised.
Nothing here prints or exits; progress goes to the `on_progress` callback a caller passes (the CLI's and the
API's is orchestrator/progress.py's bar).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, TypeVar

from pgsim.errors import LedgerError, SpecError, StoreError
from pgsim.orchestrator.driver import MAX_IN_FLIGHT, ProgressCallback, RunSummary, run_cells
from pgsim.orchestrator.estimate import Estimate, Measured, cpus_by_kind, median, plan_cells, retrain_steps
from pgsim.orchestrator.ledger import Ledger, sqlite_url
from pgsim.schema.base import read_source
from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import Cell, expand_cells
from pgsim.schema.spec import StudySpec, parse_spec, parse_spec_text, with_resource_overrides
from pgsim.store.files import Store, cell_ids_digest, resolve_study

T = TypeVar("T")

# Parts read per task for a measured rate: enough for a stable median (a part holds a cell's PPO iterations or
# episodes), few enough that planning against a store of thousands of cells stays well under a second. They are
# spread evenly over the listing, which is in cell-id order, so they are an unbiased sample of the task's cells.
MAX_PARTS_PER_TASK = 24


# -- stores and ledgers --------------------------------------------------------------------------------------------
def checked_store(store_dir: str, must_exist: bool = False, writable: bool | None = None) -> Store:
    """The store at a directory or s3://bucket/prefix, or a one-line StoreError naming the fix: reading needs it
    to exist (`must_exist`); `writable` (default: when it need not exist yet, as for `run`) also checks that cells
    can write to it (Store.check_access(write=True): one probe object on S3)."""
    writable = not must_exist if writable is None else writable
    try:
        the_store = Store(store_dir)
        root = the_store.paths.root
        if the_store.paths.is_local and must_exist and not Path(root).is_dir():
            raise StoreError(f"store {store_dir!r} does not exist; run `pgsim run SPEC --store {store_dir}` first")
        the_store.check_access(write=writable)
        if must_exist and not the_store.paths.is_local and the_store.is_empty():
            raise StoreError(f"store {root} holds nothing yet; run `pgsim run SPEC --store {root} --ledger URL` "
                             "first")
        the_store.check_format()  # a store from before the shared cell pool: refused by every command
    except OSError as exc:  # listing or reading the marker failed after access was granted (S3 errors carry no secret)
        raise StoreError(f"store {store_dir}: {str(exc).splitlines()[0]}") from None
    return the_store


def open_ledger(store: Store, ledger_url: str | None, must_exist: bool = False) -> Ledger:
    """The ledger at `ledger_url`, else the store's own SQLite file (StorePaths.ledger_path), read as it is when
    nothing can write beside it (a read-only mount, a published copy); an S3 store has none (SQLite needs a local
    file with working locks), so there a URL is required."""
    if ledger_url:
        return Ledger(ledger_url)
    path = store.paths.ledger_path
    if must_exist and not path.exists():
        raise LedgerError(f"no ledger in {store.paths.root} (pass --ledger URL if the run used another database)")
    return Ledger(sqlite_url(path), read_only=not os.access(path.parent, os.W_OK))


def ledger_rows(store: Store, ledger_url: str | None) -> list[dict[str, Any]]:
    """The ledger's rows when there is a ledger; a reader never creates one. Without a URL an S3 store reads as
    having no ledger (its `cells` view is empty), as a local store without one does."""
    if ledger_url:
        return open_ledger(store, ledger_url).rows()
    if store.paths.is_local and store.paths.ledger_path.exists():
        return open_ledger(store, None).rows()
    return []


# -- studies -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Study:
    """A validated study with the text it was read from and where (what the store and the ledger record)."""

    spec: StudySpec
    text: str
    source: str

    @property
    def name(self) -> str:
        return self.spec.study

    @cached_property
    def cells(self) -> list[Cell]:
        """Its cells, expanded once (a caller's progress total and the run share them)."""
        return expand_cells(self.spec)


def load_study(path: str | Path, resource_overrides: Sequence[str] = ()) -> Study:
    """The spec file at `path` validated (SpecError: one line per problem), with `--resource` style overrides
    (`KIND.FIELD=VALUE`), its audit encoders checked loadable here before any cell runs."""
    text = read_source(path, "spec")
    spec = with_resource_overrides(parse_spec_text(text, str(path)), list(resource_overrides))
    check_audit_encoders(str(path), spec)
    return Study(spec, text, str(path))


def check_audit_encoders(source: str, spec: StudySpec) -> None:
    """SpecError when an audit encoder cannot load here (e.g. a clip file of another architecture); the spec
    check only knows the names and that the clip file exists."""
    if spec.audit is None:
        return
    from pgsim.workers.audit.encoders import check_encoder

    for name in spec.audit.encoders:
        problem = check_encoder(name, spec.audit.clip_path(), spec.audit.clip_model)
        if problem:
            field_name = "audit.clip_checkpoint" if name == "clip" else "audit.encoder"
            raise SpecError([f"{source}: {field_name}: {problem}"])


def recorded_study(store: Store, requested: str | None) -> str:
    """The study a command about one study works on (resolve_study's rule); StoreError when the store has none or
    cannot be listed."""
    try:
        name = resolve_study(store, requested)
    except OSError as exc:  # an S3 listing that failed after access was granted (its errors carry no secret)
        raise StoreError(str(exc).splitlines()[0]) from None
    if name is None:
        raise StoreError(f"store {store.paths.root} records no study yet: run `pgsim run SPEC --store "
                         f"{store.paths.root}` first")
    return name


def recorded_spec(store: Store, ledger: Ledger, name: str, resource_overrides: Sequence[str] = ()) -> Study:
    """The study as it was last run: its spec from the store's copy (else the ledger's), validated again."""
    try:
        recorded = store.study_spec(name)
        if recorded is None:
            record = ledger.study(name)
            recorded = record.spec_text, record.spec_source
    except OSError as exc:
        raise StoreError(str(exc).splitlines()[0]) from None
    text, source = recorded
    try:
        spec = parse_spec_text(text, source)
    except SpecError as exc:
        raise SpecError([f"the spec recorded for study {name!r} no longer validates: {exc.lines[0]}"]) from None
    return Study(with_resource_overrides(spec, list(resource_overrides)), text, source)


def record_study(study: Study, cells: list[Cell], store: Store, ledger: Ledger) -> None:
    """Record the study in the store (its spec and study_cells, which every reader selects by) and the ledger;
    both are checked before either records anything, so a refusal (StoreError, LedgerError) changes nothing."""
    store.check_study(study.name, study.source, cells)
    ledger.record_study(study.name, study.text, study.source, cell_ids_digest(cell.cell_id for cell in cells))
    store.record_study(study.name, study.text, study.source, cells)


def run_study(study: Study, store: Store, ledger: Ledger, *, executor: str = "ray", address: str | None = None,
              num_cpus: int | None = 2, on_progress: ProgressCallback | None = None) -> RunSummary:
    """Run every cell of `study` the ledger does not have as done (`pgsim run` / `resume`): record it; where cells
    are left to run, start or join the Ray cluster (`address`; `executor="inprocess"` runs cells one by one here),
    check that the request of every kind left fits a node, and run them. The store must have been opened writable
    (checked_store). ClusterError when the cluster cannot run the grid, LedgerError when the ledger goes away
    mid-run (what was committed stays)."""
    from pgsim.orchestrator.executors import make_executor

    cells = study.cells
    record_study(study, cells, store, ledger)
    resources = study.spec.resources.by_kind()
    runner = make_executor(executor, store.paths.root, address=address, num_cpus=num_cpus)
    try:
        # The in-process executor runs one cell at a time, so it claims one at a time: drivers sharing a ledger
        # then share the work instead of the first claiming every ready cell.
        max_in_flight = 1 if runner.name == "inprocess" else MAX_IN_FLIGHT
        try:
            return run_cells(cells, store, ledger, runner, resources, on_progress, max_in_flight=max_in_flight)
        except LedgerError as exc:
            raise LedgerError(f"{exc}; `pgsim resume` picks up where this run stopped") from None
    finally:
        runner.close()


# -- pruning -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pruned:
    """What `prune_resume_states` removed (or, dry, would remove): resume states by digest and their bytes, of how
    many committed train cells; `absent`: states the manifests name that the store no longer holds; with
    `checkpoints`, the checkpoints no committed replay loaded, and their bytes."""

    root: str
    states: int
    bytes: int
    train_cells: int
    absent: int
    dry_run: bool
    checkpoints: int = 0
    checkpoint_bytes: int = 0
    # kept because a recorded study the store does not hold whole still needs them: the resume states its next
    # train segments continue from and (with `checkpoints`) the checkpoints its replays left will load; and the
    # recorded studies whose spec no longer expands here (nothing could be kept for them)
    kept_states: int = 0
    kept_checkpoints: int = 0
    unexpanded: tuple[str, ...] = ()
    studies: tuple[str, ...] = ()  # the studies whose train cells were pruned; () for every cell of the store


def prune_resume_states(store: Store, *, dry_run: bool = False, ledger: Ledger | None = None,
                        checkpoints: bool = False, studies: tuple[str, ...] = ()) -> Pruned:
    """Remove the resume states of a store's committed train cells: what a published store does not need to read.

    A resume state is only what the next segment of a run starts from. Checkpoints (what replays load and what the
    tables read), rows, manifests and the ledger are kept, and a manifest keeps naming its state's digest, so a
    later segment of a pruned run finds it absent and retrains the run from its last held state, here step 0
    (workers.run._resume_point: training is deterministic, the same bytes on the same arithmetic): pruning costs
    compute later, never a wrong or lost result. An artifact any manifest also names as a checkpoint is kept.
    With `checkpoints`, so are only the checkpoints a committed replay loaded (what the tables read): the others
    (a run's intermediate budgets) go too, and a replay added later retrains its checkpoint first and checks it
    against the digest its train cell committed (workers.run._recompute_checkpoint). A visual method's checkpoints
    are kept (their retraining needs the encoder and manifold inputs).
    What a recorded study that is not whole still needs is kept (`_still_needed`): the resume state each of its
    train segments left continues from and, with `checkpoints`, the checkpoints its replays left will load, so a
    store can be pruned mid-study and the study goes on without retraining.
    With `studies`, only the artifacts of those recorded studies' train cells go (a cell shared with another
    study is theirs too), so a store can be pruned a few studies at a time, or keep the resume states of a study
    it will extend; an unknown name is a StoreError naming the recorded ones.
    With `ledger`, a run that holds live leases on the store's cells is refused: it would retrain what it needs.
    """
    recorded = store.studies()
    unknown = [name for name in studies if name not in recorded]
    if unknown:
        raise StoreError(f"store {store.paths.root}: no recorded study {unknown[0]!r} to prune (it records "
                         f"{', '.join(recorded) or 'none'}): name one of them with --study")
    running = ledger.active_leases() if ledger is not None else 0
    if running and not dry_run:
        raise StoreError(f"store {store.paths.root}: a run holds {running} cells under live leases (pgsim status); "
                         "prune once it has stopped: its next segments would retrain from step 0")
    try:
        return _prune(store, dry_run, checkpoints, tuple(dict.fromkeys(studies)))
    except OSError as exc:
        raise StoreError(f"store {store.paths.root}: cannot prune: {str(exc).splitlines()[0]}") from None


def prune_store(store_dir: str, ledger_url: str | None = None, *, dry_run: bool = False,
                checkpoints: bool = False, studies: tuple[str, ...] = ()) -> Pruned:
    """`pgsim prune`: the store opened for what it will do, its ledger asked for live leases where there is one
    (the store's own SQLite file, or `ledger_url`), then prune_resume_states."""
    store = checked_store(store_dir, must_exist=True, writable=not dry_run)
    has_ledger = ledger_url is not None or (store.paths.is_local and store.paths.ledger_path.exists())
    return prune_resume_states(store, dry_run=dry_run, ledger=open_ledger(store, ledger_url) if has_ledger else None,
                               checkpoints=checkpoints, studies=studies)


def _still_needed(store: Store, every: list[Manifest]) -> tuple[set[str], set[str], tuple[str, ...]]:
    """What the store's recorded studies that it does not hold whole still read: (the resume states their missing
    train segments continue from, the checkpoints their missing replays load, the studies whose recorded spec no
    longer expands here). Each recorded spec is expanded again; a missing cell's train dependency names them."""
    by_id = {manifest.cell_id: manifest for manifest in every}
    states: set[str] = set()
    loads: set[str] = set()
    unexpanded = []
    for name in store.studies():
        data = store.study_spec_data(name)
        try:
            cells = expand_cells(parse_spec(data, f"study {name} as the store records it"))
        except (SpecError, ValueError, OSError):
            unexpanded.append(name)
            continue
        for cell in cells:
            if cell.cell_id in by_id:
                continue
            for dep in cell.deps:
                manifest = by_id.get(dep)
                if manifest is None or manifest.kind != "train":
                    continue
                if cell.kind == "train" and manifest.resume:
                    states.add(manifest.resume)
                elif cell.kind == "replay":
                    loads.update(manifest.checkpoints.values())
    return states, loads, tuple(unexpanded)


def _prune(store: Store, dry_run: bool, checkpoints: bool, studies: tuple[str, ...]) -> Pruned:
    every = store.manifests()
    # the train cells whose artifacts may go: the named studies' (shared cells included), or every one
    scope = set().union(*(store.study_cell_ids(name) for name in studies)) if studies else None
    trains = [m for m in every if m.kind == "train" and (scope is None or m.cell_id in scope)]
    loaded = {manifest.checkpoint for manifest in every if manifest.checkpoint}  # what replays evaluated
    kept = loaded | {digest for manifest in every for digest in manifest.checkpoints.values()
                     if not checkpoints or manifest.visual is not None}
    needed_states, needed_loads, unexpanded = _still_needed(store, every)
    resumes = {m.cell_id: m.resume for m in trains if m.resume}  # train cell -> its state
    prunable_states = set(resumes.values()) - kept
    named_states = prunable_states - needed_states
    scoped = {digest for m in trains for digest in m.checkpoints.values()}
    kept_checkpoints = (needed_loads & scoped) - kept if checkpoints else set()
    unloaded = scoped - kept - kept_checkpoints
    sizes = {digest: store.artifact_size(digest) for digest in sorted(named_states | unloaded)}
    held = {digest for digest, size in sizes.items() if size is not None}
    if not dry_run:
        for digest in sorted(held):
            store.delete_artifact(digest)
    states, dropped = held & named_states, held & unloaded
    return Pruned(root=store.paths.root, states=len(states), bytes=sum(sizes[digest] or 0 for digest in states),
                  train_cells=sum(1 for digest in resumes.values() if digest in states),
                  absent=len(named_states) - len(states), dry_run=dry_run,
                  checkpoints=len(dropped), checkpoint_bytes=sum(sizes[digest] or 0 for digest in dropped),
                  kept_states=len(prunable_states & needed_states), kept_checkpoints=len(kept_checkpoints),
                  unexpanded=unexpanded, studies=studies)


# -- plans ---------------------------------------------------------------------------------------------------------
@dataclass
class StoreState:
    """What a plan needs of a store: whether it exists, its committed cell ids, its measured rates, and the
    cells it records for each given study name it already holds."""

    root: str | None = None
    exists: bool = False
    committed: set[str] = field(default_factory=set)
    train_rates: dict[str, Measured] = field(default_factory=dict)
    replay_rates: dict[str, Measured] = field(default_factory=dict)
    recorded: dict[str, tuple[set[str], str | None]] = field(default_factory=dict)  # name -> (cell ids, source)

    def as_dict(self) -> dict[str, Any]:
        return {"root": self.root, "exists": self.exists, "committed_cells": len(self.committed)}


@dataclass(frozen=True)
class Conflict:
    """A given study whose name the store already holds with other cells: `pgsim run` would refuse it."""

    study: str
    spec: str
    recorded_from: str | None
    recorded_cells: int
    given_cells: int
    shared_cells: int


@dataclass(frozen=True)
class StudyPlan:
    """`pgsim plan` as data: what the studies cost together (Estimate), against what the store holds."""

    sources: list[str]
    estimate: Estimate
    store: StoreState
    conflicts: list[Conflict]

    def as_dict(self) -> dict[str, Any]:
        return {"specs": self.sources, "store": self.store.as_dict(), **self.estimate.as_dict(),
                "refused_by_run": [vars(conflict) for conflict in self.conflicts]}


def plan_studies(specs: Sequence[Study | str | Path], store_dir: str | None = None) -> StudyPlan:
    """Cells, shared cells, cells already in the store, env steps to train and core-hours of the studies (loaded
    ones, or spec files) together, before anything runs; the store (read only; none or a missing one plans as
    empty) gives its committed cells and its measured rates."""
    studies = [spec if isinstance(spec, Study) else load_study(spec) for spec in specs]
    refuse_repeated_names(studies)
    names = [study.name for study in studies]
    expanded = [study.cells for study in studies]
    state = read_store(store_dir, names) if store_dir else StoreState()
    retrain: dict[str, int] = {}
    if store_dir and state.exists:
        held = HeldArtifacts(Store(store_dir))
        every = list({cell.cell_id: cell for cells in expanded for cell in cells}.values())  # the pool, once
        retrain = retrain_steps(every, state.committed, held.resume, held.checkpoint)
    estimate = plan_cells(names, expanded, [cpus_by_kind(study.spec) for study in studies], state.committed,
                          state.train_rates, state.replay_rates, retrain)
    return StudyPlan([study.source for study in studies], estimate, state, name_conflicts(studies, expanded, state))


class HeldArtifacts:
    """Whether a store holds a committed train cell's resume state, or its checkpoint (each manifest and each
    artifact's presence read on first ask, then kept): a store thinned by `pgsim prune` does not, and the next
    segment of that run, or a replay of that checkpoint, retrains it first."""

    def __init__(self, store: Store) -> None:
        self.store = store
        self.manifests: dict[str, Manifest | None] = {}
        self.present: dict[str, bool] = {}

    def resume(self, cell_id: str) -> bool:
        manifest = self._manifest(cell_id)
        return manifest is not None and manifest.resume is not None and self._holds(manifest.resume)

    def checkpoint(self, cell_id: str) -> bool:
        manifest = self._manifest(cell_id)
        return manifest is None or all(self._holds(digest) for digest in manifest.checkpoints.values())

    def _manifest(self, cell_id: str) -> Manifest | None:
        if cell_id not in self.manifests:
            self.manifests[cell_id] = self._read(lambda: self.store.read_manifest(cell_id))
        return self.manifests[cell_id]

    def _holds(self, digest: str) -> bool:
        if digest not in self.present:
            self.present[digest] = self._read(lambda: self.store.artifact_size(digest)) is not None
        return self.present[digest]

    def _read(self, read: Callable[[], T]) -> T:
        try:
            return read()
        except OSError as exc:
            raise StoreError(f"store {self.store.paths.root}: {str(exc).splitlines()[0]}") from None


def refuse_repeated_names(studies: Sequence[Study]) -> None:
    """A store holds one selection per study name, so two specs of one name cannot be planned (or run) together."""
    first: dict[str, str] = {}
    for study in studies:
        if study.name in first:
            raise SpecError([f"{first[study.name]} and {study.source} both name study {study.name!r}; a store holds "
                             "one spec per study name: rename one (its `study:` field) or give it once"])
        first[study.name] = study.source


def read_store(store_dir: str, names: Sequence[str]) -> StoreState:
    """The store's committed ids, rates and recorded studies of `names`; a store that does not exist (or holds
    nothing) reads as empty. A one-line StoreError for a store that cannot be read or predates the shared pool."""
    try:
        the_store = Store(store_dir)
        root = the_store.paths.root
        if the_store.paths.is_local and not Path(root).exists():
            return StoreState(root)
        the_store.check_access(write=False)
        if the_store.is_empty():
            return StoreState(root)
        the_store.check_format()
        held = set(the_store.studies())
        recorded = {name: (the_store.study_cell_ids(name), the_store.study_source(name))
                    for name in names if name in held}
        return StoreState(root, True, the_store.committed_cell_ids(), measured_medians(the_store, "train_log",
                          "steps_per_s"), measured_medians(the_store, "episodes", "wall_s"), recorded)
    except (StoreError, OSError) as exc:
        raise StoreError(str(exc).splitlines()[0] if str(exc) else f"store {store_dir}: {type(exc).__name__}") \
            from None


def name_conflicts(studies: Sequence[Study], expanded: Sequence[list[Cell]], state: StoreState) -> list[Conflict]:
    conflicts = []
    for study, cells in zip(studies, expanded):
        if study.name not in state.recorded:
            continue
        recorded, source = state.recorded[study.name]
        given = {cell.cell_id for cell in cells}
        if recorded != given:
            conflicts.append(Conflict(study.name, study.source, source, len(recorded), len(given),
                                      len(recorded & given)))
    return conflicts


def measured_medians(store: Store, table: str, column: str) -> dict[str, Measured]:
    """Task -> the median of `column` over a sample of the task's parts of `table` (at most MAX_PARTS_PER_TASK,
    spread evenly over the listing); tasks with no rows are left out."""
    measured = {}
    for task, parts in store.parts_by_partition(table, "task").items():
        sample = evenly_spaced(parts, MAX_PARTS_PER_TASK)
        values = [value for path in sample for value in store.read_column(path, column)
                  if value is not None and value > 0]
        if values:
            measured[task] = Measured(median(values), len(values), len(sample), len(parts))
    return measured


def evenly_spaced(items: list[str], count: int) -> list[str]:
    if len(items) <= count:
        return items
    step = len(items) / count
    return [items[int(index * step)] for index in range(count)]


__all__ = ["Conflict", "StoreState", "Study", "StudyPlan", "check_audit_encoders", "checked_store", "ledger_rows",
           "load_study", "open_ledger", "plan_studies", "read_store", "record_study", "recorded_spec",
           "recorded_study", "resolve_study", "run_study"]
