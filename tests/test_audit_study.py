"""The audit cell and its views: on a store filled with real-schema replay parts and manifests (costs compared with
the manifold computed by hand from the same points), and end to end through `pgsim run` on the toy."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import tiny_spec

from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import Cell, cell_id_of
from pgsim.schema.tables import EPISODES
from pgsim.schema.views import visual_cost_view_sql
from pgsim.store.duck import connect
from pgsim.store.files import Store
from pgsim.workers.audit.manifold import Manifold
from pgsim.workers.run import CellError, run_cell

pytestmark = [pytest.mark.cluster]

TASK, BUDGET = "PointMass1D-v0", 512


def write_replay(store: Store, replay_id: str, method: str, seed: int, family: str, successes: list[bool],
                 vectors: dict[int, list[list[float]]], encoder: str = "frame_diff") -> None:
    """One replay cell's committed output: an episodes part (variant = family), an embeddings part (episode ->
    its frames' vectors, steps 10, 20, ...) and the manifest listing both."""
    base = {field.name: None for field in EPISODES}
    episodes = [{**base, "cell_id": replay_id, "train_cell_id": f"t-{method}-{seed}", "run_id": f"r-{method}-{seed}",
                 "task": TASK, "method": method, "seed": seed, "budget": BUDGET, "family": family,
                 "variant": family, "episode": index, "success_once": won, "stable_success": won}
                for index, won in enumerate(successes)]
    embeddings = [{"cell_id": replay_id, "task": TASK, "method": method, "seed": seed, "budget": BUDGET,
                   "family": family, "variant": family, "episode": episode, "step": 10 * (frame + 1),
                   "encoder": encoder, "vector": vector}
                  for episode, frames in vectors.items() for frame, vector in enumerate(frames)]
    parts = [store.write_part("episodes", episodes, replay_id)]
    if embeddings:
        parts.append(store.write_part("embeddings", embeddings[::-1], replay_id))  # any stored order
    store.write_manifest(Manifest(cell_id=replay_id, kind="replay", parts=parts))


def audit_cell(fit: list[str], scored: list[str], k: int = 2, encoder: str = "frame_diff") -> Cell:
    identity = {"kind": "audit", "task": TASK, "budget": BUDGET, "encoder": encoder, "weights": None, "k": k,
                "fit_success": "stable_success", "fit": sorted(fit), "scored": sorted(scored), "version": 0}
    return Cell(cell_id_of(identity), "audit", identity, tuple(sorted(scored)))


AUDIT_SPEC = "study: {study}\naudit:\n  encoder: frame_diff\n"


@pytest.fixture
def hand_store(tmp_path):
    """Fit replay 'fit' (pg seed 0): episodes 0 and 1 succeed (2 frames each), episode 2 fails. Replay 'other'
    (vanilla, not a fit method): one success, one failure; and an action_shift replay of the fit checkpoint."""
    store = Store(str(tmp_path / "store"))
    write_replay(store, "fit", "pg", 0, "nominal", [True, True, False],
                 {0: [[0.0, 0.0], [0.0, 1.0]], 1: [[2.0, 0.0], [2.0, 1.0]], 2: [[9.0, 9.0], [8.0, 9.0]]})
    write_replay(store, "other", "vanilla", 0, "nominal", [True, False], {0: [[1.0, 0.5]], 1: [[0.0, 0.5]]})
    write_replay(store, "shift", "pg", 0, "action_shift", [False], {0: [[5.0, 5.0], [0.0, 0.0]]})
    return store


def run_audit_cell(store: Store, cell: Cell) -> dict:
    manifest = run_cell(cell.payload(), store.paths.root, {dep: store.read_manifest(dep) for dep in cell.deps})
    store.add_study_cells("s", [cell, *(Cell(dep, "replay", {}) for dep in cell.deps)])
    store.write_bytes(store.paths.study_spec("s"), AUDIT_SPEC.format(study="s").encode())
    return manifest


