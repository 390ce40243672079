"""Figures from real stores: each written as PNG and SVG, each plotting what an independent recomputation from the
Parquet rows gives, and each naming its missing inputs instead of drawing an empty plot."""

import subprocess
import sys
import xml.etree.ElementTree as ElementTree
from collections import defaultdict

import duckdb
import matplotlib.image
import numpy as np
import pyarrow.dataset as ds
import pytest

from pgsim.analysis import figures, vocabulary
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.figures import FIGURES, SeveralStudies, pareto_frontier
from pgsim.analysis.tables import UnknownBudget
from pgsim.schema.cells import Cell
from pgsim.store.duck import connect
from pgsim.store.files import Store
from pgsim.store.synthetic import SYNTHETIC_METHODS, SyntheticAudit, write_synthetic_store

pytestmark = [pytest.mark.slow]

STUDY = "synthetic"
TASKS = ("PushCube-v1", "PullCube-v1")
BUDGET = 131072  # the synthetic store's default budget


def write_trajectories(root, study, task, family, cell_id, rows):
    """One replay cell's trajectories part as a worker writes it, recorded as a cell of `study`."""
    store = Store(str(root))
    store.write_part("trajectories", [{"task": task, "family": family, "cell_id": cell_id, **row} for row in rows],
                     cell_id)
    store.add_study_cells(study, [Cell(cell_id, "replay", {})])


def episode_trace(method, seed, episode, positions, variant="nominal", budget=BUDGET, goal=(0.8, 1.4)):
    return [{"method": method, "seed": seed, "budget": budget, "variant": variant, "episode": episode, "step": step,
             "position": float(x), "velocity": 0.0, "in_goal": bool(goal[0] <= x <= goal[1])}
            for step, x in enumerate(positions, start=1)]


def toy_positions(kind: str, offset: float) -> np.ndarray:
    steps = np.arange(1, 51)
    if kind == "shortcut":  # crosses the band fast and overshoots
        return offset + 0.06 * steps
    return offset + 1.1 * (1 - np.exp(-steps / 8))  # short push, coasts into the band and holds it


@pytest.fixture(scope="module")
def store_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("figures") / "store"
    # with an audit (visual costs, frames and the spec's audit section): every registered figure has its inputs
    write_synthetic_store(str(root), tasks=TASKS, seeds=range(3), episodes=4, rng=np.random.default_rng(1),
                          audit=SyntheticAudit())
    # Toy trajectories: vanilla has 4 traced episodes (2 seeds x 2), one more than the figure shows per method.
    for seed in (1, 0):  # written out of order: the figure must sort
        rows = [r for e in (1, 0) for r in episode_trace("vanilla", seed, e, toy_positions("shortcut", 0.01 * e))]
        write_trajectories(root, STUDY, "PointMass1D-v0", "nominal", f"toy-vanilla-{seed}", rows)
    write_trajectories(root, STUDY, "PointMass1D-v0", "nominal", "toy-pg-0",
                       episode_trace("pg", 0, 0, toy_positions("coast", 0.0)))
    write_trajectories(root, STUDY, "PointMass1D-v0", "action_shift", "toy-pg-0-shift",
                       episode_trace("pg", 0, 0, np.full(50, 5.0), variant="scale_0.8"))
    write_trajectories(root, STUDY, "PushCube-v1", "nominal", "push-pg-0",
                       episode_trace("pg", 0, 0, np.linspace(0.3, 0.0, 50), goal=(0.0, 0.025)))
    return root


@pytest.fixture(scope="module")
def con(store_root):
    return connect(Store(str(store_root)))


@pytest.fixture(scope="module")
def episode_rows(store_root):
    """Every episode row, read with pyarrow's own hive partitioning (not DuckDB)."""
    table = ds.dataset(store_root / "episodes", format="parquet", partitioning="hive").to_table()
    return table.to_pylist()


