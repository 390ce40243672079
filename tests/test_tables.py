"""The paper's tables against independent recomputations from the raw Parquet rows (pyarrow + numpy + scipy, not
the views' SQL), on synthetic stores with the real schemas and layout and on a tiny real toy store."""

import ast
import csv
import importlib
import io
import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.stats
from conftest import run_in_process, write_spec
from typer.testing import CliRunner

from pgsim.analysis import vocabulary
from pgsim.analysis.render import tex_escape
from pgsim.analysis.stats import mean_and_sd, paired_bootstrap
from pgsim.analysis.tables import (
    TABLES,
    MissingEvidence,
    TableResult,
    UnknownBudget,
    check_budget,
    largest_budget,
    study_budgets,
    table_i,
    table_ii,
    table_iii,
    table_ix,
    table_vi,
    table_vii,
    table_viii,
    table_x,
    table_xi,
    table_xii,
    table_xiv,
    table_xv,
    table_xvi,
    table_xvii,
    table_xxi,
)
from pgsim.analysis.vocabulary import (
    FAMILY_LABELS,
    FAMILY_SHORT_LABELS,
    PAPER_TASKS,
    SHORT_METHOD_LABELS,
    STRICT_FAMILIES,
)
from pgsim.orchestrator.cli import app
from pgsim.schema.cells import expand_cells
from pgsim.schema.registry import FAMILIES, METHODS
from pgsim.schema.spec import load_spec
from pgsim.store.duck import connect, run_query
from pgsim.store.files import Store
from pgsim.store.synthetic import SYNTHETIC_METHODS, write_synthetic_store

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
METHOD = {m["name"]: m for m in SYNTHETIC_METHODS}
ONE_DECIMAL = 0.05 + 1e-6  # a printed .1f value is within this of the exact one
TWO_DECIMALS = 0.005 + 1e-6


# -- stores -------------------------------------------------------------------------------------------------------
def run_recorded(spec_path: Path, store_root: Path) -> None:
    """Run a spec's cells in this process into a store that records the study first, as `pgsim run` does (the
    views show a study's cells only, and a store with cells but no record is refused as predating the cell pool)."""
    spec = load_spec(spec_path)
    Store(str(store_root)).record_study(spec.study, spec_path.read_text(), str(spec_path), expand_cells(spec))
    run_in_process(spec, store_root)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tables")
    run_recorded(write_spec(folder, methods="[vanilla, pg]", seeds="[0, 1, 2]", budgets="[512]"), folder / "store")
    return folder / "store"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """The paper's grid in miniature: 3 tasks x 9 methods x seeds 0-3 x all 7 families, 4 episodes a variant."""
    root = tmp_path_factory.mktemp("synthetic") / "store"
    write_synthetic_store(str(root), seeds=range(4), episodes=4, stable_rate=0.25, rng=np.random.default_rng(7))
    return root, Reference(root)


@pytest.fixture(scope="module")
def grid_store(tmp_path_factory):
    """Two studies, three budgets: alpha (Push, Pull; 4 methods; 65k and 262k) and beta (Push; pg, energy; 131k)."""
    root = tmp_path_factory.mktemp("grids") / "store"
    four = [METHOD[m] for m in ("vanilla", "pg", "l1", "energy")]
    write_synthetic_store(str(root), study="alpha", tasks=["PushCube-v1", "PullCube-v1"], methods=four,
                          seeds=range(3), budgets=(65536, 262144), families=("nominal", "action_shift"), episodes=4,
                          rng=np.random.default_rng(1))
    write_synthetic_store(str(root), study="beta", tasks=["PushCube-v1"], methods=[METHOD["pg"], METHOD["energy"]],
                          seeds=range(3), budgets=(131072,), families=("nominal", "action_shift"), episodes=4,
                          rng=np.random.default_rng(2))
    return root, Reference(root)


MILD_DR = {"name": "dr(dr=0.9-1.1,n=0.02)", "cost": "none", "lambda": 0.0, "dr": {"scale": [0.9, 1.1], "noise": 0.02}}
MY_NORM = {"name": "my-norm", "cost": "norm", "lambda": 0.05, "dr": None}


@pytest.fixture(scope="module")
def partial_store(tmp_path_factory):
    """Push: pg, energy, a mild DR; Pull: energy, l1 and `my-norm` (the action norm at 0.05 under another name)."""
    root = tmp_path_factory.mktemp("partial") / "store"
    common = dict(study="partial", seeds=range(3), families=("nominal", "action_shift"), episodes=4)
    write_synthetic_store(str(root), tasks=["PushCube-v1"], methods=[METHOD["pg"], METHOD["energy"], MILD_DR],
                          rng=np.random.default_rng(3), **common)
    write_synthetic_store(str(root), tasks=["PullCube-v1"], methods=[METHOD["energy"], METHOD["l1"], MY_NORM],
                          rng=np.random.default_rng(4), **common)
    return root, Reference(root)


def con_of(root) -> object:
    return connect(Store(str(root)))