def test_audit_cell_scores_every_episode_against_the_fit_manifold(hand_store):
    cell = audit_cell(fit=["fit"], scored=["fit", "other", "shift"])
    manifest = run_audit_cell(hand_store, cell)
    # the fit set is the square of the manifold tests: fit episodes 0 and 1
    square = np.array([[0.0, 0.0], [0.0, 1.0], [2.0, 0.0], [2.0, 1.0]], dtype=np.float32)  # as stored
    expected = Manifold.fit(square, np.array([0, 0, 1, 1]), k=2)
    assert manifest.manifold is not None and "notes" not in manifest.as_dict()
    stored = Manifold.from_bytes(hand_store.get_artifact(manifest.manifold))
    assert stored.to_bytes() == expected.to_bytes()
    assert (manifest.fit_episodes, manifest.fit_frames) == (2, 4)

    con = connect(hand_store, study="s")
    costs = con.execute("SELECT replay_cell_id, family, variant, episode, method, frames, in_fit, visual_cost, "
                        "encoder FROM visual_costs ORDER BY replay_cell_id, variant, episode").fetchall()
    frame_cost = expected.frame_costs
    fit_own = frame_cost(square, np.array([0, 0, 1, 1]))  # leave-one-episode-out for the fit episodes' own frames
    assert [row[:7] for row in costs] == [
        ("fit", "nominal", "nominal", 0, "pg", 2, True), ("fit", "nominal", "nominal", 1, "pg", 2, True),
        ("fit", "nominal", "nominal", 2, "pg", 2, False), ("other", "nominal", "nominal", 0, "vanilla", 1, False),
        ("other", "nominal", "nominal", 1, "vanilla", 1, False),
        ("shift", "action_shift", "action_shift", 0, "pg", 2, False)]
    expected_costs = [fit_own[:2].mean(), fit_own[2:].mean(), frame_cost(np.array([[9.0, 9.0], [8.0, 9.0]])).mean(),
                      frame_cost(np.array([[1.0, 0.5]]))[0], frame_cost(np.array([[0.0, 0.5]]))[0],
                      frame_cost(np.array([[5.0, 5.0], [0.0, 0.0]])).mean()]
    np.testing.assert_allclose([row[7] for row in costs], expected_costs, rtol=1e-12)
    assert fit_own[:2].mean() == pytest.approx(1.0)  # every square corner is at the fit set's mean LOO distance
    assert costs[3][7] == pytest.approx(np.sqrt(2) / (1 + np.sqrt(2)))  # the square's centre, by hand
    assert {row[8] for row in costs} == {"frame_diff"}

    manifolds = con.execute("SELECT train_cell_id, method, seed, fit_episodes, fit_frames, k, fit_success, "
                            "distance_mean FROM manifolds").fetchall()
    assert manifolds == [("t-pg-0", "pg", 0, 2, 4, 2, "stable_success", pytest.approx(1 + np.sqrt(2)))]
    # episodes.visual_cost is the primary encoder's cost of the same episode
    joined = con.execute("SELECT e.cell_id, e.variant, e.episode, e.visual_cost, v.visual_cost FROM episodes e "
                         "JOIN visual_costs v ON e.cell_id = v.replay_cell_id AND e.variant = v.variant "
                         "AND e.episode = v.episode").fetchall()
    assert len(joined) == 6 and all(row[3] == row[4] for row in joined)
    assert con.execute("SELECT count(*), count(visual_cost) FROM episodes").fetchone() == (6, 6)


def test_no_fit_episode_means_no_manifold_and_null_costs(hand_store):
    cell = audit_cell(fit=["other"], scored=["fit", "other"], encoder="frame_diff")
    write_replay(hand_store, "other", "vanilla", 0, "nominal", [False, False], {0: [[1.0, 0.5]], 1: [[0.0, 0.5]]})
    manifest = run_audit_cell(hand_store, cell)
    assert manifest.manifold is None
    assert manifest.notes == [f"no manifold for {TASK} at {BUDGET} steps (frame_diff): the fit set is empty (no "
                                 "stable_success nominal episode with frames among 1 fit replays), so every "
                                 "visual_cost is null"]
    con = connect(hand_store, study="s")
    assert con.execute("SELECT count(*), count(visual_cost), count(*) FILTER (WHERE in_fit) "
                       "FROM visual_costs").fetchone() == (5, 0, 0)
    assert con.execute("SELECT count(*) FROM manifolds").fetchone() == (0,)
    assert con.execute("SELECT count(*), count(visual_cost) FROM episodes").fetchone() == (5, 0)


