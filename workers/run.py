"""Entry point of every cell, whatever executes it (a Ray task, or the in-process debug executor).

`run_cell` records an attempt, does the work, writes its Parquet part and artifacts atomically and writes the
manifest last: a cell whose manifest exists is committed, and a driver that crashed can find that out from the
store alone. It returns the manifest (small: part paths and checkpoint digests).
"""

from __future__ import annotations

import hashlib
import os
import socket
import time
import traceback
from collections.abc import Mapping
from typing import Any

from pgsim.arithmetic import in_effect as kernel_pins
from pgsim.arithmetic import kernel_problem, numeric_environment
from pgsim.schema.cell_models import CellPayload, Manifest, NoopIdentity, ReplayIdentity, TrainIdentity
from pgsim.schema.cells import cell_id_of, previous_budgets, run_id_of, segment_identity
from pgsim.schema.custom_term import TermError
from pgsim.schema.registry import known_task
from pgsim.store.files import ArtifactError, ArtifactMissing, Store
from pgsim.workers.envs.light_meshes import MeshError
from pgsim.workers.errors import CellError

__all__ = ["CellError", "Inputs", "committed_manifest", "describe_failure", "run_cell", "worker_name"]


def describe_failure(exc: BaseException) -> str:
    """What the ledger records for a failed cell: a CellError's line, any other exception's traceback."""
    if isinstance(exc, CellError):
        return str(exc)
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


Inputs = Mapping[str, Manifest | None]
"""Each dependency's cell id with its manifest, as the driver hands them to a cell (None: not known yet)."""


def run_cell(payload: CellPayload, store_root: str, inputs: Inputs | None = None) -> Manifest:
    """Run one cell. `inputs` maps each dependency's cell id to its manifest (a replay's checkpoint digests)."""
    problem = kernel_problem()
    if problem is not None and payload.kind != "noop":
        raise CellError(f"cell {payload.cell_id} not run on {worker_name()}: {problem}; its results would "
                        "not be the bits its id stands for (see docs/architecture.md, Determinism)")
    store = Store(store_root)
    started_at = time.time()
    store.record_attempt(payload.cell_id, {"worker": worker_name(), "pid": os.getpid(), "started_at": started_at})
    outputs: dict[str, Any]
    if payload.kind == "train":
        outputs = _train(payload, store, inputs or {})
    elif payload.kind == "replay":
        outputs = _replay(payload, store, inputs or {})
    elif payload.kind == "audit":
        from pgsim.workers.audit.cell import run_audit
        outputs = run_audit(payload, store, inputs or {})
    else:
        outputs = _noop(payload)
    finished_at = time.time()
    if "parts" in outputs:  # named inside the store, so a manifest stays true when the store moves
        outputs["parts"] = [store.paths.inside(path) for path in outputs["parts"]]
    manifest = Manifest(cell_id=payload.cell_id, kind=payload.kind, worker=worker_name(), started_at=started_at,
                        finished_at=finished_at, kernels=kernel_pins(), numeric_env=numeric_environment(), **outputs)
    if payload.kind != "noop":
        store.write_manifest(manifest)
    return manifest


def committed_manifest(store: Store, inputs: Inputs, cell_id: str) -> Manifest | None:
    """A dependency's manifest: the one the driver handed over, else the one in the store (None: not committed)."""
    return inputs.get(cell_id) or store.read_manifest(cell_id)


