"""The per-seed aggregate views: their SQL builders by exact strings, their rows on a hand-built store with
hand-computed answers, and the temp tables `pgsim tables` materializes from the same SQL."""

import numpy as np
import pytest

from pgsim.analysis.tables import MATERIALIZED_PREFIX, materialize_aggregates, table_vii
from pgsim.schema.cells import Cell
from pgsim.schema.tables import EPISODES
from pgsim.schema.views import (
    AGGREGATE_SELECTS,
    AGGREGATE_VIEWS,
    aggregate_select_sql,
    aggregate_view_sql,
    materialized_aggregate_sql,
)
from pgsim.store.duck import connect, run_query
from pgsim.store.files import Store


def test_aggregate_sql_builders_exactly():
    assert list(AGGREGATE_VIEWS) == ["variant_success", "family_success", "seed_summary", "seed_effort"]
    assert aggregate_select_sql("family_success", {"variant_success": "vs"}) == (
        'SELECT study, task, method, cost, "lambda", dr, cost_scale, seed, budget, train_cell_id, run_id, family,\n'
        "       count(*) AS variants,\n"
        "       sum(episodes) AS episodes,\n"
        "       list_avg(list(success ORDER BY variant)) AS success,\n"
        "       min(success) AS worst,\n"
        "       list_avg(list(stable_success ORDER BY variant)) AS stable_success\n"
        "FROM vs\n"
        'GROUP BY study, task, method, cost, "lambda", dr, cost_scale, seed, budget, train_cell_id, run_id, family')
    assert aggregate_view_sql("seed_summary") == AGGREGATE_VIEWS["seed_summary"]
    assert AGGREGATE_VIEWS["seed_summary"].startswith("CREATE OR REPLACE VIEW seed_summary AS\nSELECT ")
    assert AGGREGATE_VIEWS["seed_summary"].splitlines()[-2] == "FROM variant_success"
    materialized = materialized_aggregate_sql("seed_effort", "p_")
    assert materialized.startswith("CREATE OR REPLACE TEMP TABLE p_seed_effort AS\nSELECT ")
    assert "\nFROM p_variant_success\nWHERE family = 'nominal'\n" in materialized
    assert "FROM episodes\n" in materialized_aggregate_sql("variant_success", "p_")  # the store's view, not a copy
    assert ("list_sum(list(action_l1 * episodes ORDER BY variant)) / sum(episodes) FILTER (WHERE action_l1 IS NOT "
            "NULL) AS action_l1" in AGGREGATE_SELECTS["seed_effort"])
    assert ("list_avg(list(success ORDER BY variant) FILTER (WHERE family = 'action_shift')) AS shift_avg"
            in AGGREGATE_SELECTS["seed_summary"])


@pytest.mark.slow  # ~15 s: a store of many parts read over fresh connections
def test_aggregates_are_bit_identical_across_connections(tmp_path):
    """Float means are summed in a fixed order: DuckDB's parallel avg() differed in the last bit between runs on
    the same files (seen as a flaky verdict), which can move a bootstrap interval's end across zero."""
    from pgsim.store.synthetic import write_synthetic_store

    write_synthetic_store(str(tmp_path), tasks=["PushCube-v1"], seeds=range(5), episodes=7,
                          rng=np.random.default_rng(2))
    results = []
    for _ in range(6):
        con = connect(Store(str(tmp_path)))  # DuckDB's default: one thread per core
        results.append({view: con.execute(f"SELECT * FROM {view} ORDER BY ALL").fetchall()
                        for view in ("variant_success", "family_success", "seed_summary", "seed_effort")})
    assert all(result == results[0] for result in results[1:])
    # and the ordered means equal numpy's left-to-right mean of the same per-variant values
    con = connect(Store(str(tmp_path)))
    rows = con.execute("SELECT train_cell_id, variant, success FROM variant_success WHERE family = 'action_shift' "
                       "ORDER BY train_cell_id, variant").fetchall()
    summary = dict(con.execute("SELECT train_cell_id, shift_avg FROM seed_summary").fetchall())
    for cell in summary:
        values = [success for cell_id, _, success in rows if cell_id == cell]
        total = 0.0
        for value in values:
            total += value
        assert summary[cell] == total / len(values)


def episode(seed, family, variant, success, stable=False, l1=1.0, **extra):
    row = {field.name: None for field in EPISODES}
    row.update({"cell_id": f"c-{seed}-{family}", "train_cell_id": f"t{seed}", "run_id": f"r{seed}", "task": "T",
                "method": "pg", "cost": "norm", "lambda": 0.05, "dr": None, "seed": seed, "budget": 100,
                "family": family, "variant": variant, "episode": 0, "success_once": success,
                "stable_success": stable, "action_l1": l1, **extra})
    return row