def test_one_fit_episode_is_noted_and_the_checkpoint_still_named(hand_store):
    write_replay(hand_store, "one", "pg", 1, "nominal", [True], {0: [[0.0, 0.0], [1.0, 1.0]]})
    manifest = run_audit_cell(hand_store, audit_cell(fit=["one"], scored=["one", "other"]))
    assert manifest.manifold is None and "1 episode(s)" in manifest.notes[0]
    con = connect(hand_store, study="s")
    assert con.execute("SELECT train_cell_id, fit_episodes, fit_frames, distance_mean FROM manifolds").fetchall() == [
        ("t-pg-1", 1, 2, None)]


def test_a_replay_without_this_encoders_embeddings_is_one_line(hand_store):
    cell = audit_cell(fit=["fit"], scored=["fit"], encoder="efficientnet_lite0")
    with pytest.raises(CellError, match=r"replay cell fit committed no efficientnet_lite0 embeddings") as caught:
        run_cell(cell.payload(), hand_store.paths.root, {"fit": hand_store.read_manifest("fit")})
    assert "\n" not in str(caught.value)
    write_replay(hand_store, "bare", "pg", 2, "nominal", [True], {})
    cell = audit_cell(fit=["bare"], scored=["bare"])
    with pytest.raises(CellError, match="replay cell bare committed no embeddings part"):
        run_cell(cell.payload(), hand_store.paths.root, {})


def test_views_with_no_study_use_each_studys_primary_encoder(hand_store):
    """Two studies over the same replays: 's' audits with frame_diff, 'b' has no audit section, so with no study
    selected s's episodes carry costs and b's (the same replay rows) stay null; the shift replay is in neither."""
    run_audit_cell(hand_store, audit_cell(fit=["fit"], scored=["fit", "other"]))  # recorded as study 's'
    hand_store.add_study_cells("b", [Cell("fit", "replay", {}), Cell("other", "replay", {})])
    hand_store.write_bytes(hand_store.paths.study_spec("b"), b"study: b\n")
    con = connect(hand_store)
    assert con.execute("SELECT study, count(*), count(visual_cost) FROM episodes GROUP BY ALL ORDER BY ALL"
                       ).fetchall() == [("b", 5, 0), ("s", 5, 5), (None, 1, 0)]
    assert con.execute("SELECT typeof(vector) FROM embeddings LIMIT 1").fetchone() == ("FLOAT[]",)
    assert connect(hand_store, study="b").execute("SELECT count(visual_cost) FROM episodes").fetchone() == (0,)


def test_visual_cost_view_sql_exactly():
    assert visual_cost_view_sql("episodes", "_e", ["study", "cell_id", "visual_cost", "wall_s"],
                                {"it's": "clip", "a": "frame_diff"}) == (
        'CREATE OR REPLACE VIEW episodes AS SELECT e."study", e."cell_id", a."visual_cost" AS "visual_cost", '
        'e."wall_s" FROM _e AS e LEFT JOIN (SELECT c."study", c."replay_cell_id", c."variant", c."episode", '
        'c."visual_cost" FROM (SELECT c.*, count(*) OVER (PARTITION BY c."study", c."cell_id") AS "scored" FROM '
        "visual_costs AS c JOIN (VALUES ('a', 'frame_diff'), ('it''s', 'clip')) AS p(\"study\", \"encoder\") ON "
        'c."study" = p."study" AND c."encoder" = p."encoder") AS c QUALIFY row_number() OVER (PARTITION BY '
        'c."study", c."replay_cell_id", c."variant", c."episode" ORDER BY c."scored" DESC, c."cell_id") = 1) AS a '
        'ON e."study" = a."study" AND e."cell_id" = a."replay_cell_id" AND e."variant" = a."variant" AND '
        'e."episode" = a."episode"')