def _train(payload: CellPayload, store: Store, inputs: Inputs) -> dict[str, Any]:
    """One segment of a run: resume from the last good state before it, train to `budget`, commit the checkpoint
    and the resume state there."""
    identity, cell_id = payload.train, payload.cell_id
    method = identity.method
    run_id = run_id_of(identity.canonical())
    visual = None
    if method.visual is not None:  # the CLIP-reward baseline: its encoder and its manifold's artifact
        from pgsim.workers.visual_reward import load_visual_inputs
        visual = load_visual_inputs(method, payload, store, inputs)
    stepper = payload.runtime.stepper
    resume, notes = _state_at_start(store, identity, cell_id, inputs, visual, stepper, repair=True)

    log_rows: list[dict[str, Any]] = []
    visual_log: list[dict[str, Any]] = []  # train_log has no visual columns: a visual method's go to the manifest

    def on_iteration(row: dict[str, Any]) -> None:
        visual_keys = [key for key in row if key.startswith("visual_")]
        if visual_keys:
            visual_log.append({"iteration": row["iteration"], "step": row["step"],
                               **{key: row.pop(key) for key in visual_keys}})
        log_rows.append({"cell_id": cell_id, "run_id": run_id, "task": identity.task,
                         "method": method.name, "seed": identity.seed, **row})

    output = _train_once(identity, resume, on_iteration, visual, stepper)
    part = store.write_part("train_log", log_rows, cell_id)
    checkpoint, resume_digest = store.put_artifact(output.checkpoint), store.put_artifact(output.resume)
    outputs: dict[str, Any] = {"checkpoints": {str(identity.budget): checkpoint}, "resume": resume_digest,
                               "run_id": run_id, "parts": [part]}
    if notes:
        outputs["notes"] = notes
    if visual_log:
        outputs["visual"] = visual_log
    return outputs


def _train_once(segment: TrainIdentity, resume, on_iteration, visual: tuple[Any, Any] | None = None,
                stepper: str | None = None):
    """Train the segment whose train identity is `segment` (ending at its budget), in a fresh env; `visual`:
    (encoder, manifold) of a visual method, whose env renders frames for its reward term; `stepper`: the cell's
    runtime choice of ManiSkill stepper (make_env)."""
    from pgsim.workers.envs import make_env
    from pgsim.workers.train import env_base_seed, train_segment

    ppo, method, start = segment.ppo, segment.method, segment.start
    look = method.visual
    render: dict[str, Any] = {} if look is None else {"render_size": look.size, "render_meshes": look.meshes}
    try:
        env = make_env(segment.task, segment.env, num_envs=ppo.num_envs,
                       base_seed=env_base_seed(segment.seed, start, ppo), stepper=stepper, **render)
        term = None
        if visual is not None and look is not None:
            from pgsim.workers.visual_reward import VisualReward
            term = VisualReward(env, *visual, stride=look.stride)
        return train_segment(env, ppo, method, segment.seed, start, resume, on_iteration, term)
    # a custom method's term (not the code its id names, or a result that is no cost); a visual method's meshes
    except (TermError, MeshError) as exc:
        raise CellError(f"train cell {cell_id_of(segment.canonical())}: {exc}") from None


def _state_at_start(store: Store, identity: TrainIdentity, cell_id: str, inputs: Inputs, visual, stepper,
                    *, repair: bool):
    """(the resume state at the start of this segment, or None at step 0; notes). Where the state there is lost or
    corrupt (a kill, a lost object, `pgsim prune`), the segments since the last good one are trained again;
    `repair` puts back each recomputed state its train cell committed (_repair)."""
    from pgsim.workers.train import ResumeState

    resume, notes = _resume_point(store, identity, cell_id, inputs)
    step = 0 if resume is None else resume.step
    while step < identity.start:
        output = _train_once(identity.model_copy(update={"budget": step + identity.ppo.checkpoint_every}), resume,
                             lambda row: None, visual, stepper)
        resume = ResumeState.from_bytes(output.resume)
        step = resume.step
        if repair:
            notes.extend(_repair(store, identity, step, output))
    return resume, notes


