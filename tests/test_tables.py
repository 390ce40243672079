import numpy as np
import pyarrow.parquet as pq
import pytest

from pgsim.analysis.stats import mean_and_sd, paired_bootstrap
from pgsim.analysis.tables import MissingEvidence, table_vi, table_vii
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.store.duck import connect, run_query
from pgsim.store.files import Store
from pgsim.workers.run import run_cell

from conftest import write_spec


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tables")
    spec = load_spec(write_spec(folder, methods="[vanilla, pg]", seeds="[0, 1, 2]", budgets="[512]"))
    manifests = {}
    for cell in expand_cells(spec):
        manifests[cell.cell_id] = run_cell(cell.payload(), str(folder / "store"), {d: manifests[d] for d in cell.deps})
    return folder / "store"


def test_table_vii_equals_a_numpy_recomputation(tiny_store):
    rows = [row for path in (tiny_store / "episodes").rglob("*.parquet")
            for row in pq.read_table(path).to_pylist()
            for row in [{**row, "family": path.parent.name.split("=")[1]}]]
    table = table_vii(connect(Store(str(tiny_store))))
    assert [row[1] for row in table.rows] == ["Vanilla RL", "PG-SimRL"]
    for method, label in (("vanilla", "Vanilla RL"), ("pg", "PG-SimRL")):
        source, shift, worst = [], [], []
        for seed in (0, 1, 2):
            mine = [r for r in rows if r["method"] == method and r["seed"] == seed]
            source.append(np.mean([r["success_once"] for r in mine if r["family"] == "nominal"]))
            per_variant = {}
            for r in mine:
                if r["family"] == "action_shift":
                    per_variant.setdefault(r["variant"], []).append(r["success_once"])
            assert len(per_variant) == 5
            shift.append(np.mean([np.mean(v) for v in per_variant.values()]))
            worst.append(min(np.mean(v) for v in per_variant.values()))
        expected = [f"{100 * m:.1f} ± {100 * s:.1f}" for m, s in map(mean_and_sd, (source, shift, worst))]
        row = next(r for r in table.rows if r[1] == label)
        assert row[3] == "0,1,2" and row[4:] == expected


def test_seed_summary_view_is_queryable(tiny_store):
    con = connect(Store(str(tiny_store)))
    result = run_query(con, "SELECT count(*) AS n, min(shift_variants) AS v FROM seed_summary").to_pylist()
    assert result == [{"n": 6, "v": 5}]


def test_missing_inputs_are_named_not_zeros(tmp_path):
    con = connect(Store(str(tmp_path)))
    with pytest.raises(MissingEvidence, match="Table VII needs nominal and action_shift"):
        table_vii(con)
    with pytest.raises(MissingEvidence, match="Table VI needs"):
        table_vi(con)


def plain_paired_bootstrap(a, b, n, confidence, rng):
    means = []
    for _ in range(n):
        picks = rng.integers(0, len(a), size=len(a))
        means.append(sum(a[i] - b[i] for i in picks) / len(a))
    tail = (1 - confidence) / 2
    return np.quantile(means, [tail, 1 - tail]), np.mean(np.array(means) > 0)


def test_paired_bootstrap_matches_plain_loop_and_hand_cases():
    a, b = np.array([0.6, 0.7, 0.2, 0.9, 0.5]), np.array([0.1, 0.3, 0.3, 0.4, 0.2])
    fast = paired_bootstrap(a, b, 2000, rng=np.random.default_rng(3))
    (low, high), positive = plain_paired_bootstrap(a, b, 2000, 0.95, np.random.default_rng(3))
    assert (fast.low, fast.high, fast.prob_positive) == pytest.approx((low, high, positive))
    assert fast.mean_delta == pytest.approx(0.32)
    assert fast.low <= fast.mean_delta <= fast.high
    constant = paired_bootstrap([1.0, 1.0], [0.5, 0.5], 100, rng=np.random.default_rng(0))
    assert (constant.low, constant.high, constant.prob_positive) == (0.5, 0.5, 1.0)
    with pytest.raises(ValueError, match="equal length"):
        paired_bootstrap([1.0], [1.0, 2.0], rng=np.random.default_rng(0))


def test_mean_and_sd_uses_sample_sd():
    assert mean_and_sd([1.0, 3.0]) == pytest.approx((2.0, np.sqrt(2.0)))