# -- an independent reference: raw Parquet rows, numpy means ---------------------------------------------------
class Reference:
    """Per-seed values recomputed from every episode row of the store's Parquet parts."""

    def __init__(self, root: Path):
        columns = ["cell_id", "method", "cost", "lambda", "dr", "seed", "budget", "variant", "success_once",
                   "stable_success", "action_l1", "action_energy", "action_delta", "torque_abs", "torque_power"]
        studies = defaultdict(set)  # cell_id -> the studies that record it (study_cells parts, read directly)
        for path in Path(root, "study_cells").rglob("*.parquet"):
            for cell_id in pq.read_table(path, columns=["cell_id"], partitioning=None).column("cell_id").to_pylist():
                studies[cell_id].add(path.parent.name.split("=", 1)[1])
        self.variants = defaultdict(list)  # (study, budget, task, method, seed, family, variant) -> [episode rows]
        for path in Path(root, "episodes").rglob("*.parquet"):
            partition = dict(part.split("=", 1) for part in path.relative_to(Path(root, "episodes")).parts[:-1])
            data = pq.read_table(path, columns=columns, partitioning=None).to_pydict()
            for index in range(len(data["seed"])):
                row = {name: data[name][index] for name in columns}
                for study in studies[row["cell_id"]]:
                    key = (study, row["budget"], partition["task"], row["method"], row["seed"], partition["family"],
                           row["variant"])
                    self.variants[key].append(row)

    def variant_success(self, key) -> float:
        return float(np.mean([r["success_once"] for r in self.variants[key]]))

    def per_seed(self, study, budget, task, method, family) -> dict[int, dict[str, float]]:
        """{seed: {variant: success}} of one method on one family."""
        out = defaultdict(dict)
        for key in self.variants:
            if key[:4] == (study, budget, task, method) and key[5] == family:
                out[key[4]][key[6]] = self.variant_success(key)
        return dict(out)

    def shift(self, study, budget, task, method) -> dict[int, tuple[float, float, float]]:
        """{seed: (source, shift avg, worst shift)}"""
        nominal = self.per_seed(study, budget, task, method, "nominal")
        shifted = self.per_seed(study, budget, task, method, "action_shift")
        return {seed: (nominal[seed]["nominal"], float(np.mean(list(shifted[seed].values()))),
                       min(shifted[seed].values())) for seed in nominal if seed in shifted}

    def family(self, study, budget, task, method, family) -> dict[int, float]:
        return {seed: float(np.mean(list(v.values())))
                for seed, v in self.per_seed(study, budget, task, method, family).items()}

    def nominal_rows(self, study, budget, task, method) -> dict[int, list[dict]]:
        out = defaultdict(list)
        for key, rows in self.variants.items():
            if key[:4] == (study, budget, task, method) and key[5] == "nominal":
                out[key[4]].extend(rows)
        return dict(out)

    def methods(self, study, budget, task) -> list[str]:
        return sorted({key[3] for key in self.variants if key[:3] == (study, budget, task)})


S, B = "synthetic", 131072  # the synthetic fixture's one grid


def number(text: str) -> float:
    return float(text.split()[0])


def pm(text: str) -> tuple[float, float]:
    mean, _, sd = text.partition(" ± ")
    return float(mean), float(sd)


def interval(text: str) -> tuple[float, float, float]:
    match = re.fullmatch(r"([+-]\d+\.\d) \[([+-]\d+\.\d), ([+-]\d+\.\d)\]", text)
    assert match, text
    return tuple(float(x) for x in match.groups())


def close(printed: float, fraction: float, tolerance: float = ONE_DECIMAL, scale: float = 100.0) -> bool:
    return abs(printed - scale * fraction) <= tolerance


def by_column(table: TableResult) -> list[dict]:
    return [dict(zip(table.columns, row)) for row in table.rows]


def mean_of(values) -> float:
    return float(np.mean(list(values)))


# -- Table VI and VII (kept from the first analysis issue) ---------------------------------------------------------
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


def test_table_vi_equals_an_episode_recomputation(tiny_store):
    rows = [row for path in (tiny_store / "episodes").rglob("family=nominal/*.parquet")
            for row in pq.read_table(path).to_pylist()]
    table = table_vi(connect(Store(str(tiny_store))))
    assert [row[0] for row in table.rows] == ["Vanilla RL", "PG-SimRL"]
    for method, label in (("vanilla", "Vanilla RL"), ("pg", "PG-SimRL")):
        mine = [r for r in rows if r["method"] == method]
        assert all(r["exploit"] is not None for r in mine)
        expected = [len({r["seed"] for r in mine}), len(mine)] + [
            100 * np.mean([bool(r[c]) for r in mine]) for c in ("success_once", "stable_success", "exploit",
                                                                 "plausible")]
        row = next(r for r in table.rows if r[0] == label)
        assert row[1:3] == expected[:2] and row[3:] == pytest.approx(expected[2:], abs=1e-9)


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
    for name, table in TABLES.items():
        if name in ("VI", "VII"):
            continue
        with pytest.raises(MissingEvidence, match=f"^Table {name} needs .*the store has no "):
            table(con)


