"""Typed cells: what a cell is (its identity), what a worker is handed (its payload) and what it commits (its
manifest), as models a worker reads by attribute.

`schema/cells.py` builds each identity as plain JSON data, because that is what is hashed and a 100,000-cell grid
must expand in about a second; these models are the same data typed. Each identity model's `canonical()` is
exactly the dict its cell id hashes (fields absent at their default stay absent, floats stay floats), so typing a
cell never moves an id: `tests/test_cell_models.py` round-trips every cell of every spec in `dags/` and
`examples/` through them. The defaults live here once (a replay's `policy` is `"mean"` unless its identity says
otherwise, a variant's `scale` is 1.0): no worker restates them.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer

from pgsim.schema.base import NonNegativeInt, PositiveInt, Strict
from pgsim.schema.registry import PHYSICS_KEYS, SCENE_KEYS
from pgsim.schema.spec import (
    CellKind,
    FramesConfig,
    PPOConfig,
    ReplayConfig,
    ResolvedEnv,
    ResolvedMethod,
    Variant,
)

__all__ = [
    "AuditIdentity", "CellIdentity", "CellPayload", "CellRuntime", "Manifest", "NoopIdentity",
    "ReplayAudit", "ReplayIdentity", "ReplayVariant", "TrainIdentity", "identity_model", "manifest_json",
]


class _Identity(Strict):
    """What every identity shares: its kind and the worker semantics version that made it."""

    version: int

    def canonical(self) -> dict[str, Any]:
        """The identity as its cell id hashes it (cells.cell_id_of of this is the cell's id)."""
        return self.model_dump(mode="json", by_alias=True)


class TrainIdentity(_Identity):
    """One segment of a training run: the run (task, method, seed, PPO and env settings) up to `budget` env steps."""

    kind: Literal["train"]
    task: str
    method: ResolvedMethod
    seed: int
    budget: PositiveInt
    ppo: PPOConfig
    env: ResolvedEnv

    # `-> Any` on a serializer: pydantic builds its return schema from the annotation, and Any keeps it untyped
    @model_serializer(mode="wrap")
    def _omit_absent_env(self, handler: SerializerFunctionWrapHandler) -> Any:
        data = handler(self)
        data["env"] = {key: value for key, value in data["env"].items() if value is not None}
        return data

    @property
    def start(self) -> int:
        """The env step this segment starts at (the checkpoint boundary before its budget)."""
        return self.budget - self.ppo.checkpoint_every


class ReplayVariant(Variant):
    """One variant as a replay identity holds it: the action channel always (its defaults filled in), the physics
    keys only where the variant sets them."""

    @model_serializer(mode="wrap")
    def _omit_unset_physics(self, handler: SerializerFunctionWrapHandler) -> Any:  # Any: see TrainIdentity
        return {key: value for key, value in handler(self).items() if value is not None}

    @property
    def physics(self) -> dict[str, float]:
        """The physics keys this variant sets (what the simulator changes), in the registry's order."""
        return {key: value for key in PHYSICS_KEYS if (value := getattr(self, key)) is not None}

    @property
    def scene(self) -> tuple[tuple[str, float], ...]:
        """The physics keys fixed when a scene is built: two variants with the same share one scene."""
        physics = self.physics
        return tuple((key, physics[key]) for key in SCENE_KEYS if key in physics)


class ReplayAudit(Strict):
    """What an audited replay adds to its identity: how it renders, and which encoders (with weights) embed."""

    encoders: list[str]
    weights: dict[str, str | None]
    size: PositiveInt
    every: PositiveInt
    saved_episodes: NonNegativeInt
    batch: PositiveInt
    meshes: str = "full"
    """The robot meshes frames are drawn with (registry.mesh_identity); ids from before the setting drew full."""


class ReplayIdentity(_Identity):
    """One frozen checkpoint replayed under every variant of one family."""

    kind: Literal["replay"]
    train_cell_id: str
    budget: PositiveInt
    family: str
    variants: list[ReplayVariant]
    episodes: PositiveInt
    frames: FramesConfig | None = None
    trajectories: NonNegativeInt = 0
    policy: Literal["mean", "sample"] = ReplayConfig.model_fields["policy"].default
    horizon: Literal["full", "until_success"] = ReplayConfig.model_fields["horizon"].default
    paired_draws: bool = False
    audit: ReplayAudit | None = None

    @model_serializer(mode="wrap")
    def _omit_defaults(self, handler: SerializerFunctionWrapHandler) -> Any:  # Any: see TrainIdentity
        """Every optional setting is absent at its default (so ids made before a setting existed keep theirs)."""
        data = handler(self)
        for key in ("frames", "trajectories", "policy", "horizon", "paired_draws", "audit"):
            if data.get(key) == type(self).model_fields[key].default:
                data.pop(key, None)
        return data

    @property
    def stops_at_success(self) -> bool:
        return self.horizon == "until_success"

    @property
    def render_size(self) -> int | None:
        """Frame size when this replay renders (saved frames, else the audit's), None when it does not."""
        if self.frames is not None:
            return self.frames.size
        return None if self.audit is None else self.audit.size


class AuditIdentity(_Identity):
    """One manifold fit (from the `fit` replays' successful nominal episodes) scoring every `scored` replay."""

    kind: Literal["audit"]
    task: str
    budget: PositiveInt
    encoder: str
    weights: str | None
    k: PositiveInt
    fit_success: Literal["success_once", "stable_success"]
    fit: list[str]
    scored: list[str]


class NoopIdentity(_Identity):
    """A cell that does nothing (or raises): scheduler benchmarks and failure-handling tests."""

    kind: Literal["noop"]
    study: str
    index: int
    sleep_s: float
    fail: bool


CellIdentity = Annotated[TrainIdentity | ReplayIdentity | AuditIdentity | NoopIdentity, Field(discriminator="kind")]
_MODELS: dict[str, type[_Identity]] = {"train": TrainIdentity, "replay": ReplayIdentity, "audit": AuditIdentity,
                                       "noop": NoopIdentity}


def identity_model(identity: dict[str, Any]) -> TrainIdentity | ReplayIdentity | AuditIdentity | NoopIdentity:
    """The typed form of an identity dict (as cells.expand_cells builds it, or as a manifest or ledger holds it)."""
    return _MODELS[identity["kind"]].model_validate(identity)  # type: ignore[return-value]


class CellRuntime(Strict):
    """How a cell's work is run where that cannot change its results (not hashed)."""

    stepper: Literal["lean", "maniskill"] | None = None
    """What steps a ManiSkill task (workers/envs/lean.py); None: not a ManiSkill cell, or the default."""


class CellPayload(Strict):
    """What a worker receives for one cell: its id and typed identity, the train identity a replay evaluates, its
    dependencies, where this machine keeps inputs the identity names by digest, and how to run it."""

    cell_id: str
    kind: CellKind
    identity: CellIdentity
    parent: TrainIdentity | None = None
    deps: tuple[str, ...] = ()
    locations: dict[str, str] = Field(default_factory=dict)
    """e.g. `clip_checkpoint`: the path of the file whose sha256 the identity names."""
    runtime: CellRuntime = Field(default_factory=CellRuntime)

    @property
    def train(self) -> TrainIdentity:
        """The train identity whose checkpoint this replay evaluates, or a train cell's own."""
        if isinstance(self.identity, TrainIdentity):
            return self.identity
        if self.parent is None:
            raise LookupError(f"{self.kind} cell {self.cell_id} has no train cell")
        return self.parent


class Manifest(BaseModel):
    """What a committed cell wrote last (store.files.Store.write_manifest): who ran it when, under which kernels,
    its Parquet parts (inside the store) and the artifacts it committed by digest. Written by every pgsim version
    since the first, so it reads any field it does not name as it stands (`extra="allow"`) and types the ones the
    workers and the driver read."""

    model_config = ConfigDict(extra="allow", frozen=True)

    cell_id: str
    kind: CellKind
    worker: str | None = None
    started_at: float | None = None
    finished_at: float | None = None
    parts: list[str] = Field(default_factory=list)
    notes: list[str] = Field(default_factory=list)
    checkpoints: dict[str, str] = Field(default_factory=dict)
    """Checkpoint sha256 by budget (a train cell's one checkpoint)."""
    resume: str | None = None
    """The sha256 of the state the next segment resumes from."""
    kernels: dict[str, Any] | None = None
    """The kernel pins in effect (pgsim.arithmetic.in_effect)."""
    numeric_env: dict[str, Any] | None = None
    """The machine's arithmetic (pgsim.arithmetic.numeric_environment; None: a manifest from before it)."""
    # train cells
    run_id: str | None = None
    visual: list[dict[str, Any]] | None = None
    """A visual method's per-iteration visual-cost log (train_log has no visual columns)."""
    # replay cells
    checkpoint: str | None = None
    """The sha256 of the checkpoint a replay evaluated."""
    rows: int | None = None
    """Rows written to the cell's main table (a replay's episodes, an audit's visual_costs)."""
    frames: int | None = None
    trajectories: int | None = None
    embeddings: int | None = None
    # audit cells
    manifold: str | None = None
    """The sha256 of the manifold an audit cell fit (None: it fit none; its notes say why)."""
    fit_episodes: int | None = None
    fit_frames: int | None = None

    def checkpoint_at(self, budget: int) -> str:
        try:
            return self.checkpoints[str(budget)]
        except KeyError:
            raise LookupError(f"train cell {self.cell_id} committed no checkpoint at {budget} steps") from None

    def as_dict(self) -> dict[str, Any]:
        """The manifest as JSON data: the fields it was given (or read with), nothing filled in."""
        return self.model_dump(mode="json", exclude_unset=True)


def manifest_json(manifest: Manifest) -> str:
    """A manifest as the store and the ledger keep it (sorted keys)."""
    return json.dumps(manifest.as_dict(), sort_keys=True)