def _recompute_checkpoint(store: Store, payload: CellPayload, train_cell_id: str, digest: str) -> str:
    """Put back a checkpoint its train cell committed and the store no longer holds (`pgsim prune
    --checkpoints` removes those no replay loaded): the run trained again from its last held resume state up to
    that cell's budget, and the checkpoint written once it hashes to `digest`; returns the note that says so.
    Training is deterministic (the same bytes on the same arithmetic), so a different hash is a one-line CellError,
    never a silent substitute."""
    train = payload.train
    if train.method.visual is not None:  # prune keeps these: their reward needs the encoder and manifold inputs
        raise CellError(f"replay cell {payload.cell_id}: checkpoint of train cell {train_cell_id} (a visual method) "
                        f"is missing from {store.paths.root}; restore it, or rerun the study into a fresh store")
    stepper = payload.runtime.stepper
    resume, _ = _state_at_start(store, train, train_cell_id, {}, None, stepper, repair=False)
    output = _train_once(train, resume, lambda row: None, None, stepper)
    recomputed = hashlib.sha256(output.checkpoint).hexdigest()
    if recomputed != digest:
        raise CellError(f"replay cell {payload.cell_id}: the pruned checkpoint of train cell {train_cell_id} was "
                        f"retrained to sha256 {recomputed[:12]}..., not the {digest[:12]}... it committed: training "
                        "is not bit-reproducible here (see docs/architecture.md, Determinism)")
    store.write_bytes(store.paths.artifact(digest), output.checkpoint)
    start = 0 if resume is None else resume.step
    return (f"recomputed the checkpoint of train cell {train_cell_id} (steps {start}-{train.budget}), which the "
            "store no longer held, and put it back")


def _resume_point(store: Store, identity: TrainIdentity, cell_id: str, inputs: Inputs):
    """(the latest good resume state before this segment, or None to start at step 0; notes on any skipped).

    The segment before is this cell's dependency, so its manifest is normally in `inputs`; if its resume state is
    missing or corrupt the walk goes back one boundary at a time (a kill, a lost object), and the caller retrains
    from there: training is deterministic, so the result is the same bytes.
    """
    from pgsim.workers.train import ResumeState

    notes: list[str] = []
    canonical = identity.canonical()
    for budget in previous_budgets(canonical):
        previous_id = cell_id_of(segment_identity(canonical, budget))
        manifest = committed_manifest(store, inputs, previous_id)
        if manifest is None or manifest.resume is None:
            notes.append(f"train cell {previous_id} (step {budget}) has no committed resume state")
            continue
        try:
            return ResumeState.from_bytes(store.get_artifact(manifest.resume)), notes
        except ArtifactError as exc:
            notes.append(f"resume state of train cell {previous_id} (step {budget}) not used: {exc}")
        except Exception as exc:  # noqa: BLE001 - bytes that match their digest but are not a resume state
            notes.append(f"resume state of train cell {previous_id} (step {budget}) not used: it does not load "
                         f"({_first_reason(exc)})")
    if notes:
        notes.append(f"cell {cell_id} retrained the run from step 0")
    return None, notes


def _repair(store: Store, identity: TrainIdentity, step: int, output) -> list[str]:
    """After recomputing the segment that ends at `step`: say so, and put back its resume state when the recomputed
    bytes are the ones its train cell committed (a different digest would mean training is not deterministic)."""
    previous_id = cell_id_of(segment_identity(identity.canonical(), step))
    manifest = store.read_manifest(previous_id)
    if manifest is None or manifest.resume is None:
        return [f"recomputed step {step} (train cell {previous_id} is not committed)"]
    digest = hashlib.sha256(output.resume).hexdigest()
    if digest != manifest.resume:
        return [f"recomputed step {step}, but its resume state sha256 {digest[:12]}... differs from the "
                f"{manifest.resume[:12]}... train cell {previous_id} committed: training is not bit-reproducible "
                "here (see docs/architecture.md, Determinism)"]
    store.write_bytes(store.paths.artifact(digest), output.resume)
    return [f"recomputed step {step} and restored the resume state of train cell {previous_id}"]


