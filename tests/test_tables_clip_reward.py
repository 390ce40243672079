"""Table XXII (the CLIP-reward baseline) against recomputations from the raw Parquet rows (pyarrow + numpy, not the
views' SQL): a synthetic store with visual-cost methods and known train_log timings, stores that lack its inputs,
and one tiny real toy study with a clip_reward method through `pgsim tables --only XXII`."""

import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import run_in_process, tiny_spec
from typer.testing import CliRunner

from pgsim.analysis.audit_data import attach_audit_settings
from pgsim.analysis.stats import mean_and_sd, paired_bootstrap
from pgsim.analysis.tables import REGISTRY, TABLES, MissingEvidence, table_xxii
from pgsim.orchestrator.cli import app
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.store.duck import connect
from pgsim.store.files import Store
from pgsim.store.synthetic import SYNTHETIC_METHODS, SyntheticAudit, write_synthetic_store

pytestmark = [pytest.mark.slow]

METHOD = {m["name"]: m for m in SYNTHETIC_METHODS}
ONE_DECIMAL = 0.05 + 1e-6  # a printed .1f value is within this of the exact one
TWO_DECIMALS = 0.005 + 1e-6
COLUMNS = ["Task", "Method", "Seeds", "Source (%)", "Shift avg. (%)", "Shift worst (%)", "vs. PG-SimRL (pp)",
           "P(Δ > 0)"]
CLIP_LOW = {"name": "clip_reward@0.05", "cost": "visual", "lambda": 0.05, "dr": None, "steps_per_s": 100.0}
CLIP_HIGH = {"name": "clip_reward@0.5", "cost": "visual", "lambda": 0.5, "dr": None, "steps_per_s": 80.0}
PG = {**METHOD["pg"], "steps_per_s": 800.0}
SHIFT_FAMILIES = ("nominal", "action_shift")


def invoke(*args):
    return CliRunner().invoke(app, ["tables", *map(str, args)])


# -- an independent reference: raw Parquet rows ------------------------------------------------------------------
def episode_rows(root: Path) -> list[dict]:
    rows = []
    for path in Path(root, "episodes").rglob("*.parquet"):
        family = path.parent.name.split("=", 1)[1]
        rows += [{**row, "family": family} for row in pq.read_table(path, partitioning=None).to_pylist()]
    return rows


def per_seed_shift(rows: list[dict], method: str) -> dict[int, tuple[float, float, float]]:
    """{seed: (source, shift avg, worst shift)} of one method, from its episode rows."""
    variants = defaultdict(list)
    for row in rows:
        if row["method"] == method:
            variants[row["seed"], row["family"], row["variant"]].append(row["success_once"])
    out = {}
    for seed in sorted({key[0] for key in variants}):
        nominal = [np.mean(v) for k, v in variants.items() if k[:2] == (seed, "nominal")]
        shifted = [np.mean(v) for k, v in variants.items() if k[:2] == (seed, "action_shift")]
        out[seed] = (float(np.mean(nominal)), float(np.mean(shifted)), float(min(shifted)))
    return out


def seconds_per_1k(root: Path, methods: set[str]) -> list[float]:
    """Each run's mean of 1000 / steps_per_s over its train_log iterations."""
    runs = defaultdict(list)
    for path in Path(root, "train_log").rglob("*.parquet"):
        for row in pq.read_table(path, partitioning=None).to_pylist():
            if row["method"] in methods:
                runs[row["run_id"]].append(1000.0 / row["steps_per_s"])
    return [float(np.mean(values)) for values in runs.values()]


def pm_values(text: str) -> tuple[float, float | None]:
    mean, _, sd = text.partition(" ± ")
    return float(mean), (float(sd) if sd else None)


def interval(text: str) -> tuple[float, float, float]:
    match = re.fullmatch(r"([+-]\d+\.\d) \[([+-]\d+\.\d), ([+-]\d+\.\d)\]", text)
    assert match, text
    return tuple(float(x) for x in match.groups())


def assert_row_matches(row: dict, per_seed: dict[int, tuple[float, float, float]]) -> None:
    assert row["Seeds"] == len(per_seed)
    for column, index in (("Source (%)", 0), ("Shift avg. (%)", 1), ("Shift worst (%)", 2)):
        mean, sd = mean_and_sd([values[index] for values in per_seed.values()])
        printed_mean, printed_sd = pm_values(row[column])
        assert abs(printed_mean - 100 * mean) <= ONE_DECIMAL, (row["Method"], column)
        if len(per_seed) > 1:
            assert abs(printed_sd - 100 * sd) <= ONE_DECIMAL, (row["Method"], column)
        else:
            assert printed_sd is None


