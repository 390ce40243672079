"""Figs. 6, 7 and 12 (analysis/figures/results.py) on synthetic stores: each plots what an independent numpy /
scipy recomputation from the Parquet episode rows gives, at one study and budget, and names its missing inputs.
Drawing, PNG/SVG, budgets and studies are covered for every registered figure in tests/test_figures.py."""

from collections import defaultdict

import numpy as np
import pyarrow.dataset as ds
import pytest
from scipy.stats import spearmanr

from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.figures import FIGURES
from pgsim.analysis.figures.results import dr_tuning_comparison, evidence_dashboard, same_budget_comparison
from pgsim.store.duck import connect
from pgsim.store.files import Store
from pgsim.store.synthetic import SYNTHETIC_METHODS, write_synthetic_store

pytestmark = [pytest.mark.slow]

STUDY = "synthetic"
WIDE_DR = {"scale": [0.6, 1.4], "noise": 0.1}
DEFAULT_DR_NAME = "Domain rand.(0.8-1.2,n=0.05)"


def methods_named(*names):
    return [m for m in SYNTHETIC_METHODS if m["name"] in names]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Two tasks, seven methods, every family; a wide-DR method and a second name for the default DR."""
    root = tmp_path_factory.mktemp("results") / "store"
    methods = [*methods_named("vanilla", "dr", "pg", "l1", "energy", "pg+dr"),
               {"name": "dr-wide", "cost": "none", "lambda": 0.0, "dr": WIDE_DR},
               {"name": "dr-again", "cost": "none", "lambda": 0.0, "dr": dict(methods_named("dr")[0]["dr"])}]
    write_synthetic_store(str(root), tasks=("PushCube-v1", "PullCube-v1"), methods=methods, seeds=range(3),
                          episodes=4, rng=np.random.default_rng(3))
    rows = ds.dataset(root / "episodes", format="parquet", partitioning="hive").to_table().to_pylist()
    return connect(Store(str(root))), rows


def per_seed(rows, family):
    """(task, method, seed) -> (mean over the family's variants of the variant success rate, worst variant)."""
    variants = defaultdict(list)
    for r in rows:
        if r["family"] == family:
            variants[r["task"], r["method"], r["seed"], r["variant"]].append(r["success_once"])
    grouped = defaultdict(list)
    for (task, method, seed, _), values in sorted(variants.items()):
        grouped[task, method, seed].append(np.mean(values))
    return {key: (np.mean(v), np.min(v)) for key, v in grouped.items()}


def triples(rows, task, method):
    """Per seed (source, shift avg., worst shift) in percent, seeds ascending."""
    source, shift = per_seed(rows, "nominal"), per_seed(rows, "action_shift")
    seeds = sorted(s for (t, m, s) in source if (t, m) == (task, method))
    return 100 * np.array([[source[task, method, s][0], *shift[task, method, s]] for s in seeds])


def test_same_budget_comparison_equals_a_recomputation(store):
    con, rows = store
    data = same_budget_comparison(con, STUDY).data
    assert list(data) == ["PushCube-v1", "PullCube-v1"]
    for task, panel in data.items():
        assert panel["methods"] == ["vanilla", "dr", "pg", "pg+dr", "l1", "energy", "dr-again", "dr-wide"]
        for i, method in enumerate(panel["methods"]):
            expected = triples(rows, task, method)
            assert panel["seeds"][i] == 3
            assert panel["mean"][i] == pytest.approx(expected.mean(axis=0))
            assert panel["sd"][i] == pytest.approx(expected.std(axis=0, ddof=1))


def test_dr_tuning_shows_each_dr_setting_once_beside_vanilla_and_the_best_cost(store):
    con, rows = store
    data = dr_tuning_comparison(con, STUDY).data
    for task, panel in data.items():
        # pg+dr has an action cost: not a DR setting; dr-again trains the default DR as dr does: dr is shown.
        shift = {m: triples(rows, task, m)[:, 1].mean() for m in ("pg", "l1", "energy")}
        best = max(shift, key=shift.get)
        assert panel["methods"] == ["dr-wide", "dr", "vanilla", best]
        assert panel["settings"] == ["Domain rand.(0.6-1.4,n=0.1)", DEFAULT_DR_NAME, "Vanilla",
                                     {"pg": "PG", "l1": "L1", "energy": "Energy"}[best]]
        assert panel["dr"][2:] == [None, None] and '"noise": 0.1' in panel["dr"][0]
        for i, method in enumerate(panel["methods"]):
            expected = triples(rows, task, method)
            assert panel["mean"][i] == pytest.approx(expected.mean(axis=0))
            assert panel["sd"][i] == pytest.approx(expected.std(axis=0, ddof=1))


def test_dashboard_equals_a_recomputation_with_scipy_ranks(store):
    con, rows = store
    data = evidence_dashboard(con, STUDY).data
    families = ["action_ood", "friction_proxy", "true_friction", "restitution", "geometry"]
    for task, panel in data.items():
        assert panel["families"] == families
        assert panel["surfaces"][:3] == ["Source", "Shift avg.", "Worst shift"] and len(panel["surfaces"]) == 8
        strict = {f: per_seed(rows, f) for f in families}
        for i, method in enumerate(panel["methods"]):
            assert panel["success"][i, :3] == pytest.approx(triples(rows, task, method).mean(axis=0))
            for j, family in enumerate(families, start=3):
                seeds = [v[0] for (t, m, _), v in strict[family].items() if (t, m) == (task, method)]
                assert len(seeds) == 3 and panel["success"][i, j] == pytest.approx(100 * np.mean(seeds))
        for j in range(1, 8):
            rho = spearmanr(panel["success"][:, 0], panel["success"][:, j]).statistic
            assert panel["rho"][j - 1] == pytest.approx(rho)


def test_each_names_what_is_missing(tmp_path):
    root = tmp_path / "store"
    # Nominal replays only: no shift average, so no figure here can be drawn.
    write_synthetic_store(str(root), tasks=("PushCube-v1",), methods=methods_named("vanilla", "dr"), seeds=range(2),
                          episodes=2, families=("nominal",), train_iterations=2)
    con = connect(Store(str(root)))
    for name, words in (("6", "Fig. 6 needs nominal and action_shift"), ("7", "Fig. 7 needs nominal and action_shift"),
                        ("12", "Fig. 12 needs DR-only methods")):
        with pytest.raises(MissingEvidence, match=words) as caught:
            FIGURES[name](con, STUDY)
        message = str(caught.value)
        assert "\n" not in message and "of study 'synthetic'" in message and "131,072" in message
    with pytest.raises(MissingEvidence, match="dr-tuning.yaml"):
        dr_tuning_comparison(con, STUDY)


def test_a_dashboard_of_one_method_has_no_rank_agreement(tmp_path):
    root = tmp_path / "store"
    write_synthetic_store(str(root), tasks=("PushCube-v1",), methods=methods_named("pg"), seeds=range(2),
                          episodes=2, families=("nominal", "action_shift"), train_iterations=2)
    panel = evidence_dashboard(connect(Store(str(root))), STUDY).data["PushCube-v1"]
    assert panel["methods"] == ["pg"] and panel["families"] == [] and panel["surfaces"] == ["Source", "Shift avg.",
                                                                                            "Worst shift"]
    assert np.isnan(panel["rho"]).all() and panel["rho"].shape == (2,)
    FIGURES["6"](connect(Store(str(root))), STUDY).png()  # draws: n/a bars, no crash


def test_same_budget_comparison_adds_the_earlier_budget_panel(tmp_path):
    """With the study's methods at 131k and 262k, Fig. 7 shows the 262k bars and, below, each method's shift avg.
    at both budgets, each equal to a recomputation from the rows; with one budget there is no second row."""
    root = tmp_path / "store"
    write_synthetic_store(str(root), tasks=("PushCube-v1",), methods=methods_named("vanilla", "pg", "energy"),
                          seeds=range(3), budgets=(131072, 262144), episodes=4, rng=np.random.default_rng(5))
    rows = ds.dataset(root / "episodes", format="parquet", partitioning="hive").to_table().to_pylist()
    result = same_budget_comparison(connect(Store(str(root))), STUDY)
    panel = result.data["PushCube-v1"]
    assert sorted(panel["budgets"]) == [131072, 262144] and "every budget of the study" in result.title
    for budget in (131072, 262144):
        at = [r for r in rows if r["budget"] == budget]
        for i, method in enumerate(panel["budgets"][budget]["methods"]):
            expected = triples(at, "PushCube-v1", method)[:, 1]
            assert panel["budgets"][budget]["mean"][i] == pytest.approx(expected.mean())
            assert panel["budgets"][budget]["sd"][i] == pytest.approx(expected.std(ddof=1))
    assert len(result.figure.axes) == 2
    single = same_budget_comparison(connect(Store(str(root))), STUDY, budget=131072)
    assert "budgets" not in single.data["PushCube-v1"] and len(single.figure.axes) == 1
