"""Tables XVIII-XX on synthetic stores whose answers are worked out by hand (store/synthetic.py write_known_store):
the rates and costs of every checkpoint are given, so every pick, regret and probability below is known."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pgsim.analysis.selection import bootstrap_selection
from pgsim.analysis.tables.audit import (
    MissingEvidence,
    attach_audit_settings,
    audit_settings,
    selection_cells,
    table_xix,
    table_xviii,
    table_xx,
)
from pgsim.store.duck import connect
from pgsim.store.files import Store
from pgsim.store.synthetic import KnownCheckpoint, SyntheticAudit, write_known_store, write_synthetic_store

pytestmark = [pytest.mark.slow]

PUSH, TOY = "PushCube-v1", "PointMass1D-v0"
# Per method, per seed: (source, visual cost, action_ood, nominal stable, action_shift average).
# Means: vanilla source 50 cost 1.0, smooth 70 / 2.0, pg 60 / 1.2 -> normalized cost 0, 1, 0.2; at alpha 0.2 the
# combined score is 0.5, 0.5, 0.56: source-only picks smooth, combined pg, cost-only vanilla. energy would win on
# source and cost but is not in the pool.
GRID = {"vanilla": [(0.4, 0.8, 0.3, 0.1, 0.2), (0.6, 1.2, 0.3, 0.1, 0.4)],
        "smooth": [(0.7, 2.0, 0.1, 0.0, 0.5), (0.7, 2.0, 0.1, 0.0, 0.5)],
        "pg": [(0.5, 1.0, 0.2, 0.2, 0.6), (0.7, 1.4, 0.2, 0.2, 0.6)],
        "energy": [(0.9, 0.5, 0.0, 0.0, 0.9), (0.9, 0.5, 0.0, 0.0, 0.9)]}
POOL_AUDIT = SyntheticAudit(pool=("vanilla", "smooth", "pg"), alpha=0.2)


def grid_points(grid=GRID, seeds=None, task=PUSH) -> list[KnownCheckpoint]:
    points = []
    for method, rows in grid.items():
        for seed, (source, cost, ood, stable, shift) in enumerate(rows if seeds is None else [rows[0]] * seeds):
            points.append(KnownCheckpoint(task, method, seed, {"nominal": source, "action_ood": ood,
                                                               "action_shift": shift}, stable=stable, cost=cost))
    return points


def open_store(root, study=None, attach=True):
    store = Store(str(root))
    con = connect(store, study=study)
    if attach:
        attach_audit_settings(con, store, study)
    return con


def test_table_xviii_known_picks_and_regrets(tmp_path):
    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    result = table_xviii(open_store(tmp_path))
    assert result.columns == ["Task", "Target", "Source pick", "Source reg. pp", "Combined pick",
                              "Combined reg. pp", "Visual-cost pick", "Visual-cost reg. pp", "Oracle %"]
    assert result.rows == [
        [PUSH, "Nominal replay", "Smooth", "+0.0", "PG", "+10.0", "Vanilla", "+20.0", "70.0"],
        [PUSH, "Action-OOD", "Smooth", "+20.0", "PG", "+10.0", "Vanilla", "+0.0", "30.0"],
        [PUSH, "Stable (nominal)", "Smooth", "+20.0", "PG", "+0.0", "Vanilla", "+10.0", "20.0"],
    ]
    for text in ("65,536 steps", "EfficientNet-Lite0", "pool: Vanilla, Smooth, PG", "α = 0.2", "known"):
        assert text in result.title
    assert not any("(tie)" in note for note in result.notes)


# Per method, per seed: (held-out nominal success, held-out stable). Means: vanilla 50 / 10, smooth 40 / 0, pg 60 / 0.
HELD_OUT = {"vanilla": [(0.4, 0.1), (0.6, 0.1)], "smooth": [(0.4, 0.0), (0.4, 0.0)], "pg": [(0.6, 0.0), (0.6, 0.0)],
            "energy": [(0.9, 0.0), (0.9, 0.0)]}


def held_out_points(lacking: str | None = None) -> list[KnownCheckpoint]:
    points = []
    for point in grid_points():
        if point.method != lacking:
            success, stable = HELD_OUT[point.method][point.seed]
            point = dataclasses.replace(point, success={**point.success, "nominal_heldout": success},
                                        held_out_stable=stable)
        points.append(point)
    return points


def test_held_out_nominal_replay_scores_the_nominal_and_stable_targets(tmp_path):
    write_known_store(str(tmp_path), held_out_points(), study="known", audit=POOL_AUDIT)
    con = open_store(tmp_path)
    result = table_xviii(con)
    # picks as without it (source smooth, combined pg, cost vanilla: the selectors see the nominal replay), but
    # scored on the held-out draws: oracle pg 60 on nominal, so source-only's nominal regret is no longer 0
    assert result.rows == [
        [PUSH, "Nominal (held-out draws)", "Smooth", "+20.0", "PG", "+0.0", "Vanilla", "+10.0", "60.0"],
        [PUSH, "Action-OOD", "Smooth", "+20.0", "PG", "+10.0", "Vanilla", "+0.0", "30.0"],
        [PUSH, "Stable (held-out nominal)", "Smooth", "+10.0", "PG", "+10.0", "Vanilla", "+0.0", "10.0"],
    ]
    assert any("held-out nominal replay (nominal_heldout" in note for note in result.notes)
    _, (cell,) = selection_cells(con, "XIX", None, None)
    assert cell.held_out
    assert cell.targets["nominal"] == pytest.approx(np.array([[0.4, 0.6], [0.4, 0.4], [0.6, 0.6]]))
    assert cell.source == pytest.approx(np.array([[0.4, 0.6], [0.7, 0.7], [0.5, 0.7]]))  # still the nominal replay
    assert table_xix(con).rows[0][1] == "Nominal (held-out draws)"


def test_a_candidate_without_the_held_out_replay_is_named(tmp_path):
    write_known_store(str(tmp_path), held_out_points(lacking="smooth"), study="known", audit=POOL_AUDIT)
    result = table_xviii(open_store(tmp_path))
    assert result.rows[0][:4] == [PUSH, "Nominal replay", "Smooth", "+0.0"]  # the source draws, regret 0
    notes = " ".join(result.notes)
    assert "no nominal_heldout replay of smooth" in notes and "0 unless tied" in notes


def test_without_a_pool_every_method_is_a_candidate(tmp_path):
    write_known_store(str(tmp_path), grid_points(), study="open", audit=SyntheticAudit(alpha=0.2))
    rows = table_xviii(open_store(tmp_path)).rows
    # energy: source 90, cost 0.5 (the cheapest) -> source, combined and cost-only all pick it; oracle on
    # action_ood is vanilla (30 %), energy has 0
    assert rows[1] == [PUSH, "Action-OOD", "Energy", "+30.0", "Energy", "+30.0", "Energy", "+30.0", "30.0"]


def test_ties_go_to_the_first_method_in_order_and_say_so(tmp_path):
    tied = {"vanilla": [(0.6, 1.0, 0.1, 0.0, 0.5)], "smooth": [(0.6, 2.0, 0.3, 0.0, 0.5)]}
    write_known_store(str(tmp_path), grid_points(tied), study="tied")
    result = table_xviii(open_store(tmp_path))
    assert result.rows[1] == [PUSH, "Action-OOD", "Vanilla (tie)", "+20.0", "Vanilla", "+20.0", "Vanilla",
                              "+20.0", "30.0"]
    assert any("first in method order" in note for note in result.notes)


def test_table_xix_identical_seeds_are_the_sample_itself(tmp_path):
    # three identical seeds: every resample has the sample's means, so the probabilities are 0 or 1
    write_known_store(str(tmp_path), grid_points(seeds=3), study="same", audit=POOL_AUDIT)
    result = table_xix(open_store(tmp_path))
    # seed 0's values: vanilla source 40 cost 0.8, smooth 70 / 2.0, pg 50 / 1.0 -> normalized 0, 1, 1/6; combined
    # 0.4, 0.5, 0.467: source-only and combined both pick smooth
    assert result.rows == [[PUSH, "Nominal replay", "1.00", "1.00", "+0.0 [+0.0, +0.0]", "0.00"],
                           [PUSH, "Action-OOD", "0.00", "0.00", "+0.0 [+0.0, +0.0]", "0.00"]]
    assert "10,000 resamples" in " ".join(result.notes) and "α = 0.2" in result.title


def test_table_xix_one_seed_and_a_combined_win(tmp_path):
    one = {m: [rows[0]] for m, rows in GRID.items()}
    one["pg"] = [(0.6, 1.2, 0.2, 0.2, 0.6)]  # the means of GRID: combined picks pg again
    one["vanilla"] = [(0.5, 1.0, 0.3, 0.1, 0.3)]
    write_known_store(str(tmp_path), grid_points(one), study="one", audit=POOL_AUDIT)
    result = table_xix(open_store(tmp_path))
    assert result.rows == [[PUSH, "Nominal replay", "1.00", "0.00", "-10.0 [-10.0, -10.0]", "0.00"],
                           [PUSH, "Action-OOD", "0.00", "0.00", "+10.0 [+10.0, +10.0]", "1.00"]]
    assert any("one paired seed" in note for note in result.notes)


def test_table_xix_is_the_pure_bootstrap_of_the_stores_arrays(tmp_path):
    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    con = open_store(tmp_path)
    _, (cell,) = selection_cells(con, "XIX", None, None)
    assert cell.methods == ["vanilla", "smooth", "pg"] and cell.seeds == [0, 1]
    assert cell.source == pytest.approx(np.array([[0.4, 0.6], [0.7, 0.7], [0.5, 0.7]]))
    assert cell.costs == pytest.approx(np.array([[0.8, 1.2], [2.0, 2.0], [1.0, 1.4]]))
    expected = bootstrap_selection(cell.source, cell.costs, cell.targets["action_ood"], 0.2, 10_000,
                                   rng=np.random.default_rng(0))
    row = table_xix(con).rows[1]
    assert row[2:4] == [f"{expected.p_source_oracle:.2f}", f"{expected.p_combined_oracle:.2f}"]
    assert row[5] == f"{expected.p_combined_better:.2f}"
    assert 0 < expected.p_combined_better < 1  # the two seeds differ: resamples disagree


def test_an_unscored_pool_method_and_unpaired_seeds_are_named(tmp_path):
    points = grid_points()
    points = [p for p in points if not (p.method == "pg" and p.seed == 1)]
    points += [KnownCheckpoint(PUSH, "pg", 1, {"nominal": 0.7, "action_ood": 0.2, "action_shift": 0.6}, cost=None)]
    points = [p for p in points if p.method != "smooth"]
    points += [KnownCheckpoint(PUSH, "smooth", s, {"nominal": 0.7, "action_ood": 0.1, "action_shift": 0.5})
               for s in (0, 1)]
    write_known_store(str(tmp_path), points, study="gaps", audit=POOL_AUDIT)
    result = table_xviii(open_store(tmp_path))
    notes = " ".join(result.notes)
    assert "smooth on PushCube-v1 have no visual cost (efficientnet_lite0)" in notes
    assert "seeds 1 lack a visual cost" in notes
    # candidates vanilla and pg on seed 0: source 40 vs 50 -> pg; cost 0.8 vs 1.0 -> vanilla
    assert result.rows[1][:3] == [PUSH, "Action-OOD", "PG"] and result.rows[1][6] == "Vanilla"


def test_no_audit_is_missing_evidence(tmp_path):
    write_synthetic_store(str(tmp_path), tasks=[PUSH], seeds=range(2), episodes=2,
                          families=("nominal", "action_shift"))
    con = open_store(tmp_path)
    for table in (table_xviii, table_xix, table_xx):
        with pytest.raises(MissingEvidence, match="audit"):
            table(con)


def test_settings_without_the_recorded_spec_are_read_off_the_data(tmp_path):
    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    settings = audit_settings(open_store(tmp_path, attach=False), None)["known"]
    assert (settings.encoder, settings.compare, settings.pool, settings.from_spec) == (
        "efficientnet_lite0", ("frame_diff",), None, False)
    assert "no recorded spec" in table_xviii(open_store(tmp_path, attach=False)).title


def _xx_store(root):
    # the toy: 4 clips, exploits cost 3 and 2, the others 1 and 2 (frame_diff: all 1); PushCube: the two successes
    # hold the goal, so no exploit clip
    points = [KnownCheckpoint(TOY, "vanilla", 0, {"nominal": 0.5}, exploit=[True, True, False, False],
                              episode_costs={"efficientnet_lite0": [3.0, 2.0, 1.0, 2.0]}, cost=1.0),
              KnownCheckpoint(PUSH, "vanilla", 0, {"nominal": 0.5}, stable=0.5, cost=1.0)]
    write_known_store(str(root), points, study="clips", episodes=4)


def test_table_xx_known_auc_and_precision(tmp_path):
    _xx_store(tmp_path)
    result = table_xx(open_store(tmp_path))
    assert result.rows == [
        [PUSH, "EfficientNet-Lite0 (ImageNet)", 4, 0, None, "1.000", None, None],
        [PUSH, "frame-difference", 4, 0, None, "1.000", None, None],
        [TOY, "EfficientNet-Lite0 (ImageNet)", 4, 2, "2.500", "1.500", "0.875", "0.500"],
        [TOY, "frame-difference", 4, 2, "1.000", "1.000", "0.500", "0.500"],
        # pooled: exploits 3, 2 vs 1, 2, 1, 1, 1, 1 -> AUC (6 + 5.5) / 12; top 8 of 8 clips: 2 / 8
        ["All tasks", "EfficientNet-Lite0 (ImageNet)", 8, 2, "2.500", "1.167", "0.958", "0.250"],
        ["All tasks", "frame-difference", 8, 2, "1.000", "1.000", "0.500", "0.250"],
    ]
    notes = " ".join(result.notes)
    assert "no exploit clip: PushCube-v1 / efficientnet_lite0 and PushCube-v1 / frame_diff — AUC" in notes
    assert "PointMass1D-v0 / efficientnet_lite0 (top 4)" in notes
    assert "EfficientNet-Lite0 (ImageNet) and frame-difference" in result.title


def test_table_xx_ignores_a_second_smaller_audit_cell(tmp_path):
    # a clip_reward manifold cell scores the toy's episodes again (fewer of them, other costs): the study's main
    # cell (the one that scored the most episodes) is the one the table reads, as episodes.visual_cost does
    _xx_store(tmp_path)
    store = Store(str(tmp_path))
    con = connect(store, study="clips")
    rows = [dict(r) for r in con.sql("SELECT * EXCLUDE (study) FROM visual_costs WHERE task = 'PointMass1D-v0' AND "
                                     "encoder = 'efficientnet_lite0' AND episode < 2").to_arrow_table().to_pylist()]
    for row in rows:
        row.update(cell_id="manifold-cell", visual_cost=0.0)
    store.write_part("visual_costs", rows, "manifold-cell")
    from pgsim.schema.cells import Cell
    store.add_study_cells("clips", [Cell("manifold-cell", "audit", {})])
    assert table_xx(open_store(tmp_path, study="clips")).rows[2][4:7] == ["2.500", "1.500", "0.875"]


def test_selection_defaults_to_the_smallest_budget(tmp_path):
    early = grid_points()
    late = [KnownCheckpoint(p.task, p.method, p.seed, {**p.success, "action_ood": 0.5 if p.method == "pg" else 0.1},
                            stable=p.stable, cost=p.cost, budget=131072) for p in grid_points()]
    write_known_store(str(tmp_path), early + late, study="two", audit=POOL_AUDIT)
    con = open_store(tmp_path)
    default = table_xviii(con)
    assert "65,536 steps" in default.title and default.rows[1][-1] == "30.0"
    later = table_xviii(con, budget=131072)
    assert "131,072 steps" in later.title
    assert later.rows[1] == [PUSH, "Action-OOD", "Smooth", "+40.0", "PG", "+0.0", "Vanilla", "+40.0", "50.0"]


# -- Figs. 9, 10, 11, 13 ------------------------------------------------------------------------------------------
def test_fig9_and_fig11_points_per_checkpoint(tmp_path):
    from pgsim.analysis.figures.audit import audit_gap, selection_score_vs_shift

    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    con = open_store(tmp_path)
    fig9 = selection_score_vs_shift(con)
    panel = fig9.data[PUSH]
    # the pool's six checkpoints; costs 0.8 1.2 | 2.0 2.0 | 1.0 1.4 normalized over them (min 0.8, span 1.2)
    assert panel["methods"] == ["vanilla", "vanilla", "smooth", "smooth", "pg", "pg"]
    assert panel["x"] == pytest.approx(np.array([0.4, 0.6 - 0.2 / 3, 0.5, 0.5, 0.5 - 0.2 / 6, 0.6]))
    assert panel["y"] == pytest.approx(np.array([20, 40, 50, 50, 60, 60]))
    assert "EfficientNet-Lite0" in fig9.title and "65,536 env steps" in fig9.title
    fig11 = audit_gap(con)
    gap = fig11.data[PUSH]
    assert gap["methods"] == ["vanilla", "vanilla", "smooth", "smooth", "pg", "pg", "energy", "energy"]
    assert gap["x"] == pytest.approx(np.array([0.8, 1.2, 2.0, 2.0, 1.0, 1.4, 0.5, 0.5]))
    assert gap["y"] == pytest.approx(np.array([20, 20, 20, 20, -10, 10, 0, 0]))
    assert fig11.png()[:4] == b"\x89PNG"


def test_fig10_is_table_xix_resampled(tmp_path):
    from pgsim.analysis.figures.audit import bootstrap_diagnostic

    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    con = open_store(tmp_path)
    figure = bootstrap_diagnostic(con)  # the store has one budget: the largest is the selection budget
    panel = figure.data[PUSH]
    assert panel["targets"] == ["nominal", "action_ood"]
    _, (cell,) = selection_cells(con, "XIX", None, None)
    expected = bootstrap_selection(cell.source, cell.costs, cell.targets["action_ood"], 0.2, 10_000,
                                   rng=np.random.default_rng(0))
    assert panel["deltas"][1] == pytest.approx(expected.deltas)
    assert table_xix(con).rows[1][4].startswith(f"{round(panel['mean'][1], 1) + 0.0:+.1f} [")
    assert "EfficientNet-Lite0" in figure.title


def test_fig13_shows_each_methods_first_saved_episode(tmp_path):
    from pgsim.analysis.figures.audit import saved_frames

    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    figure = saved_frames(open_store(tmp_path))
    assert figure.data["task"] == PUSH
    assert [(row["method"], row["seed"], row["episode"], row["steps"]) for row in figure.data["rows"]] == [
        (m, 0, 0, [10, 20, 30]) for m in ("vanilla", "smooth", "pg", "energy")]
    assert figure.data["rows"][0]["images"][0].shape == (16, 16, 3)
    assert "qualitative only" in figure.title and "EfficientNet-Lite0" in figure.title


def test_audit_figures_without_inputs_are_missing_not_empty(tmp_path):
    from pgsim.analysis.figures.audit import AUDIT_FIGURES

    write_synthetic_store(str(tmp_path), tasks=[PUSH], seeds=range(2), episodes=2,
                          families=("nominal", "action_shift"))
    con = open_store(tmp_path)
    for make in AUDIT_FIGURES.values():
        with pytest.raises(MissingEvidence):
            make(con)


def test_audit_signal_sums_up_the_selection_and_the_ablation(tmp_path):
    from pgsim.analysis.tables.audit import audit_signal

    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    con = open_store(tmp_path)
    line = audit_signal(con, "known", 65536, PUSH)
    # nominal: combined 10 pp worse than source-only; action_ood: 10 pp better
    assert line.startswith("encoder EfficientNet-Lite0 (ImageNet): selection over Vanilla, Smooth, PG (α = 0.2): "
                           "combined regret below source-only's on 1, equal on 0, above on 1 of 2 strict targets")
    assert "frame-difference exploit AUC" in line
    assert audit_signal(con, "known", 65536, "PullCube-v1") is None


# -- the registry, the CLI, the verdict and the report -------------------------------------------------------------
def test_pgsim_tables_reads_the_specs_pool_and_alpha(tmp_path):
    from typer.testing import CliRunner

    from pgsim.orchestrator.cli import app

    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    result = CliRunner().invoke(app, ["tables", "--store", str(tmp_path), "--only", "XVIII,XX", "--format", "csv"])
    assert result.exit_code == 0, result.output
    assert "PushCube-v1,Action-OOD,Smooth,+20.0,PG,+10.0,Vanilla,+0.0,30.0" in result.stdout


def test_verdict_and_report_fill_the_audit_row_and_show_the_audit(tmp_path):
    from pgsim.analysis.report import build_report
    from pgsim.analysis.verdict import judge

    write_known_store(str(tmp_path), grid_points(), study="known", audit=POOL_AUDIT)
    store = Store(str(tmp_path))
    verdict = judge(open_store(tmp_path), "pg", study="known")
    (row,) = [r for r in verdict.tasks[0].checklist if r.item == "audit signals (visual_cost)"]
    assert row.present and row.detail.startswith("visual_cost on 20 of 220 episodes; ")  # pg: 2 seeds x 10 nominal
    assert "encoder EfficientNet-Lite0 (ImageNet): selection over Vanilla, Smooth, PG (α = 0.2)" in row.detail
    report = build_report(store, "known")
    assert {"XVIII", "XIX", "XX"} <= set(report.tables) and {"9", "10", "11", "13"} <= set(report.figures)
    assert not report.errors
    assert "Visual audit (EfficientNet-Lite0 (ImageNet))" in report.html
    assert "selection over Vanilla, Smooth, PG (α = 0.2)" in report.html


def test_every_encoder_has_a_label():
    from pgsim.analysis.vocabulary import ENCODER_LABELS
    from pgsim.schema.registry import ENCODERS

    assert set(ENCODER_LABELS) == set(ENCODERS)