@pytest.fixture(scope="module")
def hand_store(tmp_path_factory):
    """Seed 0: nominal 2 of 4 (1 stable, L1 1-4); action_shift a 1/2, b 0/2, c 2/2. Seed 1: nominal in two
    variants, 1/1 (L1 1) and 0/3 (L1 3 each), and no action_shift. Seed 2: nominal of the toy with exploit flags."""
    store = Store(str(tmp_path_factory.mktemp("views") / "store"))
    store.write_part("episodes", [episode(0, "nominal", "nominal", s, st, l1) for s, st, l1 in
                                  ((True, True, 1.0), (True, False, 2.0), (False, False, 3.0), (False, False, 4.0))],
                     "c-0-nominal")
    store.write_part("episodes", [episode(0, "action_shift", v, s) for v, s in
                                  (("a", True), ("a", False), ("b", False), ("b", False), ("c", True), ("c", True))],
                     "c-0-action_shift")
    store.write_part("episodes", [episode(1, "nominal", "n1", True, l1=1.0)]
                     + [episode(1, "nominal", "n2", False, l1=3.0) for _ in range(3)], "c-1-nominal")
    store.write_part("episodes", [episode(2, "nominal", "nominal", s, exploit=e, plausible=p) for s, e, p in
                                  ((True, True, False), (True, False, True), (False, False, False))], "c-2-nominal")
    store.add_study_cells("s", [Cell(cell_id, "replay", {}) for cell_id in
                                ("c-0-nominal", "c-0-action_shift", "c-1-nominal", "c-2-nominal")])
    return store


def rows(con, sql):
    return run_query(con, sql).to_pylist()


def test_views_hand_computed(hand_store):
    con = connect(hand_store)
    nominal = rows(con, "SELECT seed, variant, episodes, success, stable_success, stable_successes, action_l1, "
                        "torque_abs FROM variant_success WHERE family = 'nominal' ORDER BY seed, variant")
    assert nominal[0] == {"seed": 0, "variant": "nominal", "episodes": 4, "success": 0.5, "stable_success": 0.25,
                          "stable_successes": 1, "action_l1": 2.5, "torque_abs": None}
    assert [(r["seed"], r["variant"], r["success"]) for r in nominal[1:]] == [(1, "n1", 1.0), (1, "n2", 0.0),
                                                                              (2, "nominal", 2 / 3)]
    (family,) = rows(con, "SELECT variants, episodes, success, worst FROM family_success "
                          "WHERE family = 'action_shift'")
    assert family == {"variants": 3, "episodes": 6, "success": 0.5, "worst": 0.0}
    summary = rows(con, "SELECT seed, source, shift_avg, worst_shift, shift_variants, cost, \"lambda\" "
                        "FROM seed_summary ORDER BY seed")
    assert summary[0] == {"seed": 0, "source": 0.5, "shift_avg": 0.5, "worst_shift": 0.0, "shift_variants": 3,
                          "cost": "norm", "lambda": 0.05}
    assert summary[1] == {"seed": 1, "source": 0.5, "shift_avg": None, "worst_shift": None, "shift_variants": 0,
                          "cost": "norm", "lambda": 0.05}  # the mean over its two nominal variants
    effort = rows(con, "SELECT seed, episodes, source, stable_successes, action_l1, torque_abs, exploit, plausible "
                       "FROM seed_effort ORDER BY seed")
    assert effort[0] == {"seed": 0, "episodes": 4, "source": 0.5, "stable_successes": 1, "action_l1": 2.5,
                         "torque_abs": None, "exploit": None, "plausible": None}
    # seed 1: means over its four episodes, not over its two variants
    assert effort[1]["source"] == pytest.approx(0.25) and effort[1]["action_l1"] == pytest.approx(2.5)
    assert effort[2]["exploit"] == pytest.approx(1 / 3) and effort[2]["plausible"] == pytest.approx(1 / 3)


def test_materialized_tables_equal_the_views(hand_store):
    con = connect(hand_store)
    materialize_aggregates(con)
    materialize_aggregates(con)  # once per connection
    (count,) = con.execute("SELECT count(*) FROM duckdb_tables() WHERE temporary AND starts_with(table_name, ?)",
                           [MATERIALIZED_PREFIX]).fetchone()
    assert count == len(AGGREGATE_SELECTS)
    for name in AGGREGATE_SELECTS:
        view = con.execute(f"SELECT * FROM {name} ORDER BY ALL").fetchall()
        table = con.execute(f"SELECT * FROM {MATERIALIZED_PREFIX}{name} ORDER BY ALL").fetchall()
        assert view == table and view, name


def test_tables_need_no_aggregate_views(hand_store):
    con = connect(hand_store, aggregate_views=False)
    views = {name for (name,) in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()}
    assert "episodes" in views and not views & set(AGGREGATE_SELECTS)
    table = table_vii(con)  # reads the temp tables it materializes
    assert table.rows == [["T", "PG-SimRL", 100, "0", "50.0", "50.0", "0.0"]]


