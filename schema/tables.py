"""Arrow schemas of the store's tables. Workers build rows against these; DuckDB views read them back."""

from __future__ import annotations

import pyarrow as pa

# Hive partition columns: part of the directory path, not of the file. No stored row names a study: a cell belongs
# to every study whose spec expands to it, and the `study_cells` table says which (the views join it, see
# store/duck.py, so every view still has a `study` column, first).
EPISODE_PARTITIONS = ("task", "family")
TRAIN_LOG_PARTITIONS = ("task",)

EPISODES = pa.schema([
    ("cell_id", pa.string()),
    ("train_cell_id", pa.string()),  # the train cell whose checkpoint this replays (the run's segment at `budget`)
    ("run_id", pa.string()),  # the training run (task, method, seed, settings), whatever its budget
    ("task", pa.string()),
    ("method", pa.string()),
    ("cost", pa.string()),
    ("lambda", pa.float64()),
    ("dr", pa.string()),  # canonical JSON of the train-time DR, null when off
    ("cost_scale", pa.string()),  # how lambda * c(a_t) reached the reward: step or episode_mean (ADDED_COLUMNS)
    ("seed", pa.int64()),
    ("budget", pa.int64()),
    ("family", pa.string()),
    ("variant", pa.string()),
    ("shift_scale", pa.float64()),
    ("shift_noise", pa.float64()),
    ("shift_bias", pa.float64()),
    ("shift_params", pa.string()),  # canonical JSON of a physics variant's parameters, null for action variants
    ("episode", pa.int64()),
    ("episode_seed", pa.int64()),
    ("success_once", pa.bool_()),
    ("success_at_end", pa.bool_()),
    ("stable_success", pa.bool_()),
    ("task_return", pa.float64()),
    ("cost_return", pa.float64()),
    ("length", pa.int64()),
    ("action_l1", pa.float64()),
    ("action_energy", pa.float64()),
    ("action_norm", pa.float64()),
    ("action_delta", pa.float64()),
    ("torque_abs", pa.float64()),
    ("torque_power", pa.float64()),
    ("entry_speed", pa.float64()),  # speed when the goal was first entered (null if never, or not measured)
    ("peak_speed", pa.float64()),
    ("exploit", pa.bool_()),  # source success by a high-impulse crossing that did not hold the goal (toy)
    ("plausible", pa.bool_()),  # target success reached at a plausible speed (toy)
    ("visual_cost", pa.float64()),
    ("wall_s", pa.float64()),
])

TRAIN_LOG = pa.schema([
    ("cell_id", pa.string()),  # the train cell (one checkpoint segment of the run) that logged this iteration
    ("run_id", pa.string()),
    ("task", pa.string()),
    ("method", pa.string()),
    ("seed", pa.int64()),
    ("iteration", pa.int64()),
    ("step", pa.int64()),
    ("episode_return", pa.float64()),
    ("success_rate", pa.float64()),
    ("policy_loss", pa.float64()),
    ("value_loss", pa.float64()),
    ("entropy", pa.float64()),
    ("approx_kl", pa.float64()),
    ("clip_fraction", pa.float64()),
    ("steps_per_s", pa.float64()),
])

# Per-step replay tables (frames, trajectories) share their key: which replayed episode, and which step of it.
_REPLAY_STEP_KEY = [
    ("cell_id", pa.string()),
    ("task", pa.string()),
    ("method", pa.string()),
    ("seed", pa.int64()),
    ("budget", pa.int64()),
    ("family", pa.string()),
    ("variant", pa.string()),
    ("episode", pa.int64()),
    ("step", pa.int64()),  # 1-based: after the step-th action
]

FRAME_PARTITIONS = ("task", "family")
FRAMES = pa.schema([*_REPLAY_STEP_KEY, ("png", pa.binary())])

TRAJECTORY_PARTITIONS = ("task", "family")
TRAJECTORIES = pa.schema([
    *_REPLAY_STEP_KEY,
    ("position", pa.float64()),  # the task's progress coordinate: the toy's x; a ManiSkill object's distance to goal
    ("velocity", pa.float64()),  # the toy's signed velocity; a ManiSkill object's speed
    ("in_goal", pa.bool_()),
])

# The visual audit. A replay cell that renders embeds every `audit.every`-th frame with each encoder: one row per
# (episode, step, encoder). An audit cell fits the task's manifold and scores every audited episode.
EMBEDDING_PARTITIONS = ("task", "family")
EMBEDDINGS = pa.schema([*_REPLAY_STEP_KEY, ("encoder", pa.string()), ("vector", pa.list_(pa.float32()))])

