"""The study spec: a strict pydantic model of a YAML file, with errors a user can act on.

`load_spec(path)` either returns a fully resolved `StudySpec` or raises `SpecError`, whose lines each name the
file, the field and what was expected. Nothing here starts a job or touches the store.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, get_args

import yaml
from pydantic import (
    BaseModel,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from pgsim.errors import SpecError
from pgsim.schema.audit_spec import AuditConfig
from pgsim.schema.base import FieldError as _FieldError
from pgsim.schema.base import NonNegativeInt, PositiveInt, read_source, yaml_document
from pgsim.schema.base import Strict as _Strict
from pgsim.schema.custom_term import TermError, check_path_syntax, term_identity
from pgsim.schema.registry import (
    COST_FORMS,
    COST_SCALES,
    CUSTOM_METHODS,
    DEFAULT_COST_SCALE,
    DEFAULT_DR,
    DEFAULT_VARIANTS,
    FAMILIES,
    LEAN_CONTROL_MODES,
    LEAN_TASKS,
    METHODS,
    TASKS,
    VISUAL_METHODS,
    TaskInfo,
    default_stepper,
    known_task,
    lean_covers,
    task_info,
)


class DomainRandomization(_Strict):
    """Train-time action-channel randomization: a_exec = scale * a + noise * N(0, 1), scale ~ U(low, high)."""

    scale: list[float] = Field(default_factory=lambda: list(DEFAULT_DR["scale"]))
    """[low, high] range of the per-episode action scale."""
    noise: float = Field(default=DEFAULT_DR["noise"], ge=0)
    """Standard deviation of per-step Gaussian action noise."""

    @field_validator("scale")
    @classmethod
    def _scale_range(cls, value: list[float]) -> list[float]:
        if len(value) != 2 or not 0 < value[0] <= value[1]:
            raise ValueError(f"expected [low, high] with 0 < low <= high, got {value}")
        return [float(v) for v in value]


class ManifoldSource(_Strict):
    """Where a visual method's manifold comes from: an audit cell fit from the successful nominal episodes of one
    method's checkpoints (every seed of the study) at one budget, with the study's audit encoder."""

    method: str
    """A method name of this study (one without a visual cost)."""
    budget: PositiveInt
    """A budget of this study."""


class MethodEntry(_Strict):
    """One method: a built-in name with optional overrides, a custom cost form with a name, or your own term."""

    method: str | None = None
    """A built-in method: vanilla, smooth, dr, pg, pg+dr, l1, energy (clip_reward: a visual cost; custom: the
    spec's own `term`)."""
    name: str | None = None
    """Label used in tables; defaults to the method name (with lambda when it is overridden)."""
    cost: str | None = None
    """Action-cost form: none, norm, l1, energy, delta."""
    lambda_: float | None = Field(default=None, alias="lambda", ge=0)
    """Action-cost coefficient in R_train = sum_t r_t - lambda * c(a_t)."""
    cost_scale: str | None = None
    """How lambda * c(a_t) reaches the per-step reward: step (default: lambda * c(a_t) every step) or episode_mean
    (eq. (1): lambda * c(a_t) / T every step, T the episode horizon, so an episode pays lambda * mean_t c(a_t))."""
    term: str | None = None
    """Custom method only (required there): 'module:callable', called as term(actions, previous_actions,
    observations) -> (N,) costs (schema/custom_term.py); its module's source digest is in the cell id."""
    dr: DomainRandomization | bool | None = None
    """Action-noise DR: true for the default ranges, a mapping to set them, false to turn it off."""
    stride: PositiveInt | None = None
    """Visual cost only: render and score each training env's frame every this many steps (default 10); the cost
    is held for the steps in between."""
    manifold: ManifoldSource | None = None
    """Visual cost only (required there): which of the study's checkpoints the manifold is fit from."""

    @field_validator("method")
    @classmethod
    def _known_method(cls, value: str | None) -> str | None:
        known = [*METHODS, *VISUAL_METHODS, *CUSTOM_METHODS]
        if value is not None and value not in known:
            raise ValueError(f"unknown method {value!r}; expected one of {', '.join(known)}")
        return value

    @field_validator("cost")
    @classmethod
    def _known_cost(cls, value: str | None) -> str | None:
        if value is not None and value not in COST_FORMS:
            raise ValueError(f"unknown cost form {value!r}; expected one of {', '.join(COST_FORMS)}")
        return value

    @field_validator("cost_scale")
    @classmethod
    def _known_cost_scale(cls, value: str | None) -> str | None:
        if value is not None and value not in COST_SCALES:
            raise ValueError(f"unknown cost_scale {value!r}; expected one of {', '.join(COST_SCALES)}")
        return value

    @field_validator("term")
    @classmethod
    def _term_syntax(cls, value: str | None) -> str | None:
        return value if value is None else check_path_syntax(value)

    @model_validator(mode="after")
    def _method_or_cost(self) -> MethodEntry:
        if self.method is None and (self.cost is None or self.name is None):
            raise ValueError("a custom method needs both 'name' and 'cost' (or name a built-in with 'method')")
        custom = (self.cost or self._base()["cost"]) == "custom"
        if custom and (self.term is None or self.name is None):
            raise ValueError("method custom needs a name (its label in tables) and a term: write {method: custom, "
                             "name: my-term, term: 'module:callable', lambda: 0.05}")
        if not custom and self.term is not None:
            raise ValueError("term belongs to your own method: write method: custom (or cost: custom)")
        if (self.cost or self._base()["cost"]) == "none" and self.cost_scale not in (None, DEFAULT_COST_SCALE):
            raise ValueError(f"cost_scale {self.cost_scale} scales an action cost, and this method has none "
                             "(cost form 'none'): leave cost_scale out")
        visual = (self.cost or self._base()["cost"]) == "visual"
        if visual and self.manifold is None:
            raise ValueError("a visual cost is measured against a manifold: add manifold: {method: M, budget: B} "
                             "naming a method and budget of this study (e.g. {method: pg, budget: 131072})")
        if not visual and (self.manifold is not None or self.stride is not None):
            raise ValueError("stride and manifold belong to a visual cost (method clip_reward or cost: visual)")
        return self

    def _base(self) -> dict[str, Any]:
        if self.method is None:
            return {"cost": "none", "lambda": 0.0, "dr": None}
        return METHODS.get(self.method) or VISUAL_METHODS.get(self.method) or CUSTOM_METHODS[self.method]

    def resolve(self) -> dict[str, Any]:
        """The fully resolved method: name, cost, lambda, dr (None or {'scale': [lo, hi], 'noise': s}); a visual
        cost adds 'visual': {stride, manifold: {method, budget}}, which expand_cells turns into the cell's own
        (encoder, weights, manifold_cell_id...); a custom cost adds 'term': {path, sha256} (custom_term.py); a
        cost_scale other than step adds 'cost_scale'. Each key is absent otherwise, so no other method's id
        changes. Raises TermError (a ValueError) when a custom term does not load."""
        base = self._base()
        cost = self.cost or base["cost"]
        lam = float(self.lambda_) if self.lambda_ is not None else float(base["lambda"])
        if self.dr is None:
            dr = base["dr"]
        elif self.dr is True:
            dr = DEFAULT_DR
        elif self.dr is False:
            dr = None
        else:
            dr = self.dr.model_dump()
        dr = None if dr is None else {"scale": [float(v) for v in dr["scale"]], "noise": float(dr["noise"])}
        name = self.name
        if name is None:
            name = str(self.method)  # unnamed: a built-in method (_names_what_it_is)
            if self.lambda_ is not None and lam != base["lambda"]:
                name = f"{self.method}@{lam:g}"
            if self.dr is not None and dr != base["dr"]:
                name += "" if dr is None else f"(dr={dr['scale'][0]:g}-{dr['scale'][1]:g},n={dr['noise']:g})"
        cost_scale = self.cost_scale or DEFAULT_COST_SCALE
        if self.name is None and cost_scale != DEFAULT_COST_SCALE:
            name += f"@{cost_scale}"  # energy@episode_mean (the rows say it too: episodes.cost_scale)
        if cost == "none" and lam != 0.0:
            raise ValueError(f"method {name!r}: cost form 'none' takes no lambda (got {lam:g})")
        resolved = {"name": name, "cost": cost, "lambda": lam, "dr": dr}
        if cost_scale != DEFAULT_COST_SCALE:
            resolved["cost_scale"] = cost_scale
        if cost == "custom":
            if self.term is None:
                raise ValueError(f"method {name!r}: a custom method names its term ('module:callable')")
            resolved["term"] = term_identity(self.term)
        if cost == "visual":
            stride = self.stride or base.get("stride") or VISUAL_METHODS["clip_reward"]["stride"]
            if self.name is None and stride != base.get("stride"):
                resolved["name"] = f"{name}(stride={stride})"
            if self.manifold is None:  # the validator asks for one first
                raise SpecError(f"method {name!r}: a visual cost needs manifold: {{method: M, budget: B}}")
            resolved["visual"] = {"stride": stride, "manifold": self.manifold.model_dump()}
        return resolved


class VisualTerm(_Strict):
    """A visual cost as a train cell's identity holds it: frames rendered at the audit's size every `stride` steps,
    embedded by `encoder` (with `weights`), scored against the manifold the audit cell `manifold_cell_id` fit."""

    stride: PositiveInt
    encoder: str
    weights: str | None = None
    size: PositiveInt
    batch: PositiveInt
    manifold_cell_id: str
    meshes: str = "full"
    """The robot meshes frames are drawn with (registry.mesh_identity); ids from before the setting drew full."""


class CustomTerm(_Strict):
    """A custom method's term as a cell identity holds it (custom_term.term_identity): its import path and the
    sha256 of its module's source file, or (no source file) its distribution and version."""

    path: str
    sha256: str | None = None
    distribution: str | None = None
    version: str | None = None

    # `-> Any` on a serializer: pydantic builds its return schema from the annotation, and Any keeps it untyped
    @model_serializer(mode="wrap")
    def _omit_absent(self, handler: SerializerFunctionWrapHandler) -> Any:
        return {key: value for key, value in handler(self).items() if value is not None}


class ResolvedMethod(_Strict):
    """A method as a cell identity holds it (MethodEntry.resolve()), typed for the workers."""

    name: str
    cost: str
    lambda_: float = Field(alias="lambda", ge=0)
    dr: DomainRandomization | None = None
    cost_scale: Literal["step", "episode_mean"] = "step"
    """Absent from dumps at the default, step."""
    visual: VisualTerm | None = None
    """Set for a visual cost only; absent from dumps otherwise (every other method's canonical form, and so its
    cell ids, stay what they were)."""
    term: CustomTerm | None = None
    """Set for a custom cost only; absent from dumps otherwise."""

    @model_serializer(mode="wrap")
    def _omit_absent_visual(self, handler: SerializerFunctionWrapHandler) -> Any:  # Any: see _omit_absent
        data = handler(self)
        for key in ("visual", "term"):
            if data.get(key) is None:
                data.pop(key, None)
        if data.get("cost_scale") == DEFAULT_COST_SCALE:
            data.pop("cost_scale")
        return data


class Variant(_Strict):
    """One replay variant. Action channel: a_exec = scale * a + bias + noise * N(0, 1). Physics (ManiSkill): the
    keys of its family (see workers/envs/maniskill.py); unset keys stay nominal."""

    name: str
    scale: float = Field(default=1.0, gt=0)
    noise: float = Field(default=0.0, ge=0)
    bias: float = 0.0
    linear_damping: float | None = Field(default=None, ge=0)
    angular_damping: float | None = Field(default=None, ge=0)
    static_friction: float | None = Field(default=None, ge=0)
    dynamic_friction: float | None = Field(default=None, ge=0)
    restitution: float | None = Field(default=None, ge=0, le=1)
    bounce_threshold: float | None = Field(default=None, gt=0)
    size_scale: float | None = Field(default=None, gt=0)


class FamilyConfig(_Strict):
    variants: list[Variant] | None = None
    """Variants of this family; the defaults of the family when left out."""

    @field_validator("variants")
    @classmethod
    def _non_empty_unique(cls, value: list[Variant] | None) -> list[Variant] | None:
        if value is not None:
            if not value:
                raise ValueError("expected at least one variant")
            names = [variant.name for variant in value]
            if len(set(names)) != len(names):
                raise ValueError(f"variant names repeat: {names}")
        return value


class FramesConfig(_Strict):
    """Small rendered frames saved per replayed episode, for the visual audit (ManiSkill tasks)."""

    every: PositiveInt = 10
    """Save a frame every this many steps (the first at step `every`)."""
    size: PositiveInt = 128
    """Width and height in pixels."""


class ReplayConfig(_Strict):
    families: list[str] | dict[str, FamilyConfig | None] = Field(default_factory=lambda: ["nominal", "action_shift"])
    """Replay families: a list of names, or a mapping name -> {variants: [...]}."""
    episodes: PositiveInt = 20
    """Episodes per variant per checkpoint; each has an explicit seed derived from the cell id."""
    frames: FramesConfig | None = None
    """Save rendered frames of every replayed episode (off unless given)."""
    trajectories: NonNegativeInt = 0
    """Trace the first this many episodes of every variant step by step into the `trajectories` table
    (position, velocity, in-goal per step; Fig. 2). 0 = off."""
    policy: str = "mean"
    """`mean`: the policy's deterministic mean action (the default); `sample`: actions drawn from the policy's
    Gaussian, the noise of each episode from its own generator seeded by its episode seed. In the replay
    identity only when not the default."""
    horizon: str = "full"
    """`full`: every episode runs the whole horizon (terminations ignored; the default); `until_success`: each
    episode stops at its first success (docs/spec.md, "Replay settings"). In the replay identity only when not the
    default."""

    POLICIES: ClassVar[tuple[str, ...]] = ("mean", "sample")
    HORIZONS: ClassVar[tuple[str, ...]] = ("full", "until_success")
    SETTING_KEYS: ClassVar[tuple[str, ...]] = ("policy", "horizon", "paired_draws")
    """Every key identity_extras may add to a replay identity (cells.draw_id drops them to find the default's)."""

    @field_validator("policy")
    @classmethod
    def _known_policy(cls, value: str) -> str:
        if value not in cls.POLICIES:
            raise ValueError(f"unknown replay policy {value!r}; expected one of {', '.join(cls.POLICIES)}")
        return value

    @field_validator("horizon")
    @classmethod
    def _known_horizon(cls, value: str) -> str:
        if value not in cls.HORIZONS:
            raise ValueError(f"unknown replay horizon {value!r}; expected one of {', '.join(cls.HORIZONS)}")
        return value

    def identity_extras(self) -> dict[str, Any]:
        """The replay settings a replay identity holds: each only when it is not its default, so the ids of
        replays written before the settings existed keep their meaning. With either, `paired_draws` says that
        the replay draws the episodes (seeds) the same replay at the default settings draws (cells.draw_id), so
        a comparison of the settings is paired episode by episode; ids made before it drew from their own id."""
        extras: dict[str, Any] = {}
        if self.policy != self.POLICIES[0]:
            extras["policy"] = self.policy
        if self.horizon != self.HORIZONS[0]:
            extras["horizon"] = self.horizon
        if extras:
            extras["paired_draws"] = True
        return extras

    @field_validator("families")
    @classmethod
    def _known_families(cls, value: list[str] | dict[str, FamilyConfig | None]
                        ) -> list[str] | dict[str, FamilyConfig | None]:
        names = list(value)
        if not names:
            raise ValueError("expected at least one replay family")
        for name in names:
            if name not in FAMILIES:
                hint = " ('stable' is recorded on every episode of every family)" if name == "stable" else ""
                raise ValueError(f"unknown family {name!r}; expected one of {', '.join(FAMILIES)}{hint}")
        if len(set(names)) != len(names):
            raise ValueError(f"families repeat: {names}")
        return value

    def resolved_families(self) -> dict[str, list[dict[str, Any]]]:
        items = self.families.items() if isinstance(self.families, dict) else ((n, None) for n in self.families)
        resolved = {}
        for name, config in items:
            if config is not None and config.variants is not None:
                variants = [v.model_dump() for v in config.variants]
            elif name in DEFAULT_VARIANTS:
                variants = [Variant(**v).model_dump() for v in DEFAULT_VARIANTS[name]]
            else:
                raise ValueError(f"family {name!r} has no default variants here; list them under 'variants'")
            resolved[name] = [{k: (float(v) if isinstance(v, (int, float)) else v) for k, v in d.items()
                               if v is not None} for d in variants]
        return resolved


class PPOConfig(_Strict):
    """PPO settings (CleanRL `ppo_continuous_action`); one set for every method of a study."""

    num_envs: PositiveInt = 16
    """Parallel environments per training run (CPU ManiSkill steps them in a loop, so this sets the batch shape,
    not the speed)."""
    num_steps: PositiveInt = 64
    """Steps per environment per rollout; batch = num_envs * num_steps."""
    learning_rate: float = Field(default=3e-4, gt=0)
    """Adam learning rate, constant: a schedule tied to the total budget would break shared-budget checkpoints."""
    gamma: float = Field(default=0.8, gt=0, le=1)
    """ManiSkill's PPO value for its tabletop tasks: 50-step episodes with a dense normalized reward."""
    gae_lambda: float = Field(default=0.9, ge=0, le=1)
    num_minibatches: PositiveInt = 8
    update_epochs: PositiveInt = 8
    """Eight passes over each 1,024-step batch: at a 131k budget the run is sample-limited, not compute-limited."""
    clip_coef: float = Field(default=0.2, gt=0)
    ent_coef: float = Field(default=0.0, ge=0)
    vf_coef: float = Field(default=0.5, ge=0)
    max_grad_norm: float = Field(default=0.5, gt=0)
    hidden_size: PositiveInt = 64
    """Width of the two hidden layers of the actor and of the critic."""
    init_log_std: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""
    torch_threads: PositiveInt = 1
    """torch threads per cell: cells run side by side, one per core."""
    checkpoint_every: PositiveInt = 32768
    """Env steps between checkpoint boundaries of a run: every budget is a multiple of it, each train cell trains
    one such segment, and a killed or extended run continues from its last boundary. At a boundary every env is
    truncated and reseeded, so no simulator state crosses it (see docs/architecture.md, "Runs are prefixes"). 32768
    steps are a few minutes of ManiSkill CPU training, against ~7 s to build a cell's 16 scenes."""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @model_validator(mode="after")
    def _minibatches_divide(self) -> PPOConfig:
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"num_minibatches ({self.num_minibatches}) must divide num_envs * num_steps ({self.batch_size})")
        if self.checkpoint_every % self.batch_size:
            nearest = max(self.batch_size, self.checkpoint_every // self.batch_size * self.batch_size)
            raise _FieldError("ppo.checkpoint_every", f"{self.checkpoint_every} is not a multiple of the PPO batch "
                              f"num_envs * num_steps = {self.batch_size}; checkpoints are cut between PPO "
                              f"iterations: use e.g. {nearest}")
        return self


class EnvConfig(_Strict):
    max_episode_steps: PositiveInt | None = None
    """Episode length; the task's default when left out (50 for every task here)."""
    control_mode: str | None = None
    """ManiSkill controller (default pd_joint_delta_pos)."""
    reward_mode: str | None = None
    """ManiSkill reward (default normalized_dense)."""
    sim_backend: Literal["cpu"] | None = None
    """ManiSkill simulation: cpu, the only backend this worker drives (one CPU simulator per PPO slot, stepped in a
    loop); ManiSkill's GPU simulation batches envs inside one scene, which needs a different worker."""
    stepper: Literal["lean", "maniskill"] | None = None
    """What runs a ManiSkill control step: lean (pgsim's numpy path over the same SAPIEN scene; default where it
    covers the task and controller) or maniskill (its own env.step()). Not part of any cell id: the two are proven
    bit-identical in everything a cell stores (tests/test_lean_stepper.py), so it changes speed, never results."""

    @field_validator("sim_backend", mode="before")
    @classmethod
    def _cpu_only(cls, value: Any) -> Any:
        if value in ("auto", "gpu", "cuda", "physx_cuda"):
            raise ValueError(f"sim_backend {value!r} is not supported: pgsim's ManiSkill worker steps one CPU "
                             "simulator per PPO slot; use cpu (GPU cells can still run on a GPU node with "
                             "sim_backend cpu)")
        return value

    def resolve(self, task: TaskInfo) -> dict[str, Any]:
        """The env settings of one task: this config over the task's defaults, only keys the task knows."""
        return {key: getattr(self, key) if getattr(self, key) is not None else default
                for key, default in task.env_defaults().items()}

    def stepper_for(self, task: str) -> str | None:
        """What steps a ManiSkill task's control steps (None for the toy and gym tasks): this config's stepper, or
        lean where it covers the task and controller and ManiSkill's env.step() elsewhere."""
        info = task_info(task)
        if info is None or info.kind != "maniskill":
            return None
        return self.stepper or default_stepper(task, self.resolve(info).get("control_mode"))


class ResolvedEnv(_Strict):
    """A task's env settings as a cell identity holds them (EnvConfig.resolve()), typed for the workers; the toy and
    gym tasks know only the episode length."""

    max_episode_steps: PositiveInt
    control_mode: str | None = None
    reward_mode: str | None = None
    sim_backend: Literal["cpu"] | None = None


class KindResources(_Strict):
    """What one kind of cell (train or replay) asks the scheduler for; unset fields take the study-wide value."""

    num_cpus: float | None = Field(default=None, gt=0)
    """CPUs declared per cell of this kind."""
    num_gpus: float | None = Field(default=None, ge=0)
    """GPUs declared per cell of this kind (ManiSkill's GPU simulation; 0 on CPU clusters)."""
    memory_gb: float | None = Field(default=None, gt=0)
    """Memory reserved per cell of this kind, in GiB (Ray's `memory` resource); unset reserves nothing."""


CellKind = Literal["train", "replay", "audit", "noop"]
"""What a cell does: train a segment of a run, replay a checkpoint, fit and score an audit, or nothing (tests)."""
CELL_KINDS: tuple[CellKind, ...] = get_args(CellKind)


class Resources(_Strict):
    """Resources declared to Ray per cell, study-wide and per kind (`train:` / `replay:` override the top level).

    They change where and how many cells run at once, never their results, so they are not part of any cell id.
    """

    num_cpus: float = Field(default=1.0, gt=0)
    """CPUs declared per cell to the scheduler."""
    num_gpus: float = Field(default=0.0, ge=0)
    """GPUs declared per cell."""
    memory_gb: float | None = Field(default=None, gt=0)
    """Memory reserved per cell, in GiB; unset reserves nothing."""
    max_retries: int = Field(default=3, ge=0)
    """Times Ray reruns a cell whose worker process died (exceptions in cell code are not retried)."""
    train: KindResources = Field(default_factory=KindResources)
    replay: KindResources = Field(default_factory=KindResources)

    def for_kind(self, kind: str) -> ResourceRequest:
        """The request of one cell kind as the executors take it: this kind's own values over the study-wide ones."""
        own = getattr(self, kind) if kind in ("train", "replay") else KindResources()
        memory_gb = own.memory_gb if own.memory_gb is not None else self.memory_gb
        return ResourceRequest(num_cpus=own.num_cpus if own.num_cpus is not None else self.num_cpus,
                               num_gpus=own.num_gpus if own.num_gpus is not None else self.num_gpus,
                               memory=None if memory_gb is None else int(memory_gb * 2**30),
                               max_retries=self.max_retries)

    def by_kind(self) -> dict[CellKind, ResourceRequest]:
        """Every cell kind's request, keyed by kind (what `run_cells` takes)."""
        return {kind: self.for_kind(kind) for kind in CELL_KINDS}


class ResourceRequest(_Strict):
    """What one cell kind asks the scheduler for: CPUs, GPUs, memory in bytes (None: nothing reserved), and how
    many times a cell whose worker process died is rerun."""

    num_cpus: float = Field(gt=0)
    num_gpus: float = Field(default=0.0, ge=0)
    memory: int | None = Field(default=None, gt=0)
    max_retries: int = Field(default=3, ge=0)

    def describe(self) -> str:
        """e.g. `num_cpus=1, num_gpus=1, memory_gb=4` (the spec's own field names)."""
        parts = [f"num_cpus={self.num_cpus:g}"]
        if self.num_gpus:
            parts.append(f"num_gpus={self.num_gpus:g}")
        if self.memory:
            parts.append(f"memory_gb={self.memory / 2**30:g}")
        return ", ".join(parts)


_STUDY_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class StudySpec(_Strict):
    """A study: tasks x methods x seeds x budgets, each checkpoint replayed under every family."""

    study: str
    """Study name: letters, digits, '_', '-', '.'. It names the study's selection of cells in a store; it is in no
    cell id, so studies that ask for the same cells share them."""
    tasks: list[str]
    methods: list[str | MethodEntry]
    seeds: list[Annotated[int, Field(ge=0)]]
    budgets: list[PositiveInt]
    """Training budgets in environment steps, each a multiple of ppo.checkpoint_every; one run per (task, method,
    seed) is replayed at each."""
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    env: EnvConfig = Field(default_factory=EnvConfig)
    resources: Resources = Field(default_factory=Resources)
    audit: AuditConfig | None = None
    """Frozen visual audit of the replays (off unless given): frames embedded, scored against the manifold of
    successful nominal frames, checkpoints selected (Tables XVIII-XX)."""

    @field_validator("study")
    @classmethod
    def _study_name(cls, value: str) -> str:
        if not _STUDY_NAME.match(value):
            raise ValueError(f"expected letters, digits, '_', '-' or '.', got {value!r}")
        return value

    @field_validator("tasks")
    @classmethod
    def _known_tasks(cls, value: list[str]) -> list[str]:
        _non_empty_unique(value, "task")
        for task in value:
            if task_info(task) is None:
                raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}, "
                                 "maniskill:<id> for another ManiSkill task, or gym:<id> for a gymnasium env")
        return value

    @field_validator("methods")
    @classmethod
    def _methods(cls, value: list[str | MethodEntry]) -> list[str | MethodEntry]:
        if not value:
            raise ValueError("expected at least one method")
        for entry in value:
            if isinstance(entry, str) and entry in VISUAL_METHODS:
                raise ValueError(f"method {entry!r} needs a manifold: write {{method: {entry}, lambda: 0.05, "
                                 "manifold: {method: pg, budget: 131072}} with a method and budget of this study")
            if isinstance(entry, str) and entry in CUSTOM_METHODS:
                raise ValueError(f"method {entry!r} needs a name and a term: write {{method: {entry}, name: my-term, "
                                 "term: 'module:callable', lambda: 0.05}")
            if isinstance(entry, str) and entry not in METHODS:
                raise ValueError(f"unknown method {entry!r}; expected one of {', '.join(METHODS)}")
        return value

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, value: list[int]) -> list[int]:
        return _non_empty_unique(value, "seed")

    @field_validator("budgets")
    @classmethod
    def _budgets(cls, value: list[int]) -> list[int]:
        return sorted(_non_empty_unique(value, "budget"))

    def _check_stepper(self, task: str) -> None:
        if self.env.stepper != "lean":
            return
        control = self.env.resolve(known_task(task)).get("control_mode")
        if not lean_covers(task, control):
            raise _FieldError("env.stepper", f"the lean stepper does not cover {task} under {control or 'its own step'}"
                              f": it covers {', '.join(LEAN_TASKS)} under {', '.join(LEAN_CONTROL_MODES)}; set "
                              "env.stepper: maniskill, or leave it out (lean where covered, ManiSkill elsewhere)")

    @model_validator(mode="after")
    def _cross_checks(self) -> StudySpec:
        self._check_custom_terms()  # first: every later check resolves the methods, which imports the terms
        every = self.ppo.checkpoint_every
        for budget in self.budgets:
            if budget % every:
                lower = budget // every * every
                hint = f"{lower} or {lower + every}" if lower else f"{every}"
                raise _FieldError("budgets", f"budget {budget} is not a checkpoint boundary of the run: budgets "
                                  f"must be multiples of ppo.checkpoint_every = {every} (e.g. {hint}), or set "
                                  "ppo.checkpoint_every to a divisor of every budget")
        names = [m["name"] for m in self.resolved_methods()]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise _FieldError("methods",
                              f"method names repeat: {', '.join(repeated)}; give each entry a distinct 'name'")
        for task in self.tasks:
            self._check_stepper(task)
            if self.replay.trajectories and known_task(task).kind == "gym":
                raise _FieldError("replay.trajectories", f"trajectories are traced for the toy and ManiSkill tasks "
                                  f"only (their position is known); {task!r} is a gym task: set it to 0")
            if self.replay.trajectories > self.replay.episodes:
                raise _FieldError("replay.trajectories", f"{self.replay.trajectories} traced episodes but only "
                                  f"{self.replay.episodes} episodes per variant; at most replay.episodes")
            rendered = ("replay.frames" if self.replay.frames is not None else
                        "audit" if self.audit is not None else None)
            if rendered and known_task(task).kind == "gym":
                raise _FieldError(rendered, f"frames are rendered by the toy and ManiSkill tasks only; {task!r} is a "
                                  "gym task")
            supported = known_task(task).families
            for family in self.replay.families:
                if family not in supported:
                    raise _FieldError("replay.families", f"family {family!r} does not apply to task {task!r}; "
                                      f"it supports {', '.join(supported)}")
        self._check_audit()
        self._check_visual_methods()
        return self

    def _check_custom_terms(self) -> None:
        """Each custom term imports here and can be called as a term: one line naming its field otherwise."""
        for index, entry in enumerate(self.methods):
            if isinstance(entry, MethodEntry) and entry.term is not None:
                try:
                    term_identity(entry.term)
                except TermError as exc:
                    raise _FieldError(f"methods[{index}].term", str(exc)) from None

    def _check_audit(self) -> None:
        if self.audit is None:
            return
        if self.replay.frames is not None and self.replay.frames.size != self.audit.size:
            raise _FieldError("audit.size", f"{self.audit.size} differs from replay.frames.size "
                              f"{self.replay.frames.size}: a replay renders at one size; make them equal")
        if "nominal" not in self.replay.families:
            raise _FieldError("replay.families", "the audit's fit set is made of successful nominal rollouts: "
                              "add nominal to replay.families")
        names = [m["name"] for m in self.resolved_methods()]
        for field, listed in (("audit.fit_methods", self.audit.fit_methods),
                              ("audit.selection.pool", self.audit.selection.pool)):
            unknown = [name for name in listed or () if name not in names]
            if unknown:
                raise _FieldError(field, f"{', '.join(unknown)} not among the study's methods ({', '.join(names)})")

    def _check_visual_methods(self) -> None:
        """A visual method's manifold is fit by an audit cell of this study from one of its methods at one of its
        budgets, so all three must be there."""
        resolved = self.resolved_methods()
        plain = [m["name"] for m in resolved if "visual" not in m]
        for index, method in enumerate(resolved):
            if "visual" not in method:
                continue
            field, source = f"methods[{index}].manifold", method["visual"]["manifold"]
            if self.audit is None:
                raise _FieldError(field, f"method {method['name']!r} scores frames against a manifold the audit "
                                  "fits: add an audit: section (e.g. audit: {encoder: efficientnet_lite0})")
            if source["method"] not in plain:
                raise _FieldError(f"{field}.method", f"{source['method']!r} is not among the study's methods without "
                                  f"a visual cost ({', '.join(plain)})")
            if source["budget"] not in self.budgets:
                raise _FieldError(f"{field}.budget", f"{source['budget']} is not among the study's budgets "
                                  f"({', '.join(map(str, self.budgets))})")

    def resolved_methods(self) -> list[dict[str, Any]]:
        return [(MethodEntry(method=m) if isinstance(m, str) else m).resolve() for m in self.methods]


