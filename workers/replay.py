"""Replay a frozen checkpoint under one family's variants: deterministic actions, explicit per-episode seeds.

Every episode runs the full horizon (terminations are ignored, as in ManiSkill's evaluation), so the event-based
source criterion (`success_once`), the final-state criterion (`success_at_end`) and the stable criterion (goal
held over the final STABLE_WINDOW steps) are all read off the same trajectory.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

from pgsim.schema.cells import run_id_of
from pgsim.schema.registry import PHYSICS_KEYS, SCENE_KEYS, STABLE_WINDOW
from pgsim.schema.spec import ResolvedMethod
from pgsim.workers.costs import action_cost
from pgsim.workers.envs import make_env
from pgsim.workers.envs.action_channel import ActionChannel
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.train import Agent, NumpyPolicy


def rollout_episodes(agent: Agent, env, seeds: np.ndarray, frame_every: int | None = None,
                     trace: bool = False) -> dict[str, np.ndarray]:
    """Run len(seeds) episodes, env.num_envs side by side, each for the full horizon.

    Returns arrays of shape (episodes, steps, ...). The last batch is padded with extra seeds whose episodes are
    dropped, so every episode's outcome depends only on its own seed.
    """
    slots = env.num_envs
    policy = agent.numpy_policy()  # the weights are frozen: one snapshot serves every batch
    batches = []
    for start in range(0, len(seeds), slots):
        chunk = list(seeds[start:start + slots])
        padding = slots - len(chunk)
        chunk += [int(chunk[-1]) + 1 + i for i in range(padding)]
        batch = _rollout_batch(policy, env, np.array(chunk), frame_every, trace)
        batches.append({key: value[:slots - padding] for key, value in batch.items()})
    return {key: np.concatenate([batch[key] for batch in batches]) for key in batches[0]}


def _rollout_batch(policy: NumpyPolicy, env, seeds: np.ndarray, frame_every: int | None,
                   trace: bool = False) -> dict[str, np.ndarray]:
    observation = env.reset(seeds)
    horizon = env.max_episode_steps
    keys = ("action", "reward", "success", "torque", "joint_velocity", "speed") + (("position", "velocity") if trace else ())
    record: dict[str, list] = {key: [] for key in keys}
    if frame_every:
        record["frames"] = []
    for step in range(horizon):
        action = np.clip(policy.mean(observation).astype(np.float64), env.action_low, env.action_high)
        observation, reward, _, _, info = env.step(action)
        record["action"].append(action)
        record["reward"].append(reward)
        for key in keys[2:]:
            record[key].append(info[key])
        if frame_every and (step + 1) % frame_every == 0:
            record["frames"].append(env.render_frames())
    return {key: np.stack(values, axis=1) for key, values in record.items()}


def episode_metrics(trajectory: dict[str, np.ndarray], cost_form: str, plausible_speed: float | None) -> dict:
    """Per-episode outcome and effort metrics from `rollout_episodes` arrays; each value has shape (episodes,)."""
    actions = trajectory["action"]  # (E, T, A)
    success = trajectory["success"].astype(bool)  # (E, T)
    speed = trajectory["speed"]
    episodes, horizon = success.shape
    previous = np.concatenate([actions[:, :1], actions[:, :-1]], axis=1)
    flat, flat_previous = actions.reshape(-1, actions.shape[2]), previous.reshape(-1, actions.shape[2])
    cost = action_cost(cost_form, flat, flat_previous).reshape(episodes, horizon)
    success_once = success.any(axis=1)
    first_entry = np.argmax(success, axis=1)
    entry_speed = np.where(success_once, speed[np.arange(episodes), first_entry], np.nan)
    stable = success[:, -STABLE_WINDOW:].all(axis=1)
    torque = trajectory["torque"]
    metrics = {
        "success_once": success_once,
        "success_at_end": success[:, -1],
        "stable_success": stable,
        "task_return": trajectory["reward"].sum(axis=1),
        "cost_return": cost.sum(axis=1),
        "length": np.full(episodes, horizon),
        "action_l1": np.abs(actions).sum(axis=2).mean(axis=1),
        "action_energy": np.square(actions).sum(axis=2).mean(axis=1),
        "action_norm": np.linalg.norm(actions, axis=2).mean(axis=1),
        "action_delta": np.linalg.norm(actions - previous, axis=2).sum(axis=1) / max(horizon - 1, 1),
        "torque_abs": np.abs(torque).sum(axis=2).mean(axis=1),
        "torque_power": np.abs(torque * trajectory["joint_velocity"]).sum(axis=2).mean(axis=1),
        "entry_speed": entry_speed,
        "peak_speed": speed.max(axis=1),
    }
    if plausible_speed is not None:
        fast_entry = success_once & (entry_speed > plausible_speed)
        metrics["exploit"] = fast_entry & ~stable
        metrics["plausible"] = stable & ~fast_entry
    return metrics



def replay_checkpoint(agent: Agent, cell: dict[str, Any], max_slots: int = 64,
                      frame_rows: list[dict[str, Any]] | None = None,
                      trajectory_rows: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """All `episodes` rows of one replay cell (payload from the planner). When the cell asks for frames, their
    `frames` rows (PNG bytes) are appended to `frame_rows`; when it asks for trajectories, the per-step rows of
    the first `trajectories` episodes of each variant are appended to `trajectory_rows`."""
    identity, train = cell["identity"], cell["parent"]  # the replay, and the train cell whose checkpoint it replays
    frames = identity.get("frames")
    traced = identity.get("trajectories", 0)
    method = ResolvedMethod.model_validate(train["method"])
    run_id = run_id_of(train)
    count = identity["episodes"]
    rows: list[dict[str, Any]] = []
    scene, base = None, None
    for variant_index, variant in enumerate(identity["variants"]):
        started = time.perf_counter()
        indices = np.arange(variant_index * count, (variant_index + 1) * count)
        seeds = np.array([episode_seed(cell["cell_id"], int(i)) for i in indices])
        physics = {key: value for key, value in variant.items() if key in PHYSICS_KEYS}
        # Build a scene only when a variant needs a different one (object size, bounce threshold); damping and
        # materials are set on the scene already built, and every episode starts from its own seeded reset.
        variant_scene = tuple((key, physics[key]) for key in SCENE_KEYS if key in physics)
        if base is None or variant_scene != scene:
            scene = variant_scene
            base = make_env(train["task"], train["env"], num_envs=min(count, max_slots), autoreset=False,
                            physics=physics, render_size=frames["size"] if frames else None)
        elif physics:
            base.set_physics(physics)
        env = ActionChannel(base, scale=(variant.get("scale", 1.0),) * 2, noise=variant.get("noise", 0.0),
                            bias=variant.get("bias", 0.0))
        trajectory = rollout_episodes(agent, env, seeds, frames["every"] if frames else None, trace=bool(traced))
        metrics = episode_metrics(trajectory, method.cost, base.plausible_speed)
        if frames and frame_rows is not None:
            frame_rows.extend(_frame_rows(trajectory["frames"], indices, frames["every"], cell["cell_id"],
                                          identity, train, variant["name"]))
        if traced and trajectory_rows is not None:
            trajectory_rows.extend(_trajectory_rows(trajectory, indices[:traced], cell["cell_id"], identity, train,
                                                    variant["name"]))
        wall_s = (time.perf_counter() - started) / count
        for row_index, (episode, seed) in enumerate(zip(indices, seeds)):
            row = {
                "cell_id": cell["cell_id"], "train_cell_id": identity["train_cell_id"], "run_id": run_id,
                "task": train["task"], "method": method.name, "cost": method.cost, "lambda": method.lambda_,
                "dr": None if train["method"]["dr"] is None else json.dumps(train["method"]["dr"], sort_keys=True),
                "seed": train["seed"], "budget": identity["budget"], "family": identity["family"],
                "variant": variant["name"], "shift_scale": variant.get("scale", 1.0),
                "shift_noise": variant.get("noise", 0.0), "shift_bias": variant.get("bias", 0.0),
                "shift_params": json.dumps(physics, sort_keys=True) if physics else None,
                "episode": int(episode), "episode_seed": int(seed), "visual_cost": None, "wall_s": wall_s,
                "exploit": None, "plausible": None,
            }
            for key, values in metrics.items():
                value = values[row_index]
                row[key] = None if isinstance(value, float) and np.isnan(value) else value.item()
            rows.append(row)
    return rows


def _frame_rows(frames: np.ndarray, episodes: np.ndarray, every: int, cell_id: str, identity: dict, train: dict,
                variant: str) -> list[dict[str, Any]]:
    """`frames` rows from an (episodes, n_frames, H, W, 3) uint8 array, each frame PNG-encoded."""
    import io

    from PIL import Image

    rows = []
    for episode, episode_frames in zip(episodes, frames):
        for index, frame in enumerate(episode_frames):
            buffer = io.BytesIO()
            Image.fromarray(frame).save(buffer, format="PNG")
            rows.append({"cell_id": cell_id, "task": train["task"],
                         "method": train["method"]["name"], "seed": train["seed"], "budget": identity["budget"],
                         "family": identity["family"], "variant": variant, "episode": int(episode),
                         "step": (index + 1) * every, "png": buffer.getvalue()})
    return rows


def _trajectory_rows(trajectory: dict[str, np.ndarray], episodes: np.ndarray, cell_id: str, identity: dict,
                     train: dict, variant: str) -> list[dict[str, Any]]:
    """`trajectories` rows (one per step) of the first len(episodes) episodes of a variant's rollout arrays."""
    rows = []
    for row_index, episode in enumerate(episodes):
        position, velocity = trajectory["position"][row_index], trajectory["velocity"][row_index]
        in_goal = trajectory["success"][row_index]
        for step in range(position.shape[0]):
            rows.append({"cell_id": cell_id, "task": train["task"],
                         "method": train["method"]["name"], "seed": train["seed"], "budget": identity["budget"],
                         "family": identity["family"], "variant": variant, "episode": int(episode), "step": step + 1,
                         "position": None if np.isnan(position[step]) else float(position[step]),
                         "velocity": None if np.isnan(velocity[step]) else float(velocity[step]),
                         "in_goal": bool(in_goal[step])})
    return rows
