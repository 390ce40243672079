"""Replay a frozen checkpoint under one family's variants: explicit per-episode seeds.

By default (`replay.policy: mean`, `replay.horizon: full`) actions are the policy's deterministic mean and every
episode runs the full horizon (terminations are ignored, as in ManiSkill's evaluation), so the event-based
source criterion (`success_once`), the final-state criterion (`success_at_end`) and the stable criterion (goal
held over the final STABLE_WINDOW steps) are all read off the same trajectory. `policy: sample` draws actions
from the policy's Gaussian (each episode's noise from a generator seeded by its episode seed, so an outcome still
depends on its own seed alone); `horizon: until_success` ends each episode at its first success and computes its
metrics over the steps it ran (docs/spec.md, "Replay settings").
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pgsim.schema.cell_models import CellPayload, ReplayAudit, ReplayIdentity, TrainIdentity
from pgsim.schema.cells import draw_id, run_id_of
from pgsim.schema.registry import STABLE_WINDOW, replay_policy_width
from pgsim.schema.spec import FramesConfig
from pgsim.workers.costs import action_cost
from pgsim.workers.envs import make_env
from pgsim.workers.envs.action_channel import ActionChannel
from pgsim.workers.envs.base import episode_seed
from pgsim.workers.train import Agent, NumpyPolicy

POLICY_NOISE_STREAM = 0x706F6C  # keeps an episode's action noise apart from anything else seeded by its seed


def rollout_episodes(agent: Agent, env, seeds: np.ndarray, render_steps: tuple[int, ...] = (),
                     trace: bool = False, policy_mode: str = "mean",
                     stop_at_success: bool = False, policy_width: int | None = None) -> dict[str, np.ndarray]:
    """Run len(seeds) episodes, env.num_envs side by side, each for the full horizon.

    Returns arrays of shape (episodes, steps, ...), and "frames" (episodes, len(render_steps), H, W, 3) when
    frames are rendered: after the step-th action for each step in `render_steps` (0: right after the reset).
    The last batch is padded with extra seeds whose episodes are dropped, so every episode's outcome depends only
    on its own seed. `policy_mode` "sample" draws each action from N(mean, std), episode by episode from a
    generator seeded by (episode seed, POLICY_NOISE_STREAM). `stop_at_success`: a batch whose episodes have all
    succeeded stops stepping when nothing is rendered (what an episode does after its first success is not
    used then; see `episode_lengths`; its arrays are padded back to the horizon). `policy_width`: the actor runs
    in blocks of that many rows (NumpyPolicy.mean), so an episode's actions do not depend on env.num_envs.
    """
    slots = env.num_envs
    policy = agent.numpy_policy()  # the weights are frozen: one snapshot serves every batch
    batches = []
    for start in range(0, len(seeds), slots):
        chunk = list(seeds[start:start + slots])
        padding = slots - len(chunk)
        chunk += [int(chunk[-1]) + 1 + i for i in range(padding)]
        batch = _rollout_batch(policy, env, np.array(chunk), render_steps, trace, policy_mode,
                               stop_at_success and not render_steps, policy_width)
        batches.append({key: value[:slots - padding] for key, value in batch.items()})
    # Batches that stopped early are padded back to the horizon, so an episode's sums run over arrays of one
    # length whatever its batchmates did (numpy's pairwise sums round by length).
    batches = [_pad_steps(batch, env.max_episode_steps) for batch in batches]
    return {key: np.concatenate([batch[key] for batch in batches]) for key in batches[0]}


def _pad_steps(batch: dict[str, np.ndarray], horizon: int) -> dict[str, np.ndarray]:
    """A batch that stopped early, padded to the horizon by repeating its last step: every one of its episodes
    had ended by then, so the padding is never read (episode_lengths stops at the first success)."""
    padded = {}
    for key, value in batch.items():
        missing = horizon - value.shape[1]
        padded[key] = value if missing == 0 else np.concatenate([value, np.repeat(value[:, -1:], missing, axis=1)],
                                                                 axis=1)
    return padded


def _rollout_batch(policy: NumpyPolicy, env, seeds: np.ndarray, render_steps: tuple[int, ...],
                   trace: bool = False, policy_mode: str = "mean",
                   stop_when_all_succeeded: bool = False, policy_width: int | None = None) -> dict[str, np.ndarray]:
    observation = env.reset(seeds)
    noise = None if policy_mode == "mean" else [np.random.default_rng([int(seed), POLICY_NOISE_STREAM])
                                                 for seed in seeds]
    succeeded = np.zeros(len(seeds), dtype=bool)
    horizon = env.max_episode_steps
    keys: tuple[str, ...] = ("action", "reward", "success", "torque", "joint_velocity", "speed")
    keys += ("position", "velocity") if trace else ()
    record: dict[str, list] = {key: [] for key in keys}
    rendered = set(render_steps)
    if rendered:
        record["frames"] = [env.render_frames()] if 0 in rendered else []
    for step in range(horizon):
        mean = policy.mean(observation, policy_width)
        if noise is not None:  # the float32 arithmetic of NumpyPolicy.sample, one generator per episode
            draws = np.stack([rng.standard_normal(mean.shape[1], dtype=np.float32) for rng in noise])
            mean = mean + policy.std * draws
        action = np.clip(mean.astype(np.float64), env.action_low, env.action_high)
        observation, reward, _, _, info = env.step(action)
        record["action"].append(action)
        record["reward"].append(reward)
        for key in keys[2:]:
            record[key].append(info[key])
        if step + 1 in rendered:
            record["frames"].append(env.render_frames())
        succeeded |= np.asarray(info["success"], dtype=bool)
        if stop_when_all_succeeded and succeeded.all():
            break
    return {key: np.stack(values, axis=1) for key, values in record.items()}


def episode_lengths(success: np.ndarray) -> np.ndarray:
    """Steps each episode runs under `horizon: until_success`: up to and including its first success (the
    whole recorded horizon when it never succeeds)."""
    return np.where(success.any(axis=1), np.argmax(success, axis=1) + 1, success.shape[1])


def episode_metrics(trajectory: dict[str, np.ndarray], cost_form: str, plausible_speed: float | None,
                    stop_at_success: bool = False) -> dict:
    """Per-episode outcome and effort metrics from `rollout_episodes` arrays; each value has shape (episodes,).

    `stop_at_success`: each episode ends at its first success (length L = steps run): sums and means cover the L
    steps, `success_at_end` is read at step L, and `stable_success` is the goal held over the last STABLE_WINDOW of
    the L steps (all of them when L is shorter). The success at step L is the first, so the steps before it missed
    the goal: stable holds only where the window is that one step, which at STABLE_WINDOW 5 means an episode that
    succeeds on its very first step (docs/spec.md, "Replay settings"). Over the full horizon nothing is masked, so those
    metrics are numpy's plain sums and means of the arrays as recorded.
    """
    actions = trajectory["action"]  # (E, T, A)
    success = trajectory["success"].astype(bool)  # (E, T)
    speed = trajectory["speed"]
    episodes, horizon = success.shape
    lengths = episode_lengths(success) if stop_at_success else np.full(episodes, horizon)
    index = np.arange(horizon)[None, :]
    ran = index < lengths[:, None] if stop_at_success else None  # (E, T): the steps each episode ran

    def total(values: np.ndarray) -> np.ndarray:  # over the steps run; `values` (E, T)
        return values.sum(axis=1) if ran is None else np.where(ran, values, 0.0).sum(axis=1)

    def mean(values: np.ndarray) -> np.ndarray:
        return values.mean(axis=1) if ran is None else total(values) / lengths

    previous = np.concatenate([actions[:, :1], actions[:, :-1]], axis=1)
    flat, flat_previous = actions.reshape(-1, actions.shape[2]), previous.reshape(-1, actions.shape[2])
    cost = action_cost(cost_form, flat, flat_previous).reshape(episodes, horizon)
    success_once = success.any(axis=1)
    first_entry = np.argmax(success, axis=1)
    entry_speed = np.where(success_once, speed[np.arange(episodes), first_entry], np.nan)
    window = index >= (lengths - STABLE_WINDOW)[:, None]
    stable = (success | ~(window if ran is None else ran & window)).all(axis=1)
    torque = trajectory["torque"]
    metrics = {
        "success_once": success_once,
        "success_at_end": success[np.arange(episodes), lengths - 1],
        "stable_success": stable,
        "task_return": total(trajectory["reward"]),
        "cost_return": total(cost),
        "length": lengths,
        "action_l1": mean(np.abs(actions).sum(axis=2)),
        "action_energy": mean(np.square(actions).sum(axis=2)),
        "action_norm": mean(np.linalg.norm(actions, axis=2)),
        "action_delta": total(np.linalg.norm(actions - previous, axis=2)) / np.maximum(lengths - 1, 1),
        "torque_abs": mean(np.abs(torque).sum(axis=2)),
        "torque_power": mean(np.abs(torque * trajectory["joint_velocity"]).sum(axis=2)),
        "entry_speed": entry_speed,
        "peak_speed": speed.max(axis=1) if ran is None else np.where(ran, speed, -np.inf).max(axis=1),
    }
    if plausible_speed is not None:
        fast_entry = success_once & (entry_speed > plausible_speed)
        metrics["exploit"] = fast_entry & ~stable
        metrics["plausible"] = stable & ~fast_entry
    return metrics


def replay_checkpoint(agent: Agent, cell: CellPayload, max_slots: int = 64,
                      frame_rows: list[dict[str, Any]] | None = None,
                      trajectory_rows: list[dict[str, Any]] | None = None,
                      embedding_rows: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """All `episodes` rows of one replay cell (payload from the planner). When the cell asks for frames, their
    `frames` rows (PNG bytes) are appended to `frame_rows`; when it asks for trajectories, the per-step rows of
    the first `trajectories` episodes of each variant are appended to `trajectory_rows`. An audited replay
    (identity["audit"]) also renders the reset frame and every `every`-th step of every episode, appends each
    encoder's `embeddings` rows to `embedding_rows`, and saves the PNG frames of the first `saved_episodes`
    episodes of each nominal variant. `max_slots` (how many episodes step side by side) is a speed choice only:
    the actor runs in blocks of `replay_policy_width`, which the identity fixes. Raises EncoderError (one line) before
    any episode runs when an encoder cannot be loaded here."""
    from pgsim.workers.audit.encoders import audit_encoders

    identity, train = cell.identity, cell.train  # the replay, and the train cell whose checkpoint it replays
    assert isinstance(identity, ReplayIdentity)
    frames, audit = identity.frames, identity.audit
    encoders = [] if audit is None else audit_encoders(audit.encoders, audit.weights, audit.batch, cell.locations)
    traced = identity.trajectories
    stop_at_success = identity.stops_at_success
    method = train.method
    run_id = run_id_of(train.canonical())
    count = identity.episodes
    width = replay_policy_width(train.task, count)
    # whose episodes: its own, or the default-settings replay's
    draws = draw_id(cell.cell_id, identity.canonical())
    rows: list[dict[str, Any]] = []
    scene, base = None, None
    for variant_index, variant in enumerate(identity.variants):
        started = time.perf_counter()
        indices = np.arange(variant_index * count, (variant_index + 1) * count)
        seeds = np.array([episode_seed(draws, int(i)) for i in indices])
        physics = variant.physics
        # Build a scene only when a variant needs a different one (object size, bounce threshold); damping and
        # materials are set on the scene already built, and every episode starts from its own seeded reset.
        if base is None or variant.scene != scene:
            scene = variant.scene
            base = make_env(train.task, train.env, num_envs=min(count, max_slots), autoreset=False,
                            physics=physics, render_size=identity.render_size,
                            render_meshes=audit.meshes if audit else None, stepper=cell.runtime.stepper)
        elif physics:
            base.set_physics(physics)
        env = ActionChannel(base, scale=(variant.scale,) * 2, noise=variant.noise, bias=variant.bias)
        plan = RenderPlan.of(frames, audit, base.max_episode_steps)
        trajectory = rollout_episodes(agent, env, seeds, plan.steps, trace=bool(traced), policy_mode=identity.policy,
                                      stop_at_success=stop_at_success, policy_width=width)
        metrics = episode_metrics(trajectory, method.cost, base.plausible_speed, stop_at_success)
        where = (cell.cell_id, identity, train, variant.name)
        if plan.steps and frame_rows is not None:
            saved = audit.saved_episodes if audit and identity.family == "nominal" else 0
            frame_rows.extend(_frame_rows(trajectory["frames"], indices, plan.png_steps(saved), plan, *where))
        if encoders and embedding_rows is not None:
            embedding_rows.extend(_embedding_rows(trajectory["frames"], indices, plan, encoders, *where))
        if traced and trajectory_rows is not None:
            lengths = episode_lengths(trajectory["success"].astype(bool)) if stop_at_success else None
            trajectory_rows.extend(_trajectory_rows(trajectory, indices[:traced], *where, lengths=lengths))
        wall_s = (time.perf_counter() - started) / count
        for row_index, (episode, seed) in enumerate(zip(indices, seeds)):
            row = {
                "cell_id": cell.cell_id, "train_cell_id": identity.train_cell_id, "run_id": run_id,
                "task": train.task, "method": method.name, "cost": method.cost, "lambda": method.lambda_,
                "dr": None if method.dr is None else json.dumps(method.dr.model_dump(mode="json"), sort_keys=True),
                "cost_scale": method.cost_scale, "seed": train.seed, "budget": identity.budget,
                "family": identity.family,
                "variant": variant.name, "shift_scale": variant.scale,
                "shift_noise": variant.noise, "shift_bias": variant.bias,
                "shift_params": json.dumps(physics, sort_keys=True) if physics else None,
                "episode": int(episode), "episode_seed": int(seed), "visual_cost": None, "wall_s": wall_s,
                "exploit": None, "plausible": None,
            }
            for key, values in metrics.items():
                value = values[row_index]
                row[key] = None if isinstance(value, float) and np.isnan(value) else value.item()
            rows.append(row)
    return rows


@dataclass(frozen=True)
class RenderPlan:
    """Which steps a replay renders (0: the reset frame), for whom: `frames` (replay.frames: PNGs of every
    episode) and `audited` (the audit: the reset frame, then every `every`-th step, embedded). The reset frame is
    only frame_diff's reference, so it is rendered only when frame_diff embeds: a ManiSkill frame costs as much
    CPU as ~20 simulated steps (docs/usage.md, Visual audit), and the networks never look at it."""

    steps: tuple[int, ...]
    frames: tuple[int, ...]
    audited: tuple[int, ...]

    @classmethod
    def of(cls, frames: FramesConfig | None, audit: ReplayAudit | None, horizon: int) -> RenderPlan:
        shown = tuple(range(frames.every, horizon + 1, frames.every)) if frames else ()
        audited = (0, *range(audit.every, horizon + 1, audit.every)) if audit else ()
        reference = {0} if audit and "frame_diff" in audit.encoders else set()
        return cls(tuple(sorted(set(shown) | set(audited[1:]) | reference)), shown, audited)

    def png_steps(self, saved_episodes: int) -> Callable[[int], tuple[int, ...]]:
        """Steps saved as PNG for the episode at a position in its variant: replay.frames' steps, and the
        audit's (after the reset) for the first `saved_episodes` (the figure of saved nominal frames)."""
        with_audit = tuple(sorted(set(self.frames) | set(self.audited[1:])))
        return lambda position: with_audit if position < saved_episodes else self.frames


