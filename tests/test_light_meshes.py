"""The audit's light Panda meshes (workers/envs/light_meshes.py): the committed files are what the registry's
digest names and copies of the installed ManiSkill's meshes; a PushCube frame drawn with them is the full meshes'
picture to well under a grey level on average; a cell id naming other light meshes stops the render."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from pgsim.schema.cell_models import Manifest
from pgsim.schema.registry import LIGHT_MESH_DIGEST, mesh_identity
from pgsim.workers.envs.light_meshes import LIGHT_MESH_DIR, MANIFEST, SOURCE_DIR, light_mesh_digest, wants_light_meshes

pytestmark = [pytest.mark.sim]


def test_committed_light_meshes_are_the_registry_digest_and_copies_of_the_installed_meshes():
    import mani_skill

    assert light_mesh_digest() == LIGHT_MESH_DIGEST  # regenerated files need the new digest in schema/registry.py
    manifest = json.loads((LIGHT_MESH_DIR / MANIFEST).read_text())
    source = Path(mani_skill.__file__).parent / SOURCE_DIR
    assert sorted(manifest["files"]) == sorted(path.name for path in source.glob("*.glb"))
    for name, entry in manifest["files"].items():
        assert hashlib.sha256((source / name).read_bytes()).hexdigest() == entry["source_sha256"], name
        assert hashlib.sha256((LIGHT_MESH_DIR / name).read_bytes()).hexdigest() == entry["sha256"], name
        assert entry["light_faces"] <= 0.15 * entry["faces"] or entry["faces"] < 1000, (name, entry)
    assert sum(entry["faces"] for entry in manifest["files"].values()) > 100_000


def test_light_meshes_draw_the_same_pushcube_frame(tmp_path):
    from pgsim.workers.envs import make_env

    settings = {"max_episode_steps": 50, "control_mode": "pd_joint_delta_pos"}
    frames = {}
    for meshes in ("full", mesh_identity("light")):
        env = make_env("PushCube-v1", settings, num_envs=2, autoreset=False, render_size=128, render_meshes=meshes)
        env.reset(np.array([7, 8]))
        rng = np.random.default_rng(0)
        for _ in range(5):  # the arm moves away from its rest pose, so every link is drawn somewhere else
            env.step(rng.uniform(-1, 1, (2, env.act_dim)))
        frames[meshes.partition(":")[0]] = env.render_frames().astype(np.int16)
        if meshes != "full":
            lit = env._lit_scenes
            env.render_frames()  # a second frame does not swap again
            assert env._lit_scenes == lit and all(scene is not None for scene in lit)
    difference = np.abs(frames["full"] - frames["light"])
    assert difference.any()  # the light meshes were drawn ...
    assert difference.mean() < 1.5, difference.mean()  # ... and are the same picture: under 1.5 of 255 on average
    assert (difference.max(axis=-1) > 32).mean() < 0.02  # a few edge pixels at most


def test_a_cell_naming_other_light_meshes_stops():
    assert wants_light_meshes(mesh_identity("light")) and not wants_light_meshes("full")
    assert not wants_light_meshes(None)  # ids from before the setting drew with the full meshes
    with pytest.raises(ValueError, match="names light meshes 000000000000, but this pgsim's .* are "):
        wants_light_meshes("light:000000000000")


def test_audited_pushcube_replay_embeds_light_mesh_frames(tmp_path):
    """A PushCube nominal replay audited as a spec asks (the default light meshes, efficientnet_lite0 at 128 px,
    every 25 steps): one 1280-d embedding per episode and audited step, the first episode's frames saved as PNG,
    and the id names the light meshes. A replay whose id names other light meshes stops before any episode."""

    import torch

    from pgsim.schema.cells import expand_cells
    from pgsim.schema.spec import parse_spec
    from pgsim.store.files import Store
    from pgsim.workers.replay import replay_checkpoint
    from pgsim.workers.run import CellError, describe_failure, run_cell
    from pgsim.workers.train import Agent, checkpoint_bytes

    spec = parse_spec({"study": "audited-pushcube", "tasks": ["PushCube-v1"], "methods": ["vanilla"], "seeds": [0],
                       "budgets": [1024], "ppo": {"checkpoint_every": 1024},
                       "replay": {"families": ["nominal"], "episodes": 2}, "audit": {"every": 25}})
    payload = next(cell for cell in expand_cells(spec) if cell.kind == "replay").payload()
    assert payload.identity.audit.meshes == mesh_identity("light") == f"light:{LIGHT_MESH_DIGEST}"
    torch.manual_seed(0)
    agent = Agent(payload_dims(payload)[0], payload_dims(payload)[1]).eval()
    frames, embeddings = [], []
    rows = replay_checkpoint(agent, payload, frame_rows=frames, embedding_rows=embeddings)
    assert len(rows) == 2
    assert sorted((row["episode"], row["step"]) for row in embeddings) == [(0, 25), (0, 50), (1, 25), (1, 50)]
    assert {row["encoder"] for row in embeddings} == {"efficientnet_lite0"}
    assert all(len(row["vector"]) == 1280 and np.isfinite(row["vector"]).all() for row in embeddings)
    assert sorted(row["step"] for row in frames) == [25, 50] and all(row["episode"] == 0 for row in frames)
    # a replay cell whose id names other light meshes fails in one line, before any episode is written
    stale = payload.model_copy(update={"identity": payload.identity.model_copy(update={
        "audit": payload.identity.audit.model_copy(update={"meshes": "light:000000000000"})})})
    store = Store(str(tmp_path / "store"))
    dims = payload_dims(payload)
    digest = store.put_artifact(checkpoint_bytes(agent, {"obs_dim": dims[0], "act_dim": dims[1], "hidden_size": 64}))
    train_cell_id = payload.identity.train_cell_id
    with pytest.raises(CellError) as refused:
        trained = Manifest(cell_id=train_cell_id, kind="train", checkpoints={"1024": digest})
        run_cell(stale, store.paths.root, {train_cell_id: trained})
    message = str(refused.value)
    assert message.startswith(f"replay cell {payload.cell_id}: this cell's id names light meshes 000000000000, "
                              f"but this pgsim's ") and "\n" not in message
    assert describe_failure(refused.value) == message  # what the ledger records: the line, no traceback
    assert not store.table_parts("episodes")


def payload_dims(payload) -> tuple[int, int]:
    """(observation, action) sizes of the payload's task, from a one-slot env that does not render."""
    from pgsim.workers.envs import make_env

    env = make_env(payload.train.task, payload.train.env, num_envs=1, autoreset=False)
    return env.obs_dim, env.act_dim