def test_views_show_the_selected_study_and_share_cells_between_studies(tmp_path):
    """Stored rows name no study: study a has cells shared + a-only, study b shared + b-only. Each study's views
    hold its cells with `study` filled; with no study selected every study's rows are there, a shared cell's once
    under each study, and the per-seed aggregates of a shared cell are the same in both."""
    store = Store(str(tmp_path))
    for cell_id, seed, wins in (("shared", 0, (True, False)), ("a-only", 1, (True, True)), ("b-only", 2, (False,))):
        store.write_part("episodes", [{**episode(seed, "nominal", "nominal", won), "cell_id": cell_id, "episode": i}
                                      for i, won in enumerate(wins)], cell_id)
    store.write_part("train_log", [{"cell_id": "t0", "run_id": "r0", "task": "T", "method": "pg", "seed": 0,
                                    "iteration": 0, "step": 1}], "t0")
    store.add_study_cells("a", [Cell("shared", "replay", {}), Cell("a-only", "replay", {}), Cell("t0", "train", {})])
    store.add_study_cells("b", [Cell("shared", "replay", {}), Cell("b-only", "replay", {})])
    ledger = [{"cell_id": cell_id, "study": "", "kind": "replay", "status": "done", "attempts": 1}
              for cell_id in ("shared", "a-only", "b-only", "stray")]

    a = connect(store, ledger, study="a")
    assert rows(a, "SELECT study, cell_id, count(*) AS n FROM episodes GROUP BY ALL ORDER BY ALL") == [
        {"study": "a", "cell_id": "a-only", "n": 2}, {"study": "a", "cell_id": "shared", "n": 2}]
    assert rows(a, "SELECT study, cell_id FROM train_log") == [{"study": "a", "cell_id": "t0"}]
    assert rows(a, "SELECT study, cell_id FROM cells ORDER BY cell_id") == [{"study": "a", "cell_id": "a-only"},
                                                                           {"study": "a", "cell_id": "shared"}]
    assert rows(a, "SELECT study, count(*) AS n FROM study_cells GROUP BY ALL ORDER BY ALL") == [
        {"study": "a", "n": 3}, {"study": "b", "n": 2}]  # every study, whichever is selected
    b = connect(store, ledger, study="b")
    assert rows(b, "SELECT count(*) AS n FROM train_log") == [{"n": 0}]
    shared_source = "SELECT source FROM seed_effort WHERE seed = 0"
    assert rows(a, shared_source) == rows(b, shared_source) == [{"source": 0.5}]

    every = connect(store, ledger)
    assert rows(every, "SELECT study, count(*) AS n FROM episodes GROUP BY ALL ORDER BY ALL") == [
        {"study": "a", "n": 4}, {"study": "b", "n": 3}]
    assert rows(every, "SELECT study, seed, source FROM seed_effort ORDER BY ALL") == [
        {"study": "a", "seed": 0, "source": 0.5}, {"study": "a", "seed": 1, "source": 1.0},
        {"study": "b", "seed": 0, "source": 0.5}, {"study": "b", "seed": 2, "source": 0.0}]
    assert rows(every, "SELECT study, cell_id FROM cells ORDER BY ALL") == [
        {"study": "a", "cell_id": "a-only"}, {"study": "a", "cell_id": "shared"}, {"study": "b", "cell_id": "b-only"},
        {"study": "b", "cell_id": "shared"}, {"study": None, "cell_id": "stray"}]  # in no study: study NULL


def view_sql(con, name: str) -> str:
    ((sql,),) = con.execute("SELECT sql FROM duckdb_views() WHERE view_name = ?", [name]).fetchall()
    return sql


def test_a_study_that_holds_every_part_needs_no_join(tmp_path):
    """Parts are named by their cell's id, so when every part's cell is the study's, the view reads the parts
    with no semi-join; one stray part (a cell the study does not have) brings the join back, and its rows stay out."""
    store = Store(str(tmp_path))
    store.write_part("episodes", [episode(0, "nominal", "nominal", True)], "c-0-nominal")
    store.add_study_cells("s", [Cell("c-0-nominal", "replay", {})])
    con = connect(store, study="s")
    assert "study_cells" not in view_sql(con, "episodes") and "study_cells" in view_sql(con, "cells")
    assert rows(con, "SELECT study, cell_id FROM episodes") == [{"study": "s", "cell_id": "c-0-nominal"}]
    store.write_part("episodes", [episode(1, "nominal", "nominal", False)], "c-1-nominal")
    con = connect(store, study="s")
    assert "study_cells" in view_sql(con, "episodes")
    assert rows(con, "SELECT study, cell_id FROM episodes") == [{"study": "s", "cell_id": "c-0-nominal"}]


def test_pgsim_query_help_names_every_public_view(tmp_path):
    """`pgsim query --help` lists what SQL can name: every view a store connection makes but the internal ones
    (a leading underscore), so a view added to the store is not left out of the help."""
    from pgsim.orchestrator.cli_results import QUERY_HELP

    con = connect(Store(str(tmp_path)), [])
    views = [name for (name,) in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()
             if not name.startswith("_")]
    assert {"episodes", "visual_costs", "embeddings", "manifolds", "cells", "study_cells", "seed_effort"} <= set(views)
    named = set(QUERY_HELP.rstrip(".").replace(",", " ").split())
    assert [view for view in views if view not in named] == []