def _step_key(cell_id: str, identity: ReplayIdentity, train: TrainIdentity, variant: str, episode,
              step: int) -> dict[str, Any]:
    """The key every per-step replay row starts with (schema/tables.py _REPLAY_STEP_KEY)."""
    return {"cell_id": cell_id, "task": train.task, "method": train.method.name, "seed": train.seed,
            "budget": identity.budget, "family": identity.family, "variant": variant, "episode": int(episode),
            "step": int(step)}


def _frame_rows(frames: np.ndarray, episodes: np.ndarray, steps_of: Callable[[int], tuple[int, ...]],
                plan: RenderPlan, cell_id: str, identity: ReplayIdentity, train: TrainIdentity,
                variant: str) -> list[dict[str, Any]]:
    """`frames` rows (each frame PNG-encoded) from an (episodes, len(plan.steps), H, W, 3) uint8 array: for the
    episode at position i, the steps `steps_of(i)`."""
    import io

    from PIL import Image

    position_of = {step: index for index, step in enumerate(plan.steps)}
    rows = []
    for position, (episode, episode_frames) in enumerate(zip(episodes, frames)):
        for step in steps_of(position):
            buffer = io.BytesIO()
            Image.fromarray(episode_frames[position_of[step]]).save(buffer, format="PNG")
            rows.append({**_step_key(cell_id, identity, train, variant, episode, step), "png": buffer.getvalue()})
    return rows