def _replay(payload: CellPayload, store: Store, inputs: Inputs) -> dict[str, Any]:
    from pgsim.workers.audit.encoders import EncoderError
    from pgsim.workers.replay import replay_checkpoint

    identity, train_identity, cell_id = payload.identity, payload.parent, payload.cell_id
    assert isinstance(identity, ReplayIdentity)
    train_cell_id = identity.train_cell_id
    if train_identity is None or cell_id_of(train_identity.canonical()) != train_cell_id:
        raise CellError(f"replay cell {cell_id}: the train identity it was given does not hash to its "
                        f"train cell {train_cell_id}")
    train_manifest = committed_manifest(store, inputs, train_cell_id)
    if train_manifest is None:
        raise CellError(f"replay cell {cell_id}: train cell {train_cell_id} has no committed manifest "
                        f"in {store.paths.root}: run its study (pgsim run / resume) so the train cell commits first")
    try:
        digest = train_manifest.checkpoint_at(identity.budget)
    except LookupError as exc:
        raise CellError(f"replay cell {cell_id}: {exc}") from None
    notes: list[str] = []
    try:
        agent = _frozen_policy(store, digest, cell_id, train_cell_id)
    except ArtifactMissing:  # pruned (pgsim prune --checkpoints): train it again, checked, then load what it wrote
        notes.append(_recompute_checkpoint(store, payload, train_cell_id, digest))
        agent = _frozen_policy(store, digest, cell_id, train_cell_id)
    # The toy steps episodes as numpy arrays, so wide batches are free; a ManiSkill slot is a whole simulator that
    # is stepped in a loop, so a few slots suffice and each extra one costs a scene build.
    max_slots = 4 if known_task(train_identity.task).kind == "maniskill" else 64
    frame_rows: list[dict[str, Any]] = []
    trajectory_rows: list[dict[str, Any]] = []
    embedding_rows: list[dict[str, Any]] = []
    try:
        rows = replay_checkpoint(agent, payload, max_slots=max_slots, frame_rows=frame_rows,
                                 trajectory_rows=trajectory_rows, embedding_rows=embedding_rows)
    except (EncoderError, MeshError) as exc:  # an encoder or light meshes other than the ones the id names
        raise CellError(f"replay cell {cell_id}: {exc}") from None
    parts = [store.write_part("episodes", rows, cell_id)]
    if frame_rows:
        parts.append(store.write_part("frames", frame_rows, cell_id))
    if trajectory_rows:
        parts.append(store.write_part("trajectories", trajectory_rows, cell_id))
    outputs: dict[str, Any] = {"checkpoint": digest, "parts": parts, "rows": len(rows), "frames": len(frame_rows),
                               "trajectories": len(trajectory_rows)}
    if embedding_rows:  # only audited replays: every other manifest stays as it was
        parts.append(store.write_part("embeddings", embedding_rows, cell_id))
        outputs["embeddings"] = len(embedding_rows)
    if notes:
        outputs["notes"] = notes
    return outputs


def _frozen_policy(store: Store, digest: str, cell_id: str, train_cell_id: str):
    """The checkpoint a replay evaluates, or a one-line CellError: its bytes must match the digest its train cell
    recorded, and they must load as plain weights (torch.load(weights_only=True) runs no pickled code). One the
    store does not hold is ArtifactMissing, for the caller to recompute (_recompute_checkpoint)."""
    from pgsim.workers.train import load_checkpoint

    try:
        data = store.get_artifact(digest)
    except ArtifactMissing:
        raise
    except ArtifactError as exc:
        raise CellError(f"replay cell {cell_id}: checkpoint of train cell {train_cell_id} not loaded: {exc}; "
                        "it changed after it was written: restore it, or rerun the study into a fresh store") from None
    try:
        return load_checkpoint(data)
    except Exception as exc:  # noqa: BLE001 - whatever the bytes are, they are not a checkpoint this code wrote
        raise CellError(f"replay cell {cell_id}: checkpoint sha256 {digest} of train cell {train_cell_id} is not "
                        f"a plain weights file: torch.load(weights_only=True) refused it ({_first_reason(exc)})"
                        ) from None


def _first_reason(exc: Exception) -> str:
    """The line of torch's refusal that says what was refused (its advice to load untrusted files is left out)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for line in lines:
        if "WeightsUnpickler error:" in line:
            return line.split("WeightsUnpickler error:", 1)[1].strip()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def _noop(payload: CellPayload) -> dict[str, Any]:
    identity = payload.identity
    assert isinstance(identity, NoopIdentity)
    if identity.sleep_s:
        time.sleep(identity.sleep_s)
    if identity.fail:
        # a bug, not a one-line CellError: the driver records its traceback (tests/test_scheduler.py)
        raise RuntimeError(f"noop cell {identity.index} was asked to fail")
    return {}