def _non_empty_unique(value: list[Any], what: str) -> list[Any]:
    if not value:
        raise ValueError(f"expected at least one {what}")
    repeated = sorted({v for v in value if value.count(v) > 1})
    if repeated:
        raise ValueError(f"duplicate {what}s: {', '.join(map(str, repeated))}")
    return value


_UNION_BRANCH_TYPES = {"string_type", "bool_type", "list_type", "dict_type", "model_type"}


def _field_path(loc: Any) -> str:
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        elif part in {"str", "MethodEntry", "list[str]", "dict[str,nullable[FamilyConfig]]", "FamilyConfig",
                      "bool", "DomainRandomization", "function-after[_method_or_cost(), MethodEntry]",
                      "list[Variant]", "nullable[FamilyConfig]"}:
            continue  # union branch names say nothing to a user
        else:
            path += ("." if path else "") + str(part).replace("lambda_", "lambda")
    return path or "(top level)"


def _describe(error: Mapping[str, Any], model_fields: dict[str, list[str]]) -> str:
    kind = error["type"]
    if kind == "extra_forbidden":
        parent = error["loc"][:-1]
        known = model_fields.get(_field_path(parent), [])
        return f"unknown key {error['loc'][-1]!r}" + (f"; expected one of {', '.join(known)}" if known else "")
    if kind == "missing":
        return "required field is missing"
    message: str = error["msg"]
    message = message.removeprefix("Value error, ").removeprefix("Assertion failed, ")
    if kind.endswith("_type") or kind.endswith("_parsing") or kind in {"greater_than", "greater_than_equal",
                                                                          "less_than_equal", "finite_number"}:
        message = f"{message[0].lower()}{message[1:]}, got {error.get('input')!r}"
    return message