def _embedding_rows(frames: np.ndarray, episodes: np.ndarray, plan: RenderPlan, encoders: list, cell_id: str,
                    identity: ReplayIdentity, train: TrainIdentity, variant: str) -> list[dict[str, Any]]:
    """`embeddings` rows, encoder by encoder, of the audited frames after the reset (steps every, 2 every, ...);
    the reset frame goes in too, as frame_diff's first reference (a blank frame where frame_diff is not asked
    for: the networks do not embed frame 0)."""
    if len(plan.audited) < 2:
        return []
    position_of = {step: index for index, step in enumerate(plan.steps)}
    audited = frames[:, [position_of[step] for step in plan.audited[1:]]]
    reset = frames[:, position_of[0]] if 0 in position_of else np.zeros_like(audited[:, 0])  # unseen unless rendered
    audited = np.concatenate([reset[:, None], audited], axis=1)  # (E, F+1, H, W, 3)
    rows = []
    for encoder in encoders:
        vectors = encoder.embed_episodes(audited)  # (E, F, dim)
        for episode, episode_vectors in zip(episodes, vectors):
            for step, vector in zip(plan.audited[1:], episode_vectors):
                rows.append({**_step_key(cell_id, identity, train, variant, episode, step), "encoder": encoder.name,
                             "vector": vector.tolist()})
    return rows


def _trajectory_rows(trajectory: dict[str, np.ndarray], episodes: np.ndarray, cell_id: str, identity: ReplayIdentity,
                     train: TrainIdentity, variant: str, lengths: np.ndarray | None = None) -> list[dict[str, Any]]:
    """`trajectories` rows (one per step) of the first len(episodes) episodes of a variant's rollout arrays
    (the first `lengths[i]` steps of each where episodes stop at their first success)."""
    rows = []
    for row_index, episode in enumerate(episodes):
        position, velocity = trajectory["position"][row_index], trajectory["velocity"][row_index]
        in_goal = trajectory["success"][row_index]
        steps = position.shape[0] if lengths is None else int(lengths[row_index])
        for step in range(steps):
            rows.append({**_step_key(cell_id, identity, train, variant, episode, step + 1),
                         "position": None if np.isnan(position[step]) else float(position[step]),
                         "velocity": None if np.isnan(velocity[step]) else float(velocity[step]),
                         "in_goal": bool(in_goal[step])})
    return rows