# -- the action-shift grid ------------------------------------------------------------------------------------
def test_table_i_best_baseline_pg_energy_and_bootstrap(synthetic):
    root, ref = synthetic
    table = table_i(con_of(root))
    assert [row["Task"] for row in by_column(table)] == list(PAPER_TASKS)
    assert table.title.endswith("(synthetic, 131,072 steps)")
    for row in by_column(table):
        shift = {m: {s: v[1] for s, v in ref.shift(S, B, row["Task"], m).items()}
                 for m in ("vanilla", "smooth", "dr", "pg", "energy")}
        means = {m: mean_of(v.values()) for m, v in shift.items()}
        best = max(("vanilla", "smooth", "dr"), key=means.get)
        assert row["Best original non-PG"].endswith(f"({SHORT_METHOD_LABELS[best]})")
        assert close(number(row["Best original non-PG"]), means[best])
        assert close(number(row["PG action norm"]), means["pg"])
        assert close(number(row["Action energy"]), means["energy"])
        seeds = sorted(shift["pg"])
        assert seeds == [0, 1, 2, 3]
        expected = paired_bootstrap([shift["energy"][s] for s in seeds], [shift["pg"][s] for s in seeds], 10_000,
                                    rng=np.random.default_rng(0))
        delta, low, high = interval(row["Energy − PG"])
        assert close(delta, means["energy"] - means["pg"])
        assert close(low, expected.low) and close(high, expected.high) and low <= delta <= high


def test_table_ii_mean_sd_and_takeaway(synthetic):
    root, ref = synthetic
    for row in by_column(table_ii(con_of(root))):
        stats = {}
        for method, column in (("pg", "PG norm"), ("l1", "Action L1"), ("energy", "Squared energy")):
            values = [v[1] for v in ref.shift(S, B, row["Task"], method).values()]
            mean, sd = np.mean(values), np.std(values, ddof=1)
            printed_mean, printed_sd = pm(row[column])
            assert close(printed_mean, mean) and close(printed_sd, sd)
            stats[method] = (mean, sd)
        best = max(stats, key=lambda m: stats[m][0])
        label = {"pg": "PG norm", "l1": "L1", "energy": "Energy"}[best]
        noisy = stats[best][1] > 0.5 * stats[best][0]
        assert row["Main takeaway"] == f"{label} best" + (", high variance" if noisy else "")


def test_table_viii_tells_methods_apart_by_cost_and_lambda(synthetic, partial_store):
    root, ref = synthetic
    table = table_viii(con_of(root))
    assert table.columns == ["Task", "PG norm", "Action L1", "Energy 0.02", "Energy 0.05", "Energy 0.10"]
    for row in by_column(table):
        for column, method in (("PG norm", "pg"), ("Action L1", "l1"), ("Energy 0.02", "energy@0.02"),
                               ("Energy 0.05", "energy"), ("Energy 0.10", "energy@0.1")):
            values = [v[1] for v in ref.shift(S, B, row["Task"], method).values()]
            mean, sd = pm(row[column])
            assert close(mean, np.mean(values)) and close(sd, np.std(values, ddof=1))
    # `my-norm` is the action norm at 0.05 under another name: it fills the PG norm column of PullCube
    root, ref = partial_store
    table = table_viii(con_of(root))
    (row,) = by_column(table)
    assert row["Task"] == "PullCube-v1" and table.columns[-1] == "Energy 0.05"
    values = [v[1] for v in ref.shift("partial", B, "PullCube-v1", "my-norm").values()]
    assert close(pm(row["PG norm"])[0], np.mean(values))
    assert "not shown: no l1 (λ=0.05) episodes for PushCube-v1 (seeds 0-2 of norm (λ=0.05), seeds 0-2 of energy " \
           "(λ=0.05) are there)" in table.notes
    assert any("energy at λ = 0.05 only" in note for note in table.notes)


def test_table_x_paired_bootstrap(synthetic):
    root, ref = synthetic
    table = table_x(con_of(root))
    assert table.rows == table_x(con_of(root)).rows  # a fixed generator seed: the same intervals every run
    for row in by_column(table):
        energy = {s: v[1] for s, v in ref.shift(S, B, row["Task"], "energy").items()}
        pg = {s: v[1] for s, v in ref.shift(S, B, row["Task"], "pg").items()}
        seeds = sorted(energy)
        expected = paired_bootstrap([energy[s] for s in seeds], [pg[s] for s in seeds], 10_000,
                                    rng=np.random.default_rng(0))
        assert row["Baseline"] == "PG-SimRL" and row["Seeds"] == "0-3"
        assert close(number(row["Action energy shift"]), mean_of(energy.values()))
        assert close(number(row["Base shift"]), mean_of(pg.values()))
        delta, low, high = interval(row["Δ [95% CI]"])
        assert close(delta, expected.mean_delta) and close(low, expected.low) and close(high, expected.high)
        assert close(float(row["P(Δ > 0)"]), expected.prob_positive)


