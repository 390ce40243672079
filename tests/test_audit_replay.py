"""Audited replays: the frames a replay renders for the audit, the embeddings rows it writes, the PNG frames it
saves, and the clip weights it refuses; end to end through `pgsim run` on the toy."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import read_part, write_spec

from pgsim.schema.cell_models import CellPayload
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec, parse_spec
from pgsim.workers.audit.encoders import EncoderError
from pgsim.workers.replay import replay_checkpoint
from pgsim.workers.train import Agent

pytestmark = [pytest.mark.cluster, pytest.mark.slow]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]
HORIZON = 50  # the toy's episode length


def toy_spec(audit: dict, frames: dict | None = None):
    replay = {"families": ["nominal", "action_shift"], "episodes": 3, **({"frames": frames} if frames else {})}
    return parse_spec({"study": "audited", "tasks": ["PointMass1D-v0"], "methods": ["pg"], "seeds": [0],
                       "budgets": [256], "ppo": {"num_envs": 4, "num_steps": 32, "checkpoint_every": 256},
                       "replay": replay, "audit": audit})


def replay_payloads(spec) -> dict[str, CellPayload]:
    return {cell.identity["family"]: cell.payload() for cell in expand_cells(spec) if cell.kind == "replay"}


def untrained_agent() -> Agent:
    import torch

    torch.manual_seed(0)  # untrained weights: the mean action is small, the mass moves a little
    return Agent(3, 1).eval()


def replay(agent, payload) -> tuple[list, list, list]:
    frames, embeddings = [], []
    rows = replay_checkpoint(agent, payload, frame_rows=frames, embedding_rows=embeddings)
    return rows, frames, embeddings


def test_audited_replay_embeds_its_frames_and_saves_the_planned_pngs():
    spec = toy_spec({"encoder": "frame_diff", "size": 32, "every": 10, "saved_episodes": 1,
                     "families": ["nominal", "action_shift"]}, frames={"size": 32, "every": 25})
    payloads, agent = replay_payloads(spec), untrained_agent()
    rows, frames, embeddings = replay(agent, payloads["nominal"])
    # rendering and embedding leave the episodes as they are: the same cell without the audit gives the same rows
    nominal = payloads["nominal"]
    plain = nominal.model_copy(update={"identity": nominal.identity.model_copy(update={"audit": None})})
    assert rows == [{**row, "wall_s": mine["wall_s"]} for row, mine in zip(replay(agent, plain)[0], rows)]

    steps = list(range(10, HORIZON + 1, 10))
    assert [(row["episode"], row["step"]) for row in embeddings] == [(e, s) for e in range(3) for s in steps]
    assert {row["encoder"] for row in embeddings} == {"frame_diff"}
    assert {len(row["vector"]) for row in embeddings} == {256}
    assert all(row["family"] == "nominal" and row["variant"] == "nominal" for row in embeddings)
    # the first nominal episode is saved at the audit's steps and replay.frames' steps, the others at replay.frames'
    assert [(row["episode"], row["step"]) for row in frames] == (
        [(0, step) for step in (10, 20, 25, 30, 40, 50)] + [(1, 25), (1, 50), (2, 25), (2, 50)])

    again = replay(agent, payloads["nominal"])
    assert again[1] == frames and again[2] == embeddings  # bit-identical: what a cell id promises

    shifted_rows, shifted_frames, shifted_embeddings = replay(agent, payloads["action_shift"])
    assert Counter(row["variant"] for row in shifted_embeddings) == {row["variant"]: 3 * 5 for row in shifted_rows}
    assert {row["step"] for row in shifted_frames} == {25, 50}  # no saved audit frames off nominal


def test_clip_weights_must_be_the_file_the_id_was_made_with(tmp_path):
    weights = tmp_path / "clip weights.pt"
    weights.write_bytes(b"the bytes the cell ids were made with")
    payload = replay_payloads(toy_spec({"encoder": "clip", "clip_checkpoint": str(weights), "size": 32}))["nominal"]
    assert payload.locations == {"clip_checkpoint": str(weights)}
    weights.write_bytes(b"other bytes at the same path")
    with pytest.raises(EncoderError) as changed:
        replay(untrained_agent(), payload)
    message = str(changed.value)
    assert "\n" not in message and str(weights) in message and "sha256" in message
    assert payload.identity.audit.weights["clip"].split(":")[1] in message
    weights.unlink()
    with pytest.raises(EncoderError, match="is not on this machine"):
        replay(untrained_agent(), payload)


def test_toy_study_with_two_encoders_through_pgsim_run(tmp_path):
    """frame_diff scores, efficientnet_lite0 is compared: both embed the same 64 x 64 frames of every nominal
    episode (steps 10, ..., 50), and each has its audit cell."""
    spec_path = write_spec(tmp_path, study="two-encoders", methods="[pg]", seeds="[0]", budgets="[512]",
                           extra="audit: {encoder: frame_diff, compare: [efficientnet_lite0], size: 64}\n")
    store = tmp_path / "store"
    out = subprocess.run(PGSIM + ["run", str(spec_path), "--store", str(store), "--executor", "inprocess",
                                  "--no-progress"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, (out.stdout, out.stderr)
    assert "two-encoders: 5 cells — 0 already done, 0 recovered from the store, 5 ran" in out.stdout, out.stdout
    spec = load_spec(spec_path)
    episodes, frames_per_episode = spec.replay.episodes, HORIZON // spec.audit.every

    (part,) = Path(store, "embeddings").rglob("*.parquet")
    assert "family=nominal" in str(part)  # the audit's default families: nominal only
    embeddings = read_part(part).to_pylist()
    assert len(embeddings) == episodes * frames_per_episode * 2
    assert Counter((row["encoder"], len(row["vector"])) for row in embeddings) == {
        ("frame_diff", 256): episodes * frames_per_episode, ("efficientnet_lite0", 1280): episodes * frames_per_episode}
    assert all(np.isfinite(row["vector"]).all() for row in embeddings)
    (frames,) = Path(store, "frames").rglob("*.parquet")
    assert sorted(row["step"] for row in read_part(frames).to_pylist()) == [10, 20, 30, 40, 50]  # 1 saved episode
    costs = [row for file in Path(store, "visual_costs").rglob("*.parquet") for row in read_part(file).to_pylist()]
    assert Counter(row["encoder"] for row in costs) == {"frame_diff": episodes, "efficientnet_lite0": episodes}
    assert {row["frames"] for row in costs} == {frames_per_episode}