def per_seed_family(rows, families, budget=None):
    """(task, method, seed, family) -> (mean over variants of the variant success rate, worst variant)."""
    budgets = defaultdict(set)
    for r in rows:
        budgets[r["task"]].add(r["budget"])
    chosen = {task: budget if budget is not None else max(values) for task, values in budgets.items()}
    variants = defaultdict(list)
    for r in rows:
        if r["family"] in families and r["budget"] == chosen[r["task"]]:
            variants[r["task"], r["method"], r["seed"], r["family"], r["variant"]].append(r["success_once"])
    grouped = defaultdict(list)
    for (task, method, seed, family, _), values in variants.items():
        grouped[task, method, seed, family].append(np.mean(values))
    return {key: (np.mean(values), np.min(values)) for key, values in grouped.items()}


@pytest.mark.parametrize("name", list(FIGURES))
def test_every_figure_writes_a_png_and_an_svg(con, tmp_path, name):
    result = FIGURES[name](con, STUDY)
    png, svg = result.save(tmp_path / "out")
    assert png.name == f"{result.key}.png" and svg.name == f"{result.key}.svg"
    image = matplotlib.image.imread(png)
    width, height = result.figure.get_size_inches() * 150
    assert abs(image.shape[1] - width) <= 2 and abs(image.shape[0] - height) <= 2
    assert (image[..., :3].max(axis=2) - image[..., :3].min(axis=2) > 0.25).sum() > 500  # coloured plot marks
    root = ElementTree.parse(svg).getroot()
    assert root.tag.endswith("svg") and len(list(root.iter())) > 50
    assert FIGURES[name](con, STUDY).svg() == FIGURES[name](con, STUDY).svg()  # no dates, no random ids


def test_energy_sweep_equals_a_numpy_recomputation(con, episode_rows):
    data = figures.energy_sweep(con, STUDY).data
    energy_methods = {m["name"]: m["lambda"] for m in SYNTHETIC_METHODS if m["cost"] == "energy" and m["dr"] is None}
    assert len(set(energy_methods.values())) == 3
    shift = per_seed_family([r for r in episode_rows if r["method"] in energy_methods], {"action_shift"})
    for task in TASKS:
        expected = defaultdict(list)
        for (t, method, _seed, _), (mean, _) in shift.items():
            if t == task:
                expected[energy_methods[method]].append(100 * mean)
        series = data[task][131072]
        lambdas = sorted(expected)
        assert series["lambda"].tolist() == pytest.approx(lambdas)
        assert series["shift"] == pytest.approx([np.mean(expected[x]) for x in lambdas])
        assert series["sd"] == pytest.approx([np.std(expected[x], ddof=1) for x in lambdas])
        assert series["seeds"].tolist() == [3, 3, 3]


def test_strict_replay_heatmap_equals_a_numpy_recomputation(con, episode_rows):
    data = figures.strict_replay_heatmap(con, STUDY).data
    expected = per_seed_family(episode_rows, set(vocabulary.STRICT_FAMILIES))
    for task in TASKS:
        panel = data[task]
        assert panel["families"] == list(vocabulary.STRICT_FAMILIES)
        assert panel["methods"][:7] == ["vanilla", "smooth", "dr", "pg", "pg+dr", "l1", "energy"]
        assert set(panel["methods"]) == {m["name"] for m in SYNTHETIC_METHODS}
        for i, method in enumerate(panel["methods"]):
            for j, family in enumerate(panel["families"]):
                seeds = [v[0] for (t, m, _, f), v in expected.items() if (t, m, f) == (task, method, family)]
                assert len(seeds) == 3
                assert panel["success"][i, j] == pytest.approx(100 * np.mean(seeds))


def test_true_dynamics_figure_picks_the_best_non_pg_baseline(con, episode_rows):
    data = figures.true_dynamics_baselines(con, STUDY).data
    expected = per_seed_family(episode_rows, set(vocabulary.TRUE_DYNAMICS_FAMILIES))
    for task in TASKS:
        assert list(data[task]) == list(vocabulary.TRUE_DYNAMICS_FAMILIES)
        for family, panel in data[task].items():
            def seeds(method):
                return [100 * v[0] for (t, m, _, f), v in expected.items() if (t, m, f) == (task, method, family)]
            means = {method: np.mean(seeds(method)) for method in ("vanilla", "smooth", "dr")}
            best = max(means, key=means.get)
            assert panel["baseline"] == best
            assert panel["baseline_value"] == pytest.approx((means[best], np.std(seeds(best), ddof=1), 3))
            assert panel["pg"] == pytest.approx((np.mean(seeds("pg")), np.std(seeds("pg"), ddof=1), 3))