def test_table_xxi_dr_settings_by_their_dr_column(synthetic, partial_store):
    root, ref = synthetic
    table = table_xxi(con_of(root))
    assert [row["Method"] for row in by_column(table)] == ["Domain rand.(0.8-1.2,n=0.05)"] * 3
    for row in by_column(table):
        values = list(ref.shift(S, B, row["Task"], "dr").values())
        assert row["Seeds"] == "0,1,2,3"
        for index, column in enumerate(("Source", "Shift avg.", "Worst shift")):
            column_values = [v[index] for v in values]
            mean, sd = pm(row[column])
            assert close(mean, np.mean(column_values)) and close(sd, np.std(column_values, ddof=1))
    table = table_xxi(con_of(partial_store[0]))
    assert [row[:2] for row in table.rows] == [["PushCube-v1", "Domain rand.(0.9-1.1,n=0.02)"]]
    assert table.notes == ["not shown: no DR-only episodes for PullCube-v1"]


def test_tables_xvi_xvii_use_the_largest_budget(grid_store):
    root, ref = grid_store
    con = con_of(root)
    table = table_xvi(con)
    assert "262,144 steps" in table.title
    assert [row["Task"] for row in by_column(table)] == ["PushCube-v1", "PullCube-v1"]  # beta has no 262k
    regret = by_column(table_xvii(con))
    for row in by_column(table):
        methods = ref.methods("alpha", 262144, row["Task"])
        means = np.array([np.mean(list(ref.shift("alpha", 262144, row["Task"], m).values()), axis=0)
                          for m in methods])
        for column, (i, j) in (("Source-shift ρ", (0, 1)), ("Source-worst ρ", (0, 2)), ("Shift-worst ρ", (1, 2))):
            rho = scipy.stats.spearmanr(means[:, i], means[:, j]).statistic
            assert row[column] == ("n/a" if np.isnan(rho) else f"{rho:.2f}")
        for column, k in (("Source top", 0), ("Shift top", 1), ("Worst top", 2)):
            tops = {SHORT_METHOD_LABELS[m] for m, v in zip(methods, means[:, k]) if v == means[:, k].max()}
            assert set(row[column].split("/")) == tops
        for k, metric in ((1, "Shifted avg."), (2, "Worst shift")):
            tied = [i for i in range(len(methods)) if means[i, 0] == means[:, 0].max()]
            pick = min(tied, key=lambda i: means[i, k])
            mine = next(r for r in regret if r["Task"] == row["Task"] and r["Metric"] == metric)
            assert mine["Source pick"].split(" ")[0] == SHORT_METHOD_LABELS[methods[pick]]
            best = [SHORT_METHOD_LABELS[m] for m, v in zip(methods, means[:, k]) if v == means[:, k].max()]
            assert mine["Oracle"] in best
            assert close(float(mine["Source %"]), means[pick, 0]) and close(float(mine["Selected %"]), means[pick, k])
            assert close(float(mine["Regret pp"]), means[:, k].max() - means[pick, k])
    with pytest.raises(MissingEvidence, match="fewer than 3 methods .* for PushCube-v1 \\(only pg and energy\\)"):
        table_xvi(con, "beta")


# -- strict replay --------------------------------------------------------------------------------------------
def test_table_iii_counts_wins_over_six_strict_families(synthetic):
    root, ref = synthetic
    for row in by_column(table_iii(con_of(root))):
        methods = ("pg", "energy", "l1")
        wins, ties = dict.fromkeys(methods, 0), 0
        for family in STRICT_FAMILIES:
            means = {m: mean_of(ref.family(S, B, row["Task"], m, family).values()) for m in methods}
            leaders = [m for m in methods if means[m] == max(means.values())]
            if len(leaders) == 1:
                wins[leaders[0]] += 1
            else:
                ties += 1
        assert [row["PG norm wins"], row["Energy wins"], row["L1 wins"], row["Ties"]] == [
            f"{wins['pg']}/6", f"{wins['energy']}/6", f"{wins['l1']}/6", f"{ties}/6"]
        top = [m for m in methods if wins[m] == max(wins.values())]
        label = {"pg": "PG norm", "energy": "Energy", "l1": "L1"}
        if len(top) == 1 and 2 * wins[top[0]] > 6:
            assert row["Main strict-replay takeaway"] == f"{label[top[0]]} strongest over strict replay"
        elif len(top) == 1:  # the most wins, but not most families: PokeCube's 1 win beside 5 all-zero ties
            assert row["Main strict-replay takeaway"] == (
                f"{label[top[0]]} wins {wins[top[0]]}/6, {ties}/6 tie: no form dominates")
        else:
            assert row["Main strict-replay takeaway"].endswith("no form dominates")


