"""The CLIP-reward baseline's reward term (paper Table XXII): the frozen visual prior moved into the PPO reward.

A method with cost form `visual` trains on r_t - lambda * v_t, where v_t is the visual cost of what the env shows:
each training env's frame is rendered every `stride` steps of its episode, embedded by the audit encoder, and
scored against a manifold (Manifold.frame_costs: mean distance to the k nearest successful nominal frames of the
study's named checkpoints, over the fit set's own distance scale). The cost of a rendered step holds for the
stride - 1 steps after it (piecewise constant); the steps before an episode's first render carry none, and an
episode's last step keeps the held cost (the env has already reset that slot, so its final frame is not there to
render). The reset frame of every episode is rendered too: frame_diff differences against it.

Nothing here draws a random number and every frame comes from the env's own state, so a rerun of a train cell
gives the same bits; methods without a visual cost never build this object.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from pgsim.schema.cell_models import CellPayload
    from pgsim.schema.spec import ResolvedMethod
    from pgsim.store.files import Store
    from pgsim.workers.run import Inputs


class VisualReward:
    """Per-step visual costs of a batch env's slots during training (see the module docstring).

    `env` must render (built with render_size; `render_frames()` -> (num_envs, H, W, 3) uint8 and
    `render_slots(slots)` -> (len(slots), H, W, 3): a ManiSkill slot is a whole renderer, so only the slots due
    are drawn); `encoder.embed_episodes((E, F+1, H, W, 3)) -> (E, F, D)`;
    `manifold.frame_costs((M, D)) -> (M,)`.
    """

    def __init__(self, env, encoder, manifold, stride: int):
        self.env, self.encoder, self.manifold, self.stride = env, encoder, manifold, int(stride)
        count = env.num_envs
        self.elapsed = np.zeros(count, dtype=np.int64)  # steps of each slot's current episode
        self.held = np.zeros(count)  # the cost of each slot's last rendered step
        self.reference: np.ndarray | None = None  # each slot's last rendered frame (frame_diff's previous frame)
        self.episode_cost = np.zeros(count)
        self._finished: list[float] = []  # mean per-step visual cost of the episodes finished since the last log
        self._scored = 0
        self._seconds = 0.0
        self._render_seconds = 0.0

    def reset(self) -> None:
        """After env.reset(): every slot starts an episode; render its reset frame."""
        started = time.perf_counter()
        self.reference = self.env.render_frames().copy()
        self.elapsed[:], self.held[:], self.episode_cost[:] = 0, 0.0, 0.0
        self._seconds += time.perf_counter() - started
        self._render_seconds += time.perf_counter() - started

    def step(self, done: np.ndarray) -> np.ndarray:
        """After env.step(): (num_envs,) the visual cost of this step per slot. `done` marks slots whose episode
        ended at this step (the env has reset them already)."""
        started = time.perf_counter()
        self.elapsed += 1
        due = np.flatnonzero(~done & (self.elapsed % self.stride == 0))
        reference = self.reference
        assert reference is not None, "VisualReward.step before reset"  # reset() renders every slot's reset frame
        if len(due):
            frames = self._render(due)
            pairs = np.stack([reference[due], frames], axis=1)  # (n, 2, H, W, 3): previous frame, this one
            vectors = self.encoder.embed_episodes(pairs)[:, 0]
            self.held[due] = self.manifold.frame_costs(vectors, None)
            reference[due] = frames
            self._scored += len(due)
        cost = self.held.copy()
        self.episode_cost += cost
        ended = np.flatnonzero(done)
        if len(ended):
            self._finished.extend((self.episode_cost[ended] / self.elapsed[ended]).tolist())
            reference[ended] = self._render(ended)  # the next episode's reset frame
            self.elapsed[ended], self.held[ended], self.episode_cost[ended] = 0, 0.0, 0.0
        self._seconds += time.perf_counter() - started
        return cost

    def _render(self, slots: np.ndarray) -> np.ndarray:
        started = time.perf_counter()
        frames = self.env.render_slots(slots)
        self._render_seconds += time.perf_counter() - started
        return frames

    def log(self) -> dict[str, Any]:
        """What the PPO iteration's log row adds (and clears): the mean per-step visual cost of the episodes that
        finished, how many frames were scored, and the seconds the term took (all of it, and rendering alone)."""
        row = {"visual_cost": float(np.mean(self._finished)) if self._finished else None,
               "visual_frames": self._scored, "visual_s": self._seconds, "visual_render_s": self._render_seconds}
        self._finished, self._scored, self._seconds, self._render_seconds = [], 0, 0.0, 0.0
        return row


def load_visual_inputs(method: ResolvedMethod, payload: CellPayload, store: Store,
                       inputs: Inputs):
    """(encoder, manifold) of a visual method's train cell, or a one-line CellError: the manifold is the artifact
    its audit cell committed (that cell is one of the train cell's dependencies), the encoder the one the audit
    embeds with (clip: the file at the payload's location, its sha256 checked against the identity's weights)."""
    from pgsim.store.files import ArtifactError
    from pgsim.workers.audit.encoders import EncoderError, audit_encoders
    from pgsim.workers.audit.manifold import Manifold
    from pgsim.workers.errors import CellError
    from pgsim.workers.run import committed_manifest

    visual, cell_id = method.visual, payload.cell_id
    if visual is None:
        raise CellError(f"train cell {cell_id} ({method.name}): not a visual method")
    audit_id = visual.manifold_cell_id
    manifest = committed_manifest(store, inputs, audit_id)
    if manifest is None:
        raise CellError(f"train cell {cell_id}: its manifold's audit cell {audit_id} has no committed manifest in "
                        f"{store.paths.root}; run the study again to audit the manifold's checkpoints first")
    if manifest.manifold is None:
        why = "; ".join(manifest.notes or ["no manifold"])
        raise CellError(f"train cell {cell_id} ({method.name}): audit cell {audit_id} fit no manifold ({why}); "
                        "name a method and budget whose nominal replays succeed in manifold: {method, budget}")
    try:
        manifold = Manifold.from_bytes(store.get_artifact(manifest.manifold))
        encoder = audit_encoders([visual.encoder], {visual.encoder: visual.weights}, visual.batch,
                                 payload.locations)[0]
    except (ArtifactError, EncoderError) as exc:
        raise CellError(f"train cell {cell_id} ({method.name}): {exc}") from None
    return encoder, manifold
