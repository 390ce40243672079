"""The audit cell: one task, budget and encoder. It fits the manifold of the fit checkpoints' successful nominal
frames and scores every episode of every audited replay of that task and budget (paper Sec. III).

It reads only what its dependencies committed, the replays' `episodes` and `embeddings` parts (found through
their manifests), and writes `visual_costs` (one row per scored episode), `manifolds` (one row per checkpoint that
gave the fit set an episode) and the manifold itself as an artifact. Rows are in (replay cell id, variant, episode)
order, frames in step order, so the same inputs give the same bytes.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pgsim.schema.cell_models import AuditIdentity, CellPayload, Manifest
from pgsim.schema.tables import STORED_TABLES
from pgsim.store.files import Store
from pgsim.workers.audit.manifold import Manifold, ManifoldError, episode_costs
from pgsim.workers.errors import CellError
from pgsim.workers.run import Inputs, committed_manifest

_EPISODE_COLUMNS = ["cell_id", "train_cell_id", "method", "seed", "budget", "variant", "episode",
                    "success_once", "stable_success"]


@dataclass
class AuditInputs:
    """Every scored episode (rows, in order) and every embedded frame: its vector and its episode's index."""

    episodes: list[dict[str, Any]] = field(default_factory=list)
    vectors: list[np.ndarray] = field(default_factory=list)
    frame_episodes: list[np.ndarray] = field(default_factory=list)

    def frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(vectors (F, D) float32, episode index (F,)) over every replay read."""
        if not self.vectors:
            return np.zeros((0, 0), dtype=np.float32), np.zeros(0, dtype=np.int64)
        return np.concatenate(self.vectors), np.concatenate(self.frame_episodes)


def run_audit(payload: CellPayload, store: Store, inputs: Inputs) -> dict[str, Any]:
    identity, cell_id = payload.identity, payload.cell_id
    assert isinstance(identity, AuditIdentity)
    audit = AuditInputs()
    for replay_id in identity.scored:
        manifest = committed_manifest(store, inputs, replay_id)
        if manifest is None:
            raise CellError(f"audit cell {cell_id}: replay cell {replay_id} has no committed manifest in "
                            f"{store.paths.root}; run the study again to replay it first")
        _read_replay(store, cell_id, identity, replay_id, manifest, audit)
    fit_ids = set(identity.fit)
    in_fit = np.array([row["cell_id"] in fit_ids and bool(row[identity.fit_success]) for row in audit.episodes],
                      dtype=bool)
    vectors, frame_episodes = audit.frames()
    fit_frames = in_fit[frame_episodes] if len(frame_episodes) else np.zeros(0, dtype=bool)
    notes: list[str] = []
    manifold = _fit(vectors[fit_frames], frame_episodes[fit_frames], identity, notes)
    costs = np.full(len(audit.episodes), np.nan)
    frames = np.bincount(frame_episodes, minlength=len(audit.episodes))
    if manifold is not None:
        costs, frames = episode_costs(manifold.frame_costs(vectors, frame_episodes), frame_episodes,
                                      len(audit.episodes))
    cost_rows = [_cost_row(cell_id, identity, row, int(count), bool(fit), cost)
                 for row, count, fit, cost in zip(audit.episodes, frames, in_fit, costs)]
    parts = [store.write_part("visual_costs", cost_rows, cell_id)]
    manifold_rows = _manifold_rows(cell_id, identity, audit.episodes, in_fit, frames, manifold)
    if manifold_rows:
        parts.append(store.write_part("manifolds", manifold_rows, cell_id))
    digest = None if manifold is None else store.put_artifact(manifold.to_bytes())
    outputs: dict[str, Any] = {"parts": parts, "manifold": digest, "rows": len(cost_rows),
                               "fit_episodes": int(in_fit.sum()), "fit_frames": int(fit_frames.sum())}
    if notes:
        outputs["notes"] = notes
    return outputs


def _fit(points: np.ndarray, groups: np.ndarray, identity: AuditIdentity, notes: list[str]) -> Manifold | None:
    """The manifold of the fit frames, or None with a note saying why there is none (every cost stays null)."""
    where = f"{identity.task} at {identity.budget} steps ({identity.encoder})"
    if len(points) == 0:
        notes.append(f"no manifold for {where}: the fit set is empty (no {identity.fit_success} nominal episode "
                     f"with frames among {len(identity.fit)} fit replays), so every visual_cost is null")
        return None
    try:
        return Manifold.fit(points, groups, identity.k)
    except ManifoldError as exc:
        notes.append(f"no manifold for {where}: {exc}, so every visual_cost is null")
        return None


def _read_replay(store: Store, cell_id: str, identity: AuditIdentity, replay_id: str, manifest: Manifest,
                 audit: AuditInputs) -> None:
    """Append one replay's episodes (sorted by variant, episode) and this encoder's frames (by episode, step)."""
    episodes, partitions = _read_part(store, cell_id, replay_id, manifest, "episodes", _EPISODE_COLUMNS)
    order = sorted(range(episodes.num_rows), key=lambda i: (episodes["variant"][i].as_py(),
                                                            episodes["episode"][i].as_py()))
    rows = episodes.take(order).to_pylist()
    if any(row["budget"] != identity.budget for row in rows):
        raise CellError(f"audit cell {cell_id}: replay cell {replay_id} replayed another budget than "
                        f"{identity.budget}")
    first = len(audit.episodes)
    index = {(row["variant"], row["episode"]): first + offset for offset, row in enumerate(rows)}
    audit.episodes.extend({**row, "family": partitions["family"]} for row in rows)

    embeddings, _ = _read_part(store, cell_id, replay_id, manifest, "embeddings",
                               ["variant", "episode", "step", "encoder", "vector"])
    embeddings = embeddings.filter(pc.equal(embeddings["encoder"], identity.encoder))
    if embeddings.num_rows == 0:
        raise CellError(f"audit cell {cell_id}: replay cell {replay_id} committed no {identity.encoder} "
                        "embeddings; its identity lists the encoder, so its part is incomplete: delete its "
                        "manifest and run the study again")
    keys = list(zip(embeddings["variant"].to_pylist(), embeddings["episode"].to_pylist()))
    unknown = next((key for key in keys if key not in index), None)
    if unknown is not None:
        raise CellError(f"audit cell {cell_id}: replay cell {replay_id} has embeddings of variant {unknown[0]!r} "
                        f"episode {unknown[1]} but no such episode row")
    episode_of_frame = np.array([index[key] for key in keys], dtype=np.int64)
    steps = embeddings["step"].to_numpy()
    frame_order = np.lexsort((steps, episode_of_frame))
    audit.vectors.append(_vectors(embeddings["vector"], cell_id, replay_id)[frame_order])
    audit.frame_episodes.append(episode_of_frame[frame_order])


def _vectors(column: pa.ChunkedArray, cell_id: str, replay_id: str) -> np.ndarray:
    """A list<float32> column as one (rows, dim) float32 array; every vector must have the same length."""
    vectors = column.combine_chunks()
    lengths = pc.list_value_length(vectors).to_numpy(zero_copy_only=False)
    if vectors.null_count or len(set(lengths.tolist())) != 1 or lengths[0] == 0:
        raise CellError(f"audit cell {cell_id}: replay cell {replay_id} has embeddings of unequal, zero or null "
                        "length; its part is not what a replay writes")
    return vectors.flatten().to_numpy(zero_copy_only=False).reshape(len(vectors), int(lengths[0]))


def _read_part(store: Store, cell_id: str, replay_id: str, manifest: Manifest, table: str,
               columns: list[str]) -> tuple[pa.Table, dict[str, str]]:
    """The `table` part a replay's manifest lists, read from this store (wherever the store was when the part was
    written: only its path inside the store counts), with its hive partition values."""
    keys = STORED_TABLES[table][1]
    for path in manifest.parts:
        segments = path.split("/")
        tail = segments[-(len(keys) + 2):]
        if len(tail) != len(keys) + 2 or tail[0] != table or tail[-1] != f"part-{replay_id}.parquet":
            continue
        pairs = [segment.split("=", 1) for segment in tail[1:-1]]
        if [pair[0] for pair in pairs] != list(keys) or any(len(pair) != 2 for pair in pairs):
            continue
        data = store.read_bytes(store.paths.join(*tail))
        part = pq.read_table(io.BytesIO(data), columns=columns, partitioning=None, use_threads=False,
                             pre_buffer=False)
        return part, dict(pairs)
    raise CellError(f"audit cell {cell_id}: replay cell {replay_id} committed no {table} part (its manifest lists "
                    f"{len(manifest.parts)} parts); delete its manifest and run the study again")


def _cost_row(cell_id: str, identity: AuditIdentity, episode: dict[str, Any], frames: int, in_fit: bool,
              cost: float) -> dict[str, Any]:
    return {"cell_id": cell_id, "replay_cell_id": episode["cell_id"], "train_cell_id": episode["train_cell_id"],
            "task": identity.task, "method": episode["method"], "seed": episode["seed"],
            "budget": episode["budget"], "family": episode["family"], "variant": episode["variant"],
            "episode": episode["episode"], "encoder": identity.encoder, "frames": frames, "in_fit": in_fit,
            "visual_cost": None if np.isnan(cost) else float(cost)}


def _manifold_rows(cell_id: str, identity: AuditIdentity, episodes: list[dict[str, Any]], in_fit: np.ndarray,
                   frames: np.ndarray, manifold: Manifold | None) -> list[dict[str, Any]]:
    """One row per checkpoint (train cell) with an episode in the fit set, in train cell id order; the distance
    statistics are the whole fit set's (null when no manifold could be fit)."""
    by_checkpoint: dict[str, dict[str, Any]] = {}
    for episode, fit, count in zip(episodes, in_fit, frames):
        if not fit:
            continue
        row = by_checkpoint.setdefault(episode["train_cell_id"], {
            "cell_id": cell_id, "task": identity.task, "budget": identity.budget,
            "encoder": identity.encoder, "k": identity.k, "fit_success": identity.fit_success,
            "train_cell_id": episode["train_cell_id"], "method": episode["method"], "seed": episode["seed"],
            "fit_episodes": 0, "fit_frames": 0,
            "distance_mean": None if manifold is None else manifold.distance_mean,
            "distance_sd": None if manifold is None else manifold.distance_sd})
        row["fit_episodes"] += 1
        row["fit_frames"] += int(count)
    return [by_checkpoint[key] for key in sorted(by_checkpoint)]