def test_table_ix_per_family_means(synthetic):
    root, ref = synthetic
    table = table_ix(con_of(root))
    assert len(table.rows) == 3 * 6
    assert [row["Target"] for row in by_column(table)[:6]] == [FAMILY_LABELS[f] for f in STRICT_FAMILIES]
    label_to_family = {label: family for family, label in FAMILY_LABELS.items()}
    for row in by_column(table):
        for column, method in (("PG norm", "pg"), ("Action L1", "l1"), ("Energy", "energy")):
            values = ref.family(S, B, row["Task"], method, label_to_family[row["Target"]])
            assert close(float(row[column]), mean_of(values.values()))


def test_table_xi_true_dynamics_best_baseline(synthetic):
    root, ref = synthetic
    table = table_xi(con_of(root))
    assert len(table.rows) == 9
    short_to_family = {FAMILY_SHORT_LABELS[f]: f for f in ("true_friction", "restitution", "geometry")}
    for row in by_column(table):
        family = short_to_family[row["Target"]]
        per_seed = {m: ref.family(S, B, row["Task"], m, family) for m in ("pg", "vanilla", "smooth", "dr")}
        means = {m: mean_of(v.values()) for m, v in per_seed.items()}
        best = max(("vanilla", "smooth", "dr"), key=means.get)
        assert row["Best non-PG"] == SHORT_METHOD_LABELS[best]
        assert close(float(row["PG %"]), means["pg"]) and close(float(row["Base %"]), means[best])
        seeds = sorted(per_seed["pg"])
        expected = paired_bootstrap([per_seed["pg"][s] for s in seeds], [per_seed[best][s] for s in seeds], 10_000,
                                    rng=np.random.default_rng(0))
        delta, low, high = interval(row["Δ pp [95% CI]"])
        assert close(delta, expected.mean_delta) and close(low, expected.low) and close(high, expected.high)


# -- effort and the stable-final-state audit ------------------------------------------------------------------
def test_effort_tables_one_per_task(synthetic):
    root, ref = synthetic
    con = con_of(root)
    for name, task in (("XII", "PushCube-v1"), ("XIII", "PullCube-v1"), ("XIV", "PokeCube-v1")):
        result = TABLES[name](con)
        assert {row["Task"] for row in by_column(result)} == {task}
        assert [row["Method"] for row in by_column(result)] == ["PG-SimRL", "Action L1", "Action energy"]
        assert result.columns[-5:] == ["L1", "Energy", "Δa", "|τ|", "|τ·q̇|"]
        for row, method in zip(by_column(result), ("pg", "l1", "energy")):
            episodes = ref.nominal_rows(S, B, task, method)
            assert row["Seeds"] == "0,1,2,3"
            source = [np.mean([r["success_once"] for r in rows]) for rows in episodes.values()]
            assert close(pm(row["Source"])[0], np.mean(source)) and close(pm(row["Source"])[1], np.std(source, ddof=1))
            for column, field in (("L1", "action_l1"), ("Energy", "action_energy"), ("Δa", "action_delta"),
                                  ("|τ|", "torque_abs"), ("|τ·q̇|", "torque_power")):
                values = [np.mean([r[field] for r in rows]) for rows in episodes.values()]
                mean, sd = pm(row[column])
                assert close(mean, np.mean(values), TWO_DECIMALS, 1) and close(sd, np.std(values, ddof=1),
                                                                               TWO_DECIMALS, 1)


def test_table_xv_stable_audit(synthetic):
    root, ref = synthetic
    for row in by_column(table_xv(con_of(root))):
        task = row["Task"]
        nominal = [r for m in ("pg", "l1", "energy") for rows in ref.nominal_rows(S, B, task, m).values()
                   for r in rows]
        successes = sum(r["stable_success"] for r in nominal)
        assert (row["Stable rows"], row["Stable episodes"], row["Stable successes"]) == (12, 48, successes)
        assert successes > 0  # stable_rate 0.25: the audit counts, it does not assume zero
        assert close(float(row["Stable %"]), successes / len(nominal))
        match = re.fullmatch(r"(\S+) / (.+), seed (\d) \((\d+\.\d)%\)", row["Best strict event row"])
        method = {v: k for k, v in SHORT_METHOD_LABELS.items()}[match[1]]
        family = {v: k for k, v in FAMILY_SHORT_LABELS.items()}[match[2]]
        best = max(v for m in ("pg", "l1", "energy") for f in STRICT_FAMILIES
                   for v in ref.family(S, B, task, m, f).values())
        assert close(float(match[4]), best)
        assert ref.family(S, B, task, method, family)[int(match[3])] == pytest.approx(best)