def test_effort_pareto_equals_a_numpy_recomputation(con, episode_rows):
    data = figures.effort_pareto(con, STUDY).data
    assert set(data) == {(task, metric) for task in TASKS for metric in figures.EFFORT_METRICS}
    for (task, metric), panel in data.items():
        per_seed = defaultdict(list)
        for r in episode_rows:
            if r["task"] == task and r["family"] == "nominal":
                per_seed[r["method"], r["seed"]].append((r[metric], r["success_once"]))
        for method, effort, success, _on_front in zip(panel["methods"], panel["effort"], panel["success"],
                                                     panel["frontier"]):
            seeds = [v for (m, _), v in per_seed.items() if m == method]
            assert effort == pytest.approx(np.mean([np.mean([e for e, _ in s]) for s in seeds]))
            assert success == pytest.approx(100 * np.mean([np.mean([x for _, x in s]) for s in seeds]))
        # The frontier by a plain double loop: a point is off it when another is no worse in both and better in one.
        for i in range(len(panel["methods"])):
            dominated = any(panel["effort"][j] <= panel["effort"][i] and panel["success"][j] >= panel["success"][i]
                            and (panel["effort"][j] < panel["effort"][i] or panel["success"][j] > panel["success"][i])
                            for j in range(len(panel["methods"])))
            assert panel["frontier"][i] == (not dominated)


def test_pareto_frontier_hand_cases():
    # effort, success: (1, 10) and (2, 30) and (4, 40) are on it; (3, 20) is beaten by (2, 30); a duplicate of a
    # frontier point stays on it (neither is strictly better).
    mask = pareto_frontier([1, 2, 3, 4, 2], [10, 30, 20, 40, 30])
    assert mask.tolist() == [True, True, False, True, True]
    assert pareto_frontier([1.0], [0.0]).tolist() == [True]


def test_learning_curves_equal_a_numpy_recomputation(con, store_root):
    data = figures.learning_curves(con, STUDY).data
    log = ds.dataset(store_root / "train_log", format="parquet", partitioning="hive").to_table().to_pylist()
    for task in TASKS:
        assert set(data[task]) == {m["name"] for m in SYNTHETIC_METHODS}
        for method, series in data[task].items():
            mine = [r for r in log if r["task"] == task and r["method"] == method]
            steps = sorted({r["step"] for r in mine})
            assert series["step"].tolist() == steps
            for key, column in (("success", "success_rate"), ("episode_return", "episode_return")):
                values = [[r[column] for r in mine if r["step"] == step] for step in steps]
                assert series[key] == pytest.approx([np.mean(v) for v in values])
                assert series[f"{key}_sd"] == pytest.approx([np.std(v, ddof=1) for v in values])
            assert series["seeds"].tolist() == [3] * len(steps)


def test_trajectories_figure_shows_the_toy_episodes_in_order(con):
    result = figures.toy_trajectories(con, STUDY)
    assert list(result.data) == ["PointMass1D-v0"]  # the toy is the figure; the PushCube trace is not drawn
    vanilla = result.data["PointMass1D-v0"]["vanilla"]
    assert [(e["seed"], e["episode"]) for e in vanilla] == [(0, 0), (0, 1), (1, 0)]  # first 3 of 4
    for episode in vanilla:
        assert episode["steps"].tolist() == list(range(1, 51))
        assert episode["position"] == pytest.approx(toy_positions("shortcut", 0.01 * episode["episode"]))
    (pg,) = result.data["PointMass1D-v0"]["pg"]  # nominal only: the action_shift trace is another family
    assert pg["position"] == pytest.approx(toy_positions("coast", 0.0))
    assert pg["in_goal"][-5:].all() and not vanilla[0]["in_goal"][-5:].any()
    shifted = figures.toy_trajectories(con, STUDY, family="action_shift").data["PointMass1D-v0"]["pg"]
    assert shifted[0]["position"] == pytest.approx(np.full(50, 5.0))


