"""The `audit:` section of a study spec: which frozen encoder embeds which replays' frames, how the manifold is fit,
and how checkpoints are selected from the costs (paper Sec. III, "The visual audit, defined precisely")."""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from pgsim.errors import SpecError
from pgsim.schema.base import FieldError, NonNegativeInt, PositiveInt, Strict
from pgsim.schema.registry import ACTION_FAMILIES, CLIP_CHECKPOINT_VARIABLE, ENCODERS, FAMILIES

CLIP_HOW = (f"save open_clip ViT-B-32 weights (OpenAI's need the -quickgelu variant, loaded the same way) to a file "
            f"and name it in audit.clip_checkpoint or ${CLIP_CHECKPOINT_VARIABLE}")


class SelectionConfig(Strict):
    """Checkpoint selection from the audit (Tables XVIII-XIX): which methods are candidates, and the combined
    selector's weight."""

    pool: list[str] | None = None
    """Method names a selector may pick (None: every method of the study)."""
    alpha: float = Field(default=0.05, ge=0)
    """Combined selector: source success (0-1) minus alpha x the within-task min-max normalized visual cost."""


class AuditConfig(Strict):
    """Render frames of replayed episodes, embed them with frozen encoders, and score each episode by its distance
    to the manifold of successful nominal frames."""

    encoder: str = "efficientnet_lite0"
    """The encoder whose cost fills episodes.visual_cost: clip, efficientnet_lite0 or frame_diff."""
    compare: list[str] = Field(default_factory=list)
    """Further encoders embedded from the same frames and scored the same way (the scorer ablation, Table XX)."""
    clip_checkpoint: str | None = None
    """Local file of open_clip ViT-B-32 weights (a state dict); else $PGSIM_CLIP_CHECKPOINT. Needed for clip only."""
    clip_model: Literal["ViT-B-32", "ViT-B-32-quickgelu"] = "ViT-B-32"
    """open_clip architecture of the checkpoint: OpenAI's released weights were trained with QuickGELU."""
    size: PositiveInt = 128
    """Rendered frame width and height in pixels."""
    every: PositiveInt = 10
    """Embed the frame after every this many steps (and the reset frame, which frame_diff differences against)."""
    families: list[str] = Field(default_factory=lambda: ["nominal"])
    """Replay families whose episodes are rendered and scored; nominal always (it holds the fit set)."""
    k: PositiveInt = 5
    """Nearest fit points averaged into a frame's distance."""
    fit_success: Literal["success_once", "stable_success"] = "success_once"
    """Which nominal episodes count as successful for the fit set: the source criterion (the paper's), or the goal
    held over the final steps (excludes transient goal entries, e.g. the toy's high-impulse exploit)."""
    fit_methods: list[str] | None = None
    """Methods whose checkpoints' successful nominal episodes form the fit set (None: every method)."""
    saved_episodes: NonNegativeInt = 1
    """Nominal episodes per checkpoint whose frames are also saved as PNG (Fig. 13), at the audit's size/stride."""
    batch: PositiveInt = 32
    """Frames per encoder forward pass."""
    meshes: Literal["light", "full"] = "light"
    """Robot meshes the frames are drawn with: light = the Panda's visual meshes with a tenth of the triangles
    (the same picture at 128 px, about a third of the CPU renderer's cost), full = ManiSkill's own."""
    selection: SelectionConfig = Field(default_factory=SelectionConfig)

    @field_validator("encoder")
    @classmethod
    def _known_encoder(cls, value: str) -> str:
        return _check_encoder(value)

    @field_validator("compare")
    @classmethod
    def _known_encoders(cls, value: list[str]) -> list[str]:
        for name in value:
            _check_encoder(name)
        if len(set(value)) != len(value):
            raise ValueError(f"encoders repeat: {value}")
        return value

    @field_validator("families")
    @classmethod
    def _known_families(cls, value: list[str]) -> list[str]:
        for name in value:
            if name not in FAMILIES:
                raise ValueError(f"unknown family {name!r}; expected one of {', '.join(FAMILIES)}")
        if "nominal" not in value:
            raise ValueError("must include nominal: the fit set is made of successful nominal rollouts")
        if len(set(value)) != len(value):
            raise ValueError(f"families repeat: {value}")
        return value

    @model_validator(mode="after")
    def _clip_weights_present(self) -> AuditConfig:
        if self.encoder in self.compare:
            raise FieldError("audit.compare", f"{self.encoder!r} is already audit.encoder; list only the others")
        if "clip" in self.encoders:
            path = self.clip_path()
            if path is None:
                raise FieldError("audit.clip_checkpoint", f"the clip encoder needs its weights: {CLIP_HOW}")
            if not Path(path).is_file():
                source = ("audit.clip_checkpoint" if self.clip_checkpoint is not None
                          else f"${CLIP_CHECKPOINT_VARIABLE}")
                raise FieldError("audit.clip_checkpoint", f"no file at {path} (from {source}); {CLIP_HOW}")
        return self

    @property
    def encoders(self) -> list[str]:
        """Every encoder a replay embeds with, the primary first."""
        return [self.encoder, *self.compare]

    def clip_path(self) -> str | None:
        return self.clip_checkpoint or os.environ.get(CLIP_CHECKPOINT_VARIABLE) or None

    def weights(self) -> dict[str, str | None]:
        """Per encoder, "architecture:sha256" of its weights file when a user supplies one (clip), else None (the
        other encoders' weights are pinned by the package versions): part of the replay and audit identities."""
        return {name: (f"{self.clip_model}:{file_sha256(self._clip_file())}" if name == "clip" else None)
                for name in self.encoders}

    def _clip_file(self) -> str:
        path = self.clip_path()
        if path is None:  # the validator asks for one first
            raise SpecError(f"audit.clip_checkpoint: the clip encoder needs a weights file (or "
                            f"${CLIP_CHECKPOINT_VARIABLE})")
        return path

    def audited_families(self, replay_families: list[str]) -> list[str]:
        return [family for family in replay_families if family in self.families]


@lru_cache(maxsize=8)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def file_sha256(path: str) -> str:
    stat = os.stat(path)
    return _sha256_cached(os.path.abspath(path), stat.st_size, stat.st_mtime_ns)


def _check_encoder(name: str) -> str:
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r}; expected one of {', '.join(ENCODERS)}")
    return name


__all__ = ["AuditConfig", "SelectionConfig", "ACTION_FAMILIES", "CLIP_HOW", "file_sha256"]