# -- missing evidence -----------------------------------------------------------------------------------------
def test_missing_tasks_become_notes_and_names(partial_store, tmp_path):
    root, _ = partial_store
    con = con_of(root)
    table = table_x(con)
    assert [row[0] for row in table.rows] == ["PushCube-v1"]
    assert table.notes == ["not shown: no pg episodes for PullCube-v1 (seeds 0-2 of energy are there)"]
    assert "Note: not shown: no pg episodes for PullCube-v1" in table.render("md")
    pull_only = tmp_path / "pull only"
    write_synthetic_store(str(pull_only), study="partial", tasks=["PullCube-v1"], methods=[METHOD["energy"]],
                          seeds=range(5), families=("nominal", "action_shift"), episodes=2)
    with pytest.raises(MissingEvidence) as error:
        table_x(con_of(pull_only))
    assert str(error.value) == ("Table X needs energy and pg (nominal and action_shift replays) on PullCube-v1: the "
                                "store has no pg episodes for PullCube-v1 (seeds 0-4 of energy are there)")
    with pytest.raises(MissingEvidence, match="^Table XIV needs pg, l1 and energy nominal episodes of PokeCube-v1; "
                                              "the store has no PokeCube-v1 episodes$"):
        table_xiv(con)
    effort = table_xii(con)
    assert [row[1] for row in effort.rows] == ["PG-SimRL", "Action energy"]
    assert effort.notes == ["not shown: no l1 nominal episodes for PushCube-v1"]
    with pytest.raises(MissingEvidence) as error:
        table_iii(con)
    assert ("no action_ood, friction_proxy, true_friction, restitution or geometry episodes of pg and energy for "
            "PushCube-v1") in str(error.value)
    with pytest.raises(MissingEvidence, match="no vanilla, smooth or dr episodes for PushCube-v1"):
        table_i(con)
    for name, table in TABLES.items():  # every table either renders or names what it lacks
        try:
            result = table(con)
        except MissingEvidence as exc:
            assert str(exc).startswith(f"Table {name} needs ") and "\n" not in str(exc)
        else:
            assert result.rows and "nan" not in result.render("md").lower()


def test_several_studies_and_budgets_get_their_own_rows(grid_store):
    root, ref = grid_store
    con = con_of(root)
    table = table_x(con)
    assert table.columns[:3] == ["Task", "Study", "Budget"]
    assert [row[:3] for row in table.rows] == [["PushCube-v1", "alpha", 65536], ["PushCube-v1", "alpha", 262144],
                                               ["PushCube-v1", "beta", 131072], ["PullCube-v1", "alpha", 65536],
                                               ["PullCube-v1", "alpha", 262144]]
    row = dict(zip(table.columns, table.rows[2]))
    assert close(number(row["Action energy shift"]),
                 mean_of(v[1] for v in ref.shift("beta", 131072, "PushCube-v1", "energy").values()))
    only_beta = table_x(con, "beta")
    assert only_beta.columns[1] == "Baseline" and only_beta.title.endswith("(beta, 131,072 steps)")
    assert only_beta.rows == [table.rows[2][:1] + table.rows[2][3:]]
    vii = table_vii(con)
    assert vii.columns[:3] == ["Task", "Study", "Method"]
    assert {row[1] for row in vii.rows} == {"alpha", "beta"}


def test_a_budget_shows_that_budget_only(grid_store):
    """What the report relies on: a table given a budget has exactly the rows of that budget that it shows when it
    shows every budget; Tables XVI and XVII are at the budget given."""
    root, _ = grid_store
    con = con_of(root)
    assert study_budgets(con, "alpha") == [65536, 262144] and study_budgets(con, "beta") == [131072]
    assert largest_budget(con, "alpha") == 262144 and largest_budget(con) == 262144
    shown_tables = 0
    for number, table in TABLES.items():
        if number in ("XVI", "XVII"):
            continue
        try:
            every = by_column(table(con, "alpha"))
        except MissingEvidence:
            continue
        shown_tables += 1
        for budget in (65536, 262144):
            one = table(con, "alpha", budget=budget)
            kept = [row for row in every if row["Budget"] == budget]
            if "Budget" not in one.columns:  # one budget: the title says it instead of a column
                assert one.title.endswith(f"(alpha, {budget:,} steps)"), number
                kept = [{k: v for k, v in row.items() if k != "Budget"} for row in kept]
            assert kept and by_column(one) == kept, number
    assert shown_tables >= 8
    for number, table in (("XVI", table_xvi), ("XVII", table_xvii)):
        assert "at budget 65,536 steps" in table(con, "alpha", budget=65536).title
        assert "at the largest budget, 262,144 steps" in table(con, "alpha", budget=262144).title
        assert by_column(table(con, "alpha", budget=262144)) == by_column(table(con, "alpha"))
        assert by_column(table(con, "alpha", budget=65536)) != by_column(table(con, "alpha")), number
    with pytest.raises(MissingEvidence, match="the store has no episodes of study 'beta' at 65,536 steps"):
        table_x(con, "beta", budget=65536)
    with pytest.raises(UnknownBudget) as caught:
        check_budget(con, "alpha", 131072)
    assert str(caught.value) == ("budget 131,072 steps: study 'alpha' has no replay episodes there; it has 65,536 "
                                 "and 262,144 steps (pass one of them to --budget)")
    assert check_budget(con, "beta", 131072) == 131072