def test_toy_goal_band_is_the_environments():
    from pgsim.workers.envs.point_mass import GOAL_HIGH, GOAL_LOW

    assert figures.GOAL_BANDS["PointMass1D-v0"] == (GOAL_LOW, GOAL_HIGH)


def test_a_store_without_the_inputs_names_what_is_missing(tmp_path):
    root = tmp_path / "store"
    # Action families of two methods only: no energy sweep, no strict replay, no true dynamics, no trajectories.
    methods = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "energy")]
    write_synthetic_store(str(root), tasks=TASKS[:1], methods=methods, seeds=range(2), episodes=2,
                          families=("nominal", "action_shift"), train_iterations=2)
    con = connect(Store(str(root)))
    expected = {"2": "enable `replay.trajectories`", "3": "two or more lambdas", "4": "strict-replay episodes",
                "5": "true_friction, restitution or geometry episodes of pg",
                "12": "DR-only methods, train-time dr"}
    for name, words in expected.items():
        with pytest.raises(MissingEvidence, match=words.replace("(", r"\(")) as caught:
            FIGURES[name](con, STUDY)
        assert "\n" not in str(caught.value)
    assert set(figures.effort_pareto(con, STUDY).data) == {("PushCube-v1", m) for m in figures.EFFORT_METRICS}
    assert figures.learning_curves(con, STUDY).data["PushCube-v1"].keys() == {"vanilla", "energy"}
    with pytest.raises(MissingEvidence, match="of study 'other'"):
        figures.learning_curves(con, "other")

    empty = connect(Store(str(tmp_path / "empty")))
    for name in FIGURES:
        with pytest.raises(MissingEvidence):
            FIGURES[name](empty)
    with pytest.raises(MissingEvidence, match="needs the trajectories table.*replay.trajectories"):
        figures.toy_trajectories(duckdb.connect())  # a connection with no trajectories view at all


@pytest.fixture(scope="module")
def two_budgets(tmp_path_factory):
    """One study, one task, checkpoints at 65,536 and 131,072 steps (as dags/budget-262k.yaml has two budgets), and
    a toy trajectory at each."""
    root = tmp_path_factory.mktemp("budgets") / "store"
    methods = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "dr", "pg", "l1", "energy", "energy@0.1")]
    write_synthetic_store(str(root), tasks=TASKS[:1], methods=methods, seeds=range(3), episodes=2,
                          budgets=(65536, 131072), families=("nominal", "action_shift", "geometry"),
                          train_iterations=4, rng=np.random.default_rng(5), audit=SyntheticAudit())
    for budget, offset in ((65536, 0.0), (131072, 0.3)):
        write_trajectories(root, STUDY, "PointMass1D-v0", "nominal", f"toy-pg-{budget}",
                           episode_trace("pg", 0, 0, toy_positions("coast", offset), budget=budget))
    return root