def _model_fields() -> dict[str, list[str]]:
    """Keys allowed at each level, so an unknown key can list what would have been accepted."""
    def keys(model: type[BaseModel]) -> list[str]:
        return [info.alias or name for name, info in model.model_fields.items()]
    return {"(top level)": keys(StudySpec), "replay": keys(ReplayConfig), "ppo": keys(PPOConfig),
            "env": keys(EnvConfig), "resources": keys(Resources), "resources.train": keys(KindResources),
            "resources.replay": keys(KindResources)}


def parse_spec(data: Any, source: str = "<spec>") -> StudySpec:
    """Validate a mapping (a parsed YAML document) into a StudySpec; raise SpecError naming `source`."""
    if not isinstance(data, dict):
        raise SpecError([f"{source}: (top level): expected a mapping of study fields, got {type(data).__name__}"])
    _reject_non_finite(data, source, "")
    try:
        spec = StudySpec.model_validate(data)
    except ValidationError as exc:
        fields = _model_fields()
        errors = exc.errors()
        paths = [_field_path(error["loc"]) for error in errors]
        lines = []
        for index, (error, path) in enumerate(zip(errors, paths)):
            if error["type"] in _UNION_BRANCH_TYPES and any(
                    other_index != index and other.startswith(path) and errors[other_index]["type"]
                    not in _UNION_BRANCH_TYPES for other_index, other in enumerate(paths)):
                continue  # the union's other branch explains the problem better, one level deeper
            ctx_error = (error.get("ctx") or {}).get("error")
            if isinstance(ctx_error, _FieldError):
                lines.append(f"{source}: {ctx_error.field}: {ctx_error}")
            else:
                lines.append(f"{source}: {path}: {_describe(error, fields)}")
        raise SpecError(list(dict.fromkeys(lines))) from None
    try:
        spec.replay.resolved_families()
        spec.resolved_methods()
    except ValueError as exc:
        raise SpecError([f"{source}: methods: {exc}"]) from None
    return spec