VISUAL_COST_PARTITIONS = ("task",)
VISUAL_COSTS = pa.schema([
    ("cell_id", pa.string()),  # the audit cell (one task, budget, encoder and fit set)
    ("replay_cell_id", pa.string()),
    ("train_cell_id", pa.string()),
    ("task", pa.string()),
    ("method", pa.string()),
    ("seed", pa.int64()),
    ("budget", pa.int64()),
    ("family", pa.string()),
    ("variant", pa.string()),
    ("episode", pa.int64()),
    ("encoder", pa.string()),
    ("frames", pa.int64()),  # embedded frames averaged into the cost
    ("in_fit", pa.bool_()),  # the episode's frames are fit points (scored leave-one-episode-out)
    ("visual_cost", pa.float64()),  # mean over frames of kNN distance / the fit set's mean LOO kNN distance
])

MANIFOLD_PARTITIONS = ("task",)
MANIFOLDS = pa.schema([  # one row per checkpoint whose successful nominal episodes are in the fit set
    ("cell_id", pa.string()),  # the audit cell
    ("task", pa.string()),
    ("budget", pa.int64()),
    ("encoder", pa.string()),
    ("k", pa.int64()),
    ("fit_success", pa.string()),
    ("train_cell_id", pa.string()),
    ("method", pa.string()),
    ("seed", pa.int64()),
    ("fit_episodes", pa.int64()),
    ("fit_frames", pa.int64()),
    ("distance_mean", pa.float64()),  # the whole fit set's mean leave-one-episode-out kNN distance (the normalizer)
    ("distance_sd", pa.float64()),
])

# Columns added to a table after stores of it were written. A part written before holds no such column: the views
# read it there as the SQL expression given, over the part's own columns, so old and new parts read alike and no
# stored part is rewritten. The cost scale of a part before the column is the one the spec's naming rule put in an
# unnamed method's name (energy@episode_mean); a method named by hand with cost_scale episode_mean in such a part
# reads as step. Digests of a cell's rows that predate a column (tests/golden_digests.json, the committed-rerun
# references) are taken without it (digest_columns).
ADDED_COLUMNS: dict[str, dict[str, str]] = {
    "episodes": {"cost_scale": "CASE WHEN ends_with(\"method\", '@episode_mean') THEN 'episode_mean' ELSE 'step' END"},
}

# Columns that measure the machine, not the policy: everything else is bit-identical on a rerun of a cell.
TIMING_COLUMNS = {"episodes": ("wall_s",), "train_log": ("steps_per_s",), "frames": (), "trajectories": (),
                  "embeddings": (), "visual_costs": (), "manifolds": ()}


def digest_columns(table: str, names: list[str]) -> list[str]:
    """The columns of `names` that a row digest covers: not the timing columns, nor those added since the digests
    were first recorded (ADDED_COLUMNS), which their own tests check."""
    left_out = set(TIMING_COLUMNS[table]) | set(ADDED_COLUMNS.get(table, {}))
    return [name for name in names if name not in left_out]


# Which cells each study has: written by the driver from the expanded spec (one part per study), read by every view.
STUDY_CELL_PARTITIONS = ("study",)
STUDY_CELLS = pa.schema([
    ("study", pa.string()),
    ("cell_id", pa.string()),
    ("kind", pa.string()),
])

# Tables the workers write, one part per cell.
TABLES = {"episodes": (EPISODES, EPISODE_PARTITIONS), "train_log": (TRAIN_LOG, TRAIN_LOG_PARTITIONS),
          "frames": (FRAMES, FRAME_PARTITIONS), "trajectories": (TRAJECTORIES, TRAJECTORY_PARTITIONS),
          "embeddings": (EMBEDDINGS, EMBEDDING_PARTITIONS), "visual_costs": (VISUAL_COSTS, VISUAL_COST_PARTITIONS),
          "manifolds": (MANIFOLDS, MANIFOLD_PARTITIONS)}
# Everything written as Parquet parts: the worker tables and the driver's study_cells.
STORED_TABLES = {**TABLES, "study_cells": (STUDY_CELLS, STUDY_CELL_PARTITIONS)}


def view_schema(table: str) -> pa.Schema:
    """Columns of a worker table's view: `study` (from study_cells) first, then the stored columns."""
    return pa.schema([("study", pa.string()), *TABLES[table][0]])

LEDGER_COLUMNS = ("cell_id", "study", "kind", "status", "attempts", "error", "worker", "started_at",
                  "finished_at", "wall_s")