@pytest.mark.parametrize("budget", [None, 65536])
def test_every_figure_shows_one_budget_the_largest_unless_given(two_budgets, budget):
    con = connect(Store(str(two_budgets)), study=STUDY)
    shown = budget or 131072
    rows = ds.dataset(two_budgets / "episodes", format="parquet", partitioning="hive").to_table().to_pylist()
    for name, make_figure in FIGURES.items():
        result = make_figure(con, None, budget)  # the study: the only one the views show
        assert (result.study, result.budget) == (STUDY, shown), name
        assert result.title.endswith(f"(study {STUDY}, {shown:,} env steps)")
        assert result.figure.get_suptitle() == f"study {STUDY}, {shown:,} env steps"
    # Each figure's arrays are those of that budget's rows, and of no other.
    assert list(figures.energy_sweep(con, budget=budget).data["PushCube-v1"]) == [shown]
    panel = figures.strict_replay_heatmap(con, budget=budget).data["PushCube-v1"]
    expected = per_seed_family(rows, {"geometry"}, shown)
    assert panel["budget"] == shown and panel["families"] == ["nominal", "geometry"]
    for i, method in enumerate(panel["methods"]):
        seeds = [v[0] for (_, m, _, _), v in expected.items() if m == method]
        assert len(seeds) == 3 and panel["success"][i, 1] == pytest.approx(100 * np.mean(seeds))
    geometry = figures.true_dynamics_baselines(con, budget=budget).data["PushCube-v1"]["geometry"]
    pg = [100 * v[0] for (_, m, _, _), v in expected.items() if m == "pg"]
    assert geometry["pg"] == pytest.approx((np.mean(pg), np.std(pg, ddof=1), 3))
    effort = figures.effort_pareto(con, budget=budget).data
    nominal = [r for r in rows if r["family"] == "nominal" and r["budget"] == shown and r["method"] == "pg"]
    pg_index = effort["PushCube-v1", "action_energy"]["methods"].index("pg")
    assert effort["PushCube-v1", "action_energy"]["budget"] == shown
    assert effort["PushCube-v1", "action_energy"]["success"][pg_index] == pytest.approx(
        100 * np.mean([np.mean([r["success_once"] for r in nominal if r["seed"] == s]) for s in range(3)]))
    log = ds.dataset(two_budgets / "train_log", format="parquet", partitioning="hive").to_table().to_pylist()
    steps = sorted({r["step"] for r in log if r["step"] <= shown})
    assert figures.learning_curves(con, budget=budget).data["PushCube-v1"]["pg"]["step"].tolist() == steps
    assert len(steps) < len({r["step"] for r in log}) or shown == 131072  # the 65k curve stops at 65k
    (trace,) = figures.toy_trajectories(con, budget=budget).data["PointMass1D-v0"]["pg"]
    assert trace["budget"] == shown


def test_a_budget_the_study_lacks_is_refused_in_one_line(two_budgets):
    con = connect(Store(str(two_budgets)), study=STUDY)
    for make_figure in FIGURES.values():
        with pytest.raises(UnknownBudget) as caught:
            make_figure(con, STUDY, 99999)
        assert str(caught.value) == (f"budget 99,999 steps: study '{STUDY}' has no replay episodes there; it has "
                                     "65,536 and 131,072 steps (pass one of them to --budget)")


def test_figures_show_one_study_of_several(tmp_path):
    root = tmp_path / "store"
    pair = [m for m in SYNTHETIC_METHODS if m["name"] in ("pg", "vanilla")]
    for study, seed in (("alpha", 1), ("beta", 2)):
        write_synthetic_store(str(root), study=study, tasks=TASKS[:1], methods=pair, seeds=range(2), episodes=2,
                              families=("nominal", "action_shift", "geometry"), train_iterations=2,
                              rng=np.random.default_rng(seed))
    every = connect(Store(str(root)))  # no study selected: the views show both
    for name in ("4", "5", "6", "7", "8", "12", "learning"):
        with pytest.raises(SeveralStudies, match=r"several studies \(alpha, beta\).*--study"):
            FIGURES[name](every)
    for study in ("alpha", "beta"):
        scoped = connect(Store(str(root)), study=study)
        mine, named = figures.strict_replay_heatmap(scoped), figures.strict_replay_heatmap(every, study)
        assert mine.study == named.study == study
        assert np.array_equal(mine.data["PushCube-v1"]["success"], named.data["PushCube-v1"]["success"])
    alpha, beta = (figures.strict_replay_heatmap(every, s).data["PushCube-v1"]["success"] for s in ("alpha", "beta"))
    assert not np.array_equal(alpha, beta)  # two studies' draws: pooling them would have shown neither


def test_pgsim_figures_writes_files_and_names_missing_ones(store_root, tmp_path):
    out = tmp_path / "figs"
    done = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "figures", "--store", str(store_root),
                           "--out", str(out), "--only", "3,learning"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["fig3_energy_sweep.png", "fig3_energy_sweep.svg",
                                                     "learning_curves.png", "learning_curves.svg"]
    assert done.stdout.split() == [str(out / name) for name in ("fig3_energy_sweep.png", "fig3_energy_sweep.svg",
                                                                "learning_curves.png", "learning_curves.svg")]
    bad = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "figures", "--store", str(store_root),
                          "--out", str(out), "--only", "99"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip() == ("error: --only '99': no figure 99; available: 2, 3, 4, 5, 6, "
                                                          "7, 8, 9, 10, 11, 12, 13, learning")