def assert_bootstrap_matches(row: dict, visual: dict, pg: dict) -> None:
    shared = sorted(set(visual) & set(pg))
    expected = paired_bootstrap([visual[s][1] for s in shared], [pg[s][1] for s in shared], 10_000,
                                rng=np.random.default_rng(0))
    mean, low, high = interval(row["vs. PG-SimRL (pp)"])
    for printed, exact in ((mean, expected.mean_delta), (low, expected.low), (high, expected.high)):
        assert abs(printed - 100 * exact) <= ONE_DECIMAL
    assert abs(float(row["P(Δ > 0)"]) - 100 * expected.prob_positive) <= ONE_DECIMAL


def by_column(table) -> list[dict]:
    return [dict(zip(table.columns, row)) for row in table.rows]


# -- a synthetic store: pg on seeds 0-4, the visual methods and cheap controls on 0-2 ------------------------------
@pytest.fixture(scope="module")
def clip_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("clip") / "store"
    common = dict(study="clip", tasks=["PushCube-v1"], families=SHIFT_FAMILIES, episodes=4)
    write_synthetic_store(str(root), methods=[METHOD["vanilla"], METHOD["smooth"], METHOD["dr"], PG, CLIP_LOW,
                                              CLIP_HIGH],
                          seeds=range(3), rng=np.random.default_rng(5),
                          audit=SyntheticAudit(encoder="frame_diff", compare=()), **common)
    write_synthetic_store(str(root), methods=[PG], seeds=[3, 4], rng=np.random.default_rng(6), **common)
    return root


def connected(root, settings: bool = True):
    store = Store(str(root))
    con = connect(store)
    if settings:
        attach_audit_settings(con, store, None)  # as `pgsim tables` does: the stored spec's audit.encoder
    return con


def test_table_xxii_rows_and_bootstrap_equal_a_recomputation(clip_store):
    table = table_xxii(connected(clip_store))
    assert table.columns == COLUMNS
    rows = by_column(table)
    assert [row["Method"] for row in rows] == ["PG-SimRL", "CLIP-reward (α=0.05)", "CLIP-reward (α=0.5)",
                                               "Domain rand.", "Smoothness", "Vanilla PPO"]
    assert {row["Task"] for row in rows} == {"PushCube-v1"}
    episodes = episode_rows(clip_store)
    per_seed = {name: per_seed_shift(episodes, name) for name in ("pg", "clip_reward@0.05", "clip_reward@0.5", "dr",
                                                                  "smooth", "vanilla")}
    assert sorted(per_seed["pg"]) == [0, 1, 2, 3, 4] and sorted(per_seed["clip_reward@0.5"]) == [0, 1, 2]
    for row, name in zip(rows, per_seed):
        assert_row_matches(row, per_seed[name])
    for row, name in zip(rows[1:3], ("clip_reward@0.05", "clip_reward@0.5")):
        assert_bootstrap_matches(row, per_seed[name], per_seed["pg"])
    for row in rows[:1] + rows[3:]:
        assert row["vs. PG-SimRL (pp)"] is None and row["P(Δ > 0)"] is None
    # the encoder (the stored spec's audit.encoder) and the budget are in the title
    assert "encoder frame-difference" in table.title and table.title.endswith("(clip, 131,072 steps)")
    assert ("PushCube-v1: the Δ of clip_reward@0.05 pairs seeds 0-2 with pg; seeds 3-4 have no pair and are left "
            "out of it") in table.notes


def test_the_cost_note_is_the_train_logs_seconds_per_1k_steps(clip_store):
    (note,) = [n for n in table_xxii(connected(clip_store)).notes if n.startswith("cost per training step")]
    visual = seconds_per_1k(clip_store, {"clip_reward@0.05", "clip_reward@0.5"})
    pg = seconds_per_1k(clip_store, {"pg"})
    assert len(visual) == 6 and len(pg) == 5
    assert sorted(visual) == [10.0] * 3 + [12.5] * 3 and pg == [1.25] * 5  # 1000 / the runs' steps_per_s
    visual_mean, visual_sd = mean_and_sd(visual)
    match = re.search(r"the 6 clip_reward runs took ([\d.]+) ± ([\d.]+) s per 1k env steps, the 5 pg runs "
                      r"([\d.]+) ± ([\d.]+) s: ([\d.]+)× pg", note)
    assert match, note
    printed = [float(x) for x in match.groups()]
    for value, exact in zip(printed[:4], (visual_mean, visual_sd, 1.25, 0.0)):
        assert abs(value - exact) <= TWO_DECIMALS
    assert abs(printed[4] - visual_mean / 1.25) <= ONE_DECIMAL  # 9.0x