def _reject_non_finite(node: Any, source: str, path: str) -> None:
    if isinstance(node, float) and not math.isfinite(node):
        raise SpecError([f"{source}: {path or '(top level)'}: expected a finite number, got {node}"])
    if isinstance(node, dict):
        for key, value in node.items():
            _reject_non_finite(value, source, f"{path}.{key}" if path else str(key))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            _reject_non_finite(value, source, f"{path}[{index}]")


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a YAML study spec; every problem is a SpecError line naming the file."""
    return parse_spec_text(read_source(path, "spec"), str(path))


def parse_spec_text(text: str, source: str) -> StudySpec:
    return parse_spec(yaml_document(text, source), source)


def with_resource_overrides(spec: StudySpec, overrides: list[str]) -> StudySpec:
    """The spec with command-line resource settings applied over `resources:`, each `FIELD=VALUE` or
    `KIND.FIELD=VALUE` (e.g. `train.num_gpus=1`, `max_retries=5`); a bad one raises SpecError naming it."""
    if not overrides:
        return spec
    data = spec.resources.model_dump()
    for override in overrides:
        key, equals, value = override.partition("=")
        path = key.strip().split(".")
        if not equals or not all(path) or len(path) > 2:
            raise SpecError([f"--resource {override!r}: expected FIELD=VALUE or KIND.FIELD=VALUE, e.g. "
                             "train.num_gpus=1 or replay.memory_gb=2"])
        try:
            parsed = yaml.safe_load(value)
        except yaml.YAMLError:
            parsed = value
        target = data
        if len(path) == 2:
            if path[0] not in ("train", "replay"):
                raise SpecError([f"--resource {override!r}: unknown cell kind {path[0]!r}; expected train or replay"])
            target = data[path[0]]
        target[path[-1]] = parsed
    try:
        resources = Resources.model_validate(data)
    except ValidationError as exc:
        fields = _model_fields()
        located = [{**error, "loc": ("resources", *error["loc"])} for error in exc.errors()]
        raise SpecError([f"--resource: {_field_path(error['loc'])}: {_describe(error, fields)}"
                         for error in located]) from None
    return spec.model_copy(update={"resources": resources})