# -- rendering ------------------------------------------------------------------------------------------------
def test_render_md_csv_tex():
    table = TableResult("Table Z. a & b_1 50% {x}", ["Task", "|τ|", "Seeds"],
                        [["Push_Cube", "1.0 ± 0.5", "0,1"], ["A&B", 2.5, 3]], ["see λ ≥ 0.05 #1"])
    md = table.render("md")
    assert md.splitlines() == ["**Table Z. a & b_1 50% {x}**", "", "| Task | \\|τ\\| | Seeds |", "|---|---|---|",
                               "| Push_Cube | 1.0 ± 0.5 | 0,1 |", "| A&B | 2.5 | 3 |", "", "Note: see λ ≥ 0.05 #1"]
    assert list(csv.reader(io.StringIO(table.render("csv")))) == [["Task", "|τ|", "Seeds"],
                                                                   ["Push_Cube", "1.0 ± 0.5", "0,1"],
                                                                   ["A&B", "2.5", "3"]]
    assert table.render("tex").splitlines() == [
        "% Table Z. a & b_1 50% {x}",
        r"\begin{tabular}{lrr}", r"\toprule",
        r"Task & \textbar{}$\tau$\textbar{} & Seeds \\", r"\midrule",
        r"Push\_Cube & 1.0 $\pm$ 0.5 & 0,1 \\", r"A\&B & 2.5 & 3 \\", r"\bottomrule",
        r"\multicolumn{3}{l}{\footnotesize see $\lambda$ $\geq$ 0.05 \#1} \\", r"\end{tabular}"]
    assert tex_escape("a\\b~c^d$e%f{g}|τ·q̇|") == (r"a\textbackslash{}b\textasciitilde{}c\textasciicircum{}d\$e\%f"
                                                  r"\{g\}\textbar{}$\tau$$\cdot$$\dot{q}$\textbar{}")
    with pytest.raises(ValueError, match="expected md, csv or tex"):
        table.render("html")


# -- the CLI --------------------------------------------------------------------------------------------------
def invoke(*args):
    return CliRunner().invoke(app, ["tables", *map(str, args)])


def test_cli_only_formats_and_out(synthetic, tmp_path):
    root, _ = synthetic
    result = invoke("--store", root, "--only", "vii, X")
    assert result.exit_code == 0, result.output
    titles = re.findall(r"^\*\*Table ([IVX]+)\.", result.stdout, flags=re.M)
    assert titles == ["VII", "X"]
    assert "| PushCube-v1 | PG-SimRL | 0-3 |" in result.stdout.split("**Table X.")[1]
    result = invoke("--store", root, "--only", "X", "--format", "csv")
    rows = list(csv.reader(io.StringIO(result.stdout.strip())))
    assert rows[0] == table_x(con_of(root)).columns and len(rows) == 4
    out = tmp_path / "tex out"
    result = invoke("--store", root, "--only", "VII,X,XII", "--format", "tex", "--out", out)
    assert result.exit_code == 0, result.output
    paths = [out / f"table-{name}.tex" for name in ("VII", "X", "XII")]
    assert result.stdout.splitlines() == [str(p) for p in paths]
    text = paths[2].read_text()
    assert text.startswith("% Table XII. PushCube-v1") and "\\toprule" in text and "\\end{tabular}" in text
    body = text.split("\n", 1)[1]  # below the title comment
    assert "$\\pm$" in body and "±" not in body
    result = invoke("--store", root, "--only", "VI,VII")  # VI has no toy rows here: named on stderr, no crash
    assert result.exit_code == 0 and "missing evidence: Table VI needs nominal-family episodes" in result.stderr
    assert "**Table VII." in result.stdout


def test_cli_errors_are_one_line(synthetic, tmp_path):
    root, _ = synthetic
    result = invoke("--store", root, "--only", "VII,XCIX")
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        "error: --only 'VII,XCIX': no table XCIX; known tables: I, II, III, VI, VII, VIII, IX, X, XI, XII, XIII, XIV, "
        "XV, XVI, XVII, XVIII, XIX, XX, XXI, XXII"]
    result = invoke("--store", root, "--format", "html")
    assert result.exit_code == 2 and "expected md, csv or tex" in result.stderr
    result = invoke("--store", root, "--study", "nope")
    assert result.exit_code == 2
    assert result.stderr.strip() == (f"error: --study 'nope': store {root} has no study of that name; it holds "
                                     "synthetic")
    (tmp_path / "file").write_text("")
    result = invoke("--store", root, "--out", tmp_path / "file")
    assert result.exit_code == 2 and "is a file" in result.stderr
    result = invoke("--store", tmp_path / "empty")
    assert result.exit_code == 2 and "does not exist" in result.stderr