def test_a_second_audit_cell_of_the_same_encoder_does_not_fill_episodes(hand_store):
    """A clip_reward manifold is an audit cell of the study's primary encoder too, scoring only its source
    method's nominal replays: the episodes view takes the cost of the cell that scored the most episodes."""
    study_cell = audit_cell(fit=["fit"], scored=["fit", "other", "shift"])
    manifold_cell = audit_cell(fit=["fit"], scored=["fit"], k=1)
    run_audit_cell(hand_store, manifold_cell)
    run_audit_cell(hand_store, study_cell)
    hand_store.add_study_cells("s", [study_cell, manifold_cell,
                                     *(Cell(dep, "replay", {}) for dep in study_cell.deps)])
    con = connect(hand_store, study="s")
    assert con.execute("SELECT count(DISTINCT cell_id) FROM visual_costs").fetchone() == (2,)
    assert con.execute("SELECT count(*) FROM episodes").fetchone() == (6,)  # no episode twice
    mismatched = con.execute(
        "SELECT count(*) FROM episodes e JOIN visual_costs v ON e.cell_id = v.replay_cell_id AND e.variant = v.variant "
        f"AND e.episode = v.episode WHERE v.cell_id = '{study_cell.cell_id}' AND e.visual_cost IS DISTINCT FROM "
        "v.visual_cost").fetchone()
    assert mismatched == (0,)
    (other,) = con.execute("SELECT visual_cost FROM visual_costs WHERE cell_id = ? AND episode = 2",
                           [manifold_cell.cell_id]).fetchone()
    (shown,) = con.execute("SELECT visual_cost FROM episodes WHERE cell_id = 'fit' AND episode = 2").fetchone()
    assert other is not None and shown is not None and other != shown  # k = 1 and k = 2 differ off the manifold


# -- end to end: the toy through `pgsim run` ----------------------------------------------------------------------
PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]
# At 512 steps with this PPO, pg seed 0 holds the goal in its 4 nominal episodes (a stable success) and vanilla in
# none: deterministic on pinned kernels, so a fit set of pg's episodes exists and one of vanilla's is empty.
def audited_toy(study: str, **audit) -> str:
    return tiny_spec(study, seeds=[0, 1], budgets=[512], ppo={"learning_rate": 0.003},
                     audit={"encoder": "frame_diff", "size": 32, "every": 10, "fit_success": "stable_success",
                            "families": ["nominal", "action_shift"], **audit})


def pgsim(*args, check_rc=0):
    out = subprocess.run(PGSIM + [str(arg) for arg in args], capture_output=True, text=True, timeout=300)
    assert out.returncode == check_rc, (out.stdout, out.stderr)
    return out


def rows(con, sql: str, *params) -> list[tuple]:
    return con.execute(sql, list(params)).fetchall()