def test_without_recorded_settings_the_encoder_is_read_off_the_audit_rows(clip_store):
    assert "encoder frame-difference" in table_xxii(connected(clip_store, settings=False)).title


def test_a_store_without_its_inputs_names_what_is_missing(tmp_path):
    plain = tmp_path / "plain"
    write_synthetic_store(str(plain), study="plain", tasks=["PushCube-v1"], methods=[PG, METHOD["vanilla"]],
                          seeds=range(2), families=SHIFT_FAMILIES, episodes=2)
    with pytest.raises(MissingEvidence) as missing:
        table_xxii(connected(plain))
    needs = "Table XXII needs pg and a clip_reward method (cost form visual) (nominal and action_shift replays)"
    assert str(missing.value) == f"{needs}; the store has no clip_reward method (run dags/clip-reward.yaml)"
    result = invoke("--store", plain, "--only", "XXII")  # the CLI selects the store's one study
    assert result.exit_code == 1 and result.stderr.strip() == (
        f"missing evidence: {needs}; the store has no clip_reward method of study 'plain' (run dags/clip-reward.yaml)")
    no_pg = tmp_path / "no-pg"
    write_synthetic_store(str(no_pg), study="no-pg", tasks=["PushCube-v1"], methods=[CLIP_LOW], seeds=range(3),
                          families=SHIFT_FAMILIES, episodes=2)
    with pytest.raises(MissingEvidence) as missing:
        table_xxii(connected(no_pg))
    assert str(missing.value).endswith(
        "on PushCube-v1: the store has no pg episodes for PushCube-v1 (seeds 0-2 of clip_reward@0.05 are there)")
    with pytest.raises(MissingEvidence, match="the store has no episodes of study 'none'"):
        table_xxii(connected(no_pg), study="none")


def test_table_xxii_is_registered_in_the_baselines_section():
    assert TABLES["XXII"] is table_xxii and REGISTRY["XXII"].section == "baselines"
    assert list(REGISTRY)[-1] == "XXII"


# -- one tiny real study: the toy, frame_diff at 32 px, one 512-step segment per run ---------------------------
TOY_SPEC = tiny_spec(
    "clip-toy", methods=["vanilla", "pg", {"method": "clip_reward", "name": "cr", "lambda": 0.5, "stride": 5,
                                           "manifold": {"method": "vanilla", "budget": 512}}],
    seeds=[0], budgets=[512], replay={"episodes": 2}, ppo={"learning_rate": 0.003, "gamma": 0.99},
    audit={"encoder": "frame_diff", "size": 32, "every": 5})


def test_a_toy_study_with_a_clip_reward_method_through_pgsim_tables(tmp_path):
    path, root = tmp_path / "clip-toy.yaml", tmp_path / "store"
    path.write_text(TOY_SPEC)
    spec = load_spec(path)
    Store(str(root)).record_study(spec.study, path.read_text(), str(path), expand_cells(spec))
    run_in_process(spec, root)
    result = invoke("--store", root, "--only", "XXII")
    assert result.exit_code == 0, result.output
    text = result.stdout
    assert text.startswith("**Table XXII. Limited trained CLIP-reward baseline") and "encoder frame-difference" in text
    assert "(clip-toy, 512 steps)**" in text
    episodes = episode_rows(root)
    per_seed = {name: per_seed_shift(episodes, name) for name in ("pg", "cr", "vanilla")}
    rows = by_column(table_xxii(connected(root)))
    assert [row["Method"] for row in rows] == ["PG-SimRL", "CLIP-reward (α=0.5; cr)", "Vanilla PPO"]
    for row, name in zip(rows, per_seed):
        assert_row_matches(row, per_seed[name])
        assert f"| PointMass1D-v0 | {row['Method']} | 1 | {row['Source (%)']} |" in text
    assert_bootstrap_matches(rows[1], per_seed["cr"], per_seed["pg"])
    assert "Note: not shown: no dr or smooth episodes for PointMass1D-v0: those rows are left out" in text
    match = re.search(r"the clip_reward run took ([\d.]+) s per 1k env steps, the pg run ([\d.]+) s: ([\d.]+)× pg",
                      text)
    assert match, text
    (visual,), (pg,) = seconds_per_1k(root, {"cr"}), seconds_per_1k(root, {"pg"})
    assert abs(float(match[1]) - visual) <= TWO_DECIMALS and abs(float(match[2]) - pg) <= TWO_DECIMALS
    assert abs(float(match[3]) - visual / pg) <= ONE_DECIMAL
