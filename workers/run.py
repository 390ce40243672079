"""Entry point of every cell, whatever executes it (a Ray task, or the in-process debug executor).

`run_cell` records an attempt, does the work, writes its Parquet part and artifacts atomically and writes the
manifest last: a cell whose manifest exists is committed, and a driver that crashed can find that out from the
store alone. It returns the manifest (small: part paths and checkpoint digests).
"""

from __future__ import annotations

import os
import socket
import time
import traceback
from typing import Any

from pgsim.schema.registry import task_info
from pgsim.store.files import ArtifactError, Store


class CellError(RuntimeError):
    """A cell failure whose message is the whole story, on one line (which cell, what is wrong, what to do):
    executors record the message alone, not a traceback through pgsim's code."""


def describe_failure(exc: BaseException) -> str:
    """What the ledger records for a failed cell: a CellError's line, any other exception's traceback."""
    if isinstance(exc, CellError):
        return str(exc)
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def run_cell(payload: dict[str, Any], store_root: str, inputs: dict[str, dict] | None = None) -> dict[str, Any]:
    """Run one cell. `inputs` maps each dependency's cell id to its manifest (a replay's checkpoint digests)."""
    store = Store(store_root)
    started_at = time.time()
    store.record_attempt(payload["cell_id"], {"worker": worker_name(), "pid": os.getpid(), "started_at": started_at})
    kind = payload["kind"]
    if kind == "train":
        outputs = _train(payload, store)
    elif kind == "replay":
        outputs = _replay(payload, store, inputs or {})
    elif kind == "noop":
        outputs = _noop(payload)
    else:
        raise ValueError(f"cell {payload['cell_id']}: unknown kind {kind!r}")
    finished_at = time.time()
    manifest = {"cell_id": payload["cell_id"], "kind": kind, "worker": worker_name(), "started_at": started_at,
                "finished_at": finished_at, **outputs}
    if kind != "noop":
        store.write_manifest(payload["cell_id"], manifest)
    return manifest


def _train(payload: dict[str, Any], store: Store) -> dict[str, Any]:
    from pgsim.workers.envs import make_env
    from pgsim.workers.train import train_ppo

    identity, cell_id = payload["identity"], payload["cell_id"]
    ppo, method = identity["ppo"], identity["method"]
    env = make_env(identity["task"], identity["env"], num_envs=ppo["num_envs"], base_seed=identity["seed"])
    checkpoints: dict[str, str] = {}
    log_rows: list[dict[str, Any]] = []

    def on_checkpoint(budget: int, data: bytes) -> None:
        checkpoints[str(budget)] = store.put_artifact(data)

    def on_iteration(row: dict[str, Any]) -> None:
        log_rows.append({"study": identity["study"], "cell_id": cell_id, "task": identity["task"],
                         "method": method["name"], "seed": identity["seed"], **row})

    train_ppo(env, ppo, method, identity["seed"], identity["budgets"], on_checkpoint, on_iteration)
    part = store.write_part("train_log", log_rows, cell_id)
    return {"checkpoints": checkpoints, "parts": [part]}


def _replay(payload: dict[str, Any], store: Store, inputs: dict[str, dict]) -> dict[str, Any]:
    from pgsim.workers.replay import replay_checkpoint

    identity = payload["identity"]
    train_manifest = inputs.get(identity["train_cell_id"]) or store.read_manifest(identity["train_cell_id"])
    if train_manifest is None:
        raise RuntimeError(f"replay cell {payload['cell_id']}: train cell {identity['train_cell_id']} has no "
                           f"committed manifest in {store.paths.root}")
    digest = train_manifest["checkpoints"][str(identity["budget"])]
    agent = _frozen_policy(store, digest, payload["cell_id"], identity["train_cell_id"])
    # The toy steps episodes as numpy arrays, so wide batches are free; a ManiSkill slot is a whole simulator that
    # is stepped in a loop, so a few slots suffice and each extra one costs a scene build.
    max_slots = 4 if task_info(payload["labels"]["task"])["kind"] == "maniskill" else 64
    frame_rows: list[dict[str, Any]] = []
    trajectory_rows: list[dict[str, Any]] = []
    rows = replay_checkpoint(agent, payload, max_slots=max_slots, frame_rows=frame_rows,
                             trajectory_rows=trajectory_rows)
    parts = [store.write_part("episodes", rows, payload["cell_id"])]
    if frame_rows:
        parts.append(store.write_part("frames", frame_rows, payload["cell_id"]))
    if trajectory_rows:
        parts.append(store.write_part("trajectories", trajectory_rows, payload["cell_id"]))
    return {"checkpoint": digest, "parts": parts, "rows": len(rows), "frames": len(frame_rows),
            "trajectories": len(trajectory_rows)}


def _frozen_policy(store: Store, digest: str, cell_id: str, train_cell_id: str):
    """The checkpoint a replay evaluates, or a one-line CellError: its bytes must match the digest its train cell
    recorded, and they must load as plain weights (torch.load(weights_only=True) runs no pickled code)."""
    from pgsim.workers.train import load_checkpoint

    try:
        data = store.get_artifact(digest)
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


def _noop(payload: dict[str, Any]) -> dict[str, Any]:
    identity = payload["identity"]
    if identity["sleep_s"]:
        time.sleep(identity["sleep_s"])
    if identity["fail"]:
        raise RuntimeError(f"noop cell {identity['index']} was asked to fail")
    return {}