# -- the vocabulary: one definition of every family set, method order and label ---------------------------------
ANALYSIS_MODULES = tuple(  # every module of analysis/, its sub-packages' included (figures.replay, tables.shift, ...)
    ".".join(path.relative_to(ROOT / "analysis").with_suffix("").parts).removesuffix(".__init__")
    for path in sorted((ROOT / "analysis").rglob("*.py"))
    if path.name != "__init__.py" or path.parent.name != "analysis")
VOCABULARY_NAME = re.compile(r"FAMILIES|LABELS|ORDER|BASELINES|TASKS|_METHOD$|COST_FORMS_COMPARED|NON_PG")


def test_the_vocabulary_says_what_the_paper_says():
    # Table III counts wins over six strict families, nominal strict replay included; Table IX names them so.
    assert STRICT_FAMILIES == ("nominal", "action_ood", "friction_proxy", "true_friction", "restitution",
                               "geometry")
    assert [FAMILY_LABELS[f] for f in STRICT_FAMILIES] == ["Nominal replay", "Action-OOD", "Friction proxy",
                                                           "True friction", "Contact restitution",
                                                           "Dynamic geometry"]
    # The verdict's checklist row asks for the five that shift the simulator: its source row is the nominal one.
    assert vocabulary.STRICT_SHIFT_FAMILIES == tuple(f for f in STRICT_FAMILIES if f != "nominal")
    assert set(vocabulary.TRUE_DYNAMICS_FAMILIES) < set(vocabulary.STRICT_SHIFT_FAMILIES)
    assert vocabulary.CHEAP_CONTROL_BASELINES == ("vanilla", "smooth", "dr", "pg", "l1", "energy")
    # Every registry built-in has its place and labels, and every registry family a label.
    assert set(vocabulary.PAPER_METHOD_ORDER) == set(METHODS)
    for labels in (vocabulary.PAPER_METHOD_LABELS, SHORT_METHOD_LABELS):
        assert set(labels) == set(METHODS)
    assert set(FAMILY_LABELS) == set(FAMILIES) and set(FAMILY_SHORT_LABELS) == set(STRICT_FAMILIES)
    assert vocabulary.method_order(["energy@0.1", "pg", "my-l1", "vanilla", "pg"]) == ["vanilla", "pg", "energy@0.1",
                                                                                      "my-l1"]
    assert sorted(["X-v0", "PokeCube-v1", "PushCube-v1"], key=vocabulary.task_rank) == ["PushCube-v1",
                                                                                        "PokeCube-v1", "X-v0"]


@pytest.mark.parametrize("module_name", ANALYSIS_MODULES)
def test_every_vocabulary_constant_of_a_module_is_the_vocabularys_own(module_name):
    """A module-level family set, method list or label map is the vocabulary's (or the registry's) object itself,
    imported or bound to a second name, never a copy that could drift (tables and verdict once had strict sets of
    six and five entries under one name)."""
    module = importlib.import_module(f"pgsim.analysis.{module_name}")
    from pgsim.schema import registry  # the spec's own names (FAMILIES, METHODS) may be imported from there too

    shared = {id(value) for source in (vocabulary, registry) for name, value in vars(source).items() if name.isupper()}
    for name, value in vars(module).items():
        if name.isupper() and VOCABULARY_NAME.search(name):
            assert id(value) in shared, f"analysis/{module_name}.py defines its own {name}"


@pytest.mark.parametrize("module_name", [name for name in ANALYSIS_MODULES if name != "vocabulary"])
def test_no_module_spells_out_a_family_set_or_a_label_map(module_name):
    """No literal tuple/list/set of three or more family (or method) names, nor a dict keyed by them, outside
    analysis/vocabulary.py: a new copy would be a second definition."""
    names = set(FAMILIES) | set(METHODS)
    source = Path(importlib.import_module(f"pgsim.analysis.{module_name}").__file__).read_text()
    for node in ast.walk(ast.parse(source)):
        items = (node.keys if isinstance(node, ast.Dict) else node.elts
                 if isinstance(node, (ast.Tuple, ast.List, ast.Set)) else [])
        spelled = [item.value for item in items if isinstance(item, ast.Constant) and item.value in names]
        assert len(spelled) < 3, f"analysis/{module_name}.py line {node.lineno} spells out {spelled}"


def test_verdict_tables_and_figures_share_the_named_sets():
    from pgsim.analysis import report, tables, verdict
    from pgsim.analysis.figures import replay as figures
    from pgsim.analysis.report import summaries

    assert tables.STRICT_FAMILIES is figures.STRICT_FAMILIES is vocabulary.STRICT_FAMILIES
    assert verdict.STRICT_SHIFT_FAMILIES is vocabulary.STRICT_SHIFT_FAMILIES
    assert verdict.DEFAULT_BASELINES is vocabulary.CHEAP_CONTROL_BASELINES
    assert tables.FAMILY_LABELS is figures.FAMILY_LABELS is summaries.FAMILY_LABELS is vocabulary.FAMILY_LABELS
    assert figures.label is tables.short_label is vocabulary.short_label
    assert report.VERDICT_METHOD == vocabulary.LEARNED_SAFETY_METHOD