def test_toy_audit_study_through_pgsim_run(tmp_path):
    store_root = tmp_path / "audit store"
    every_spec = tmp_path / "every.yaml"
    every_spec.write_text(audited_toy("every"))
    plan = json.loads(pgsim("plan", every_spec, "--format", "json").stdout)
    assert plan["distinct"]["cells"] == {"train": 4, "replay": 8, "audit": 1}
    first = pgsim("run", every_spec, "--store", store_root, "--executor", "inprocess", "--no-progress")
    assert "every: 13 cells — 0 already done, 0 recovered from the store, 13 ran" in first.stdout, first.stdout
    store = Store(str(store_root))
    (audit_id,) = [cell for cell, kind in store.study_cells("every").items() if kind == "audit"]
    manifest = store.read_manifest(audit_id)
    con = connect(store, study="every")
    ledger = pgsim("query", "SELECT kind, status, count(*) AS n FROM cells GROUP BY ALL ORDER BY ALL", "--store",
                   store_root, "--format", "json").stdout
    assert json.loads(ledger) == [{"kind": "audit", "status": "done", "n": 1},
                                  {"kind": "replay", "status": "done", "n": 8},
                                  {"kind": "train", "status": "done", "n": 4}]

    # the fit set: every method's nominal episodes that held the goal
    fit = set(rows(con, "SELECT cell_id, variant, episode FROM episodes WHERE family = 'nominal' AND stable_success"))
    assert len(fit) >= 2, "the toy spec above no longer gives two stable nominal episodes at 512 steps"
    assert set(rows(con, "SELECT replay_cell_id, variant, episode FROM visual_costs WHERE in_fit")) == fit
    assert manifest.manifold is not None and "notes" not in manifest.as_dict()
    assert manifest.fit_episodes == len(fit) and manifest.fit_frames == 5 * len(fit)  # steps 10, ..., 50
    fit_checkpoints = rows(con, "SELECT DISTINCT train_cell_id, method, seed FROM episodes WHERE family = 'nominal' "
                                "AND stable_success ORDER BY train_cell_id")
    assert rows(con, "SELECT train_cell_id, method, seed FROM manifolds WHERE cell_id = ? ORDER BY train_cell_id",
                audit_id) == fit_checkpoints
    # every audited episode (both families) is scored from its 5 embedded frames, and episodes shows the cost
    assert rows(con, "SELECT count(*), count(visual_cost), min(frames), max(frames) FROM visual_costs") == [
        (4 * (4 + 5 * 4), 4 * (4 + 5 * 4), 5, 5)]
    assert rows(con, "SELECT count(*), count(visual_cost) FROM episodes") == [(96, 96)]
    assert rows(con, "SELECT count(*) FROM episodes e JOIN visual_costs v ON e.cell_id = v.replay_cell_id AND "
                     "e.variant = v.variant AND e.episode = v.episode WHERE e.visual_cost = v.visual_cost") == [(96,)]
    assert rows(con, "SELECT count(*) FROM embeddings WHERE encoder = 'frame_diff' AND len(vector) = 256") == [
        (96 * 5,)]
    manifold = Manifold.from_bytes(store.get_artifact(manifest.manifold))
    assert manifold.raw_points.shape == (5 * len(fit), 256) and manifold.k == 5

    # a rerun commits nothing new
    before = sorted(path.name for path in (store_root / "manifests").iterdir())
    again = pgsim("run", every_spec, "--store", store_root, "--executor", "inprocess", "--no-progress")
    assert "every: 13 cells — 13 already done" in again.stdout, again.stdout
    assert sorted(path.name for path in (store_root / "manifests").iterdir()) == before

    # another fit set is another audit cell over the same replays: vanilla never held the goal, so no manifold
    vanilla_spec = tmp_path / "vanilla.yaml"
    vanilla_spec.write_text(audited_toy("vanilla-fit", fit_methods=["vanilla"]))
    second = pgsim("run", vanilla_spec, "--store", store_root, "--executor", "inprocess", "--no-progress")
    assert "vanilla-fit: 13 cells — 12 already done, 0 recovered from the store, 1 ran" in second.stdout
    (other_id,) = [cell for cell, kind in store.study_cells("vanilla-fit").items() if kind == "audit"]
    assert other_id != audit_id
    other = store.read_manifest(other_id)
    assert other.manifold is None and "the fit set is empty" in other.notes[0]
    vanilla = connect(store, study="vanilla-fit")
    assert rows(vanilla, "SELECT count(*), count(visual_cost), count(*) FILTER (WHERE in_fit) FROM visual_costs"
                ) == [(96, 0, 0)]
    assert rows(vanilla, "SELECT count(*), count(visual_cost) FROM episodes") == [(96, 0)]
    assert rows(vanilla, "SELECT count(*) FROM manifolds") == [(0,)]
    assert rows(connect(store, study="every"), "SELECT count(visual_cost) FROM episodes") == [(96,)]
