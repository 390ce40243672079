"""`pgsim claims`: the claims file's validation, each relation on stores whose answer is known by construction
(tests/test_verdict.py's builder: exact success counts per method, seed and variant), several studies with a flip,
the CLI's exit codes and formats, and the shipped claims/paper.yaml on the committed store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_verdict import EPISODES, level_counts, shift_pp, write_method
from typer.testing import CliRunner

from pgsim.analysis.claims import Check, combine, evaluate_claims, render_markdown, render_text
from pgsim.analysis.paired import paired_delta
from pgsim.analysis.selection import SELECTORS
from pgsim.analysis.settings import DEFAULT, RunSettings, Setting, run_settings, settings_of
from pgsim.analysis.stats import paired_bootstrap
from pgsim.errors import AnalysisError, SpecError
from pgsim.orchestrator.cli import app
from pgsim.schema import claims as claims_schema
from pgsim.schema.cells import Cell
from pgsim.schema.claims import load_claims, parse_claims
from pgsim.schema.registry import DEFAULT_VARIANTS
from pgsim.store.duck import connect
from pgsim.store.files import Store

pytestmark = [pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
TASK = "PushCube-v1"
runner = CliRunner()


def claim(**fields) -> dict:
    base = {"id": "c", "text": "a claim", "where": "Table I", "metric": "shift_avg", "relation": "greater",
            "tasks": [TASK], "a": "energy", "b": "pg"}
    return {**base, **fields}


def parsed(*claims) -> claims_schema.ClaimsFile:
    return parse_claims({"claims": list(claims)}, "claims.yaml")


def one(store_root, *claims, studies=None, runs=None):
    return evaluate_claims(connect(Store(str(store_root))), parsed(*claims), studies, runs=runs)


def run_ids(root, study: str) -> set[str]:
    """The run ids of the train cells tests/test_verdict.py's builder wrote for `study`."""
    con = connect(Store(str(root)), study=study)
    return {row[0] for row in con.execute("SELECT DISTINCT run_id FROM episodes").fetchall()}


def controllers(root, **studies: str) -> RunSettings:
    """RunSettings putting each study's runs under a controller (the builder's studies stand for two settings)."""
    identities = [(run_id, {"task": TASK, "method": {"name": "m"}, "env": {"control_mode": mode}})
                  for study, mode in studies.items() for run_id in run_ids(root, study)]
    return settings_of(identities)


# -- the file ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fields, expected", [
    ({"a": "energyy"}, "claims.yaml: claims[0] (c).a: unknown method 'energyy'"),
    ({"tasks": ["PushCube-v9"]}, "claims.yaml: claims[0] (c).tasks: unknown task 'PushCube-v9'"),
    ({"metric": "family:frictionn"}, "claims.yaml: claims[0] (c).metric: unknown replay family 'frictionn'"),
    ({"metric": "shift"}, "claims.yaml: claims[0] (c).metric: 'shift' is not a metric"),
    ({"relation": "beats"}, "claims.yaml: claims[0] (c).relation: 'beats' is not a relation"),
    ({"colour": 1}, "claims.yaml: claims[0] (c).colour: unknown field"),
    ({"value": 3}, "claims.yaml: claims[0] (c).b: relation greater compares a with exactly one of b (methods) "
                   "or value"),
    ({"relation": "wins", "metric": "strict"}, "claims.yaml: claims[0] (c).k: relation wins needs k"),
    ({"relation": "wins", "k": 2}, "claims.yaml: claims[0] (c).metric: relation wins counts families"),
    ({"metric": "audit_auc", "a": "clip", "b": [], "relation": "not_greater", "value": 0.9},
     "claims.yaml: claims[0] (c).relation: metric audit_auc compares an encoder's AUC with a value"),
    ({"metric": "audit_auc", "a": "clipp", "b": [], "value": 0.9}, "claims.yaml: claims[0] (c).a: unknown encoder"),
    ({"metric": "selector_regret", "relation": "wins", "a": "combined", "b": "oracle", "k": 1},
     "claims.yaml: claims[0] (c).b: unknown selector 'oracle'"),
    ({"relation": "same_top", "a": ["pg", "l1"], "b": [], "budgets": [131072]},
     "claims.yaml: claims[0] (c).budgets: relation same_top needs two budgets"),
    ({"evidence": "vibes"}, "claims.yaml: claims[0] (c).evidence: 'vibes': expected ci or central"),
    ({"budget": 0}, "claims.yaml: claims[0] (c).budget: expected a positive integer"),
])
def test_a_bad_claim_is_one_line_naming_file_claim_and_field(fields, expected):
    with pytest.raises(SpecError) as error:
        parsed(claim(**fields))
    assert len(error.value.lines) == 1 and error.value.lines[0].startswith(expected), error.value.lines


def test_ids_are_unique_and_the_top_level_is_checked():
    with pytest.raises(SpecError, match=r"claims\[1\] \(c\)\.id: used by an earlier claim"):
        parsed(claim(), claim())
    with pytest.raises(SpecError, match="expected a mapping with a non-empty list `claims:`"):
        parse_claims({"claim": []}, "x.yaml")


def test_schema_selectors_are_the_analysis_selectors():
    assert claims_schema.SELECTORS == SELECTORS


def test_the_cli_refuses_a_bad_claims_file_before_opening_any_store(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"claims": [claim(a="energyy")]}))
    out = runner.invoke(app, ["claims", str(path), "--store", str(tmp_path / "no-such-store")])
    assert out.exit_code == 2
    assert f"{path}: claims[0] (c).a: unknown method 'energyy'" in out.output
    assert "no-such-store" not in out.output  # refused before the store was looked at
    (tmp_path / "broken.yaml").write_text("claims: [\n")
    out = runner.invoke(app, ["claims", str(tmp_path / "broken.yaml"), "--store", str(tmp_path)])
    assert out.exit_code == 2 and "not valid YAML" in out.output


def test_the_shipped_claims_files_are_valid_and_cover_the_issue():
    paper = load_claims(ROOT / "claims" / "paper.yaml")
    ids = {c.id for c in paper.claims}
    assert {"energy-beats-pg-pushcube", "action-costs-beat-original-baselines", "l1-best-pull-poke",
            "energy-wins-pushcube-strict", "l1-wins-pullcube-strict", "stable-evaluator-all-zero",
            "combined-selector-improves-4-of-9", "clip-separates-the-exploit", "clip-reward-does-not-beat-pg",
            "pg-dr-underperforms-pg", "coefficient-changes-the-ranking", "tuned-dr-does-not-explain-the-gains",
            "source-ranks-like-shift-262k", "source-pick-is-the-oracle-262k"} <= ids
    assert "ranking-kept-at-262k" not in ids  # not a sentence of the paper (Tables XVI-XVII are encoded instead)
    assert all(c.paper and c.where and c.needs for c in paper.claims)
    by_id = {c.id: c for c in paper.claims}
    assert by_id["stable-evaluator-all-zero"].families == ("nominal",)  # Table XV's nominal replay
    # One encoder rule: every claim about CLIP names it, so a stand-in's answer is never counted as the paper's.
    assert {c.id for c in paper.claims if c.encoder == "clip"} == {
        "combined-selector-improves-4-of-9", "clip-separates-the-exploit", "clip-reward-does-not-beat-pg"}
    assert paper.floor == 5.0
    assert load_claims(ROOT / "claims" / "toy.yaml").claims


# -- relations on constructed stores -------------------------------------------------------------------------------

def build(root, levels: dict[str, list[int]], **kwargs) -> Path:
    """Per method, per seed, five action_shift variants around that seed's level (of EPISODES)."""
    for method, per_seed in levels.items():
        for seed, level in enumerate(per_seed):
            write_method(root, method, seed, level_counts(level), **kwargs)
    return root


def shifts(per_seed: list[int]) -> dict[int, float]:
    return {seed: shift_pp(level_counts(level)) for seed, level in enumerate(per_seed)}


def test_greater_holds_fails_and_is_undecided_by_the_paired_ci(tmp_path):
    levels = {"energy": [16, 15, 17, 16], "pg": [5, 6, 4, 5], "l1": [18, 4, 19, 6]}
    root = build(tmp_path / "s", levels)
    report = one(root, claim(id="clear"), claim(id="reverse", a="pg", b="energy"), claim(id="noisy", b="l1"))
    clear, reverse, noisy = (row[0] for row in report.results)
    expected = paired_bootstrap(list(shifts(levels["energy"]).values()), list(shifts(levels["pg"]).values()),
                                rng=np.random.default_rng(0))
    assert clear.answer == "holds" and expected.low > 0
    assert clear.figure == f"{expected.mean_delta:+.1f} [{expected.low:+.1f}, {expected.high:+.1f}] @131k"
    assert reverse.answer == "fails" and "CI below 0" in reverse.reason
    noisy_ci = paired_delta(shifts(levels["energy"]), shifts(levels["l1"])).delta
    assert noisy_ci.low <= 0 <= noisy_ci.high
    assert noisy.answer == "undecided" and "CI straddles 0" in noisy.reason
    assert report.exit_code == 1
    central = one(root, claim(id="central", b="l1", evidence="central")).results[0][0]
    assert central.answer == "holds" and "central estimate; its CI straddles 0" in central.checks[0].reason


def test_one_shared_seed_is_undecided_with_the_reason(tmp_path):
    root = tmp_path / "s"
    build(root, {"energy": [16, 15]})
    write_method(root, "pg", 1, level_counts(3))
    write_method(root, "pg", 7, level_counts(3))
    result = one(root, claim()).results[0][0]
    assert result.answer == "undecided" and "1 shared seed (1); a paired CI needs >= 2" in result.reason


def test_a_value_comparison_and_not_greater(tmp_path):
    root = build(tmp_path / "s", {"energy": [16, 15, 17], "pg": [5, 6, 4]})
    report = one(root, claim(id="above", b=[], value=50.0), claim(id="at-least", relation="at_least", b=[],
                                                                       value=95.0),
                 claim(id="not-greater", relation="not_greater", a="pg", b="energy"),
                 claim(id="not-greater-fails", relation="not_greater"))
    answers = [row[0].answer for row in report.results]
    assert answers == ["holds", "fails", "holds", "fails"]
    assert report.results[0][0].figure.startswith(f"{np.mean(list(shifts([16, 15, 17]).values())):.1f} vs 50: ")


def test_best_wins_and_all_zero(tmp_path):
    root = build(tmp_path / "s", {"l1": [16, 15, 17], "energy": [12, 11, 13], "pg": [5, 6, 4]},
                 extra_families=("action_ood", "friction_proxy"), stable=0)
    report = one(root, claim(id="best", relation="best", a="l1", b=["pg", "energy"]),
                 claim(id="not-best", relation="best", a="energy", b=["pg", "l1"]),
                 claim(id="wins", relation="wins", metric="strict", a="l1", b=["pg", "energy"], k=1,
                       families=["nominal", "action_ood", "friction_proxy"]),
                 claim(id="wins-unknown", relation="wins", metric="strict", a="l1", b=["pg", "energy"], k=1),
                 claim(id="zero", relation="all_zero", metric="stable", a=["pg", "l1", "energy"], b=[]))
    best, not_best, wins, unknown, zero = (row[0] for row in report.results)
    assert best.answer == "holds" and best.figure.startswith("l1 ")
    assert not_best.answer == "fails" and "best is l1" in not_best.reason
    # Every extra family replays `nominal` (10 of 20) successes for every method: all tie, so no family is won,
    # and nominal itself ties too; wins needs k=1.
    assert wins.answer == "fails" and wins.figure.startswith("0/3")
    # Over the six strict families the three the store lacks could still give the one win: missing, named.
    assert unknown.answer == "missing" and "true_friction, restitution, geometry" in unknown.reason
    variants = 1 + sum(len(DEFAULT_VARIANTS[f]) for f in ("action_shift", "action_ood", "friction_proxy"))
    assert zero.answer == "holds" and zero.figure.startswith(f"0 of {3 * 3 * variants * EPISODES} episodes")
    held = build(tmp_path / "held", {"pg": [5, 6]}, stable=2)
    assert one(held, claim(relation="all_zero", metric="stable", a=["pg"], b=[])).results[0][0].answer == "fails"


def test_missing_evidence_names_the_methods_and_the_study_to_run(tmp_path):
    root = build(tmp_path / "s", {"energy": [16, 15, 17]})
    result = one(root, claim(needs="dags/paper-131k.yaml")).results[0][0]
    assert result.answer == "missing"
    assert result.reason == "no shift_avg evidence of PushCube: pg; run dags/paper-131k.yaml"
    assert combine([]) == "missing"


def test_several_studies_get_a_column_each_and_a_flip_is_marked(tmp_path):
    root = tmp_path / "s"
    build(root, {"energy": [16, 15, 17], "pg": [5, 6, 4]}, study="first")
    build(root, {"energy": [4, 5, 3], "pg": [15, 16, 17]}, study="second")
    report = one(root, claim(), studies=["first", "second"])
    assert [r.answer for r in report.results[0]] == ["holds", "fails"] and report.flips(0)
    table = render_markdown(report)
    assert "*first*: holds<br>*second*: FAILS" in table and "flips: holds under first; fails under second" in table
    assert "[flips: holds under first; fails under second]" in render_text(report)
    as_json = json.loads(json.dumps(report.to_dict()))
    assert as_json["claims"][0]["flips"] is True and as_json["exit_code"] == 1
    assert [r["answer"] for r in as_json["claims"][0]["results"]] == ["holds", "fails"]


def test_the_cli_exits_0_only_when_every_claim_holds_and_speaks_json_and_md(tmp_path):
    root = build(tmp_path / "s", {"energy": [16, 15, 17], "pg": [5, 6, 4]}, study="built")
    good, bad = tmp_path / "good.yaml", tmp_path / "bad.yaml"
    good.write_text(yaml.safe_dump({"claims": [claim(paper="+37.6 [+5.2, +68.6]")]}))
    bad.write_text(yaml.safe_dump({"claims": [claim(), claim(id="d", a="pg", b="energy")]}))
    out = runner.invoke(app, ["claims", str(good), "--store", str(root)])
    assert out.exit_code == 0, out.output
    assert "holds" in out.output and "paper: +37.6 [+5.2, +68.6]" in out.output
    out = runner.invoke(app, ["claims", str(bad), "--store", str(root), "--format", "json"])
    assert out.exit_code == 1
    assert [c["results"][0]["answer"] for c in json.loads(out.output)["claims"]] == ["holds", "fails"]
    out = runner.invoke(app, ["claims", str(good), "--store", str(root), "--format", "md"])
    assert out.exit_code == 0 and out.output.startswith("**Claims of")
    out = runner.invoke(app, ["claims", str(good), "--store", str(root), "--study", "nope"])
    assert out.exit_code == 2 and "nope" in out.output


def test_the_paper_claims_on_the_committed_store():
    """The shipped claims on results/paper's PushCube slice: what is there is decided, what is not says which
    study supplies it."""
    out = runner.invoke(app, ["claims", "--store", str(ROOT / "results" / "paper"), "--study", "stepper-lean",
                              "--format", "json"])
    assert out.exit_code == 1, out.output
    results = {c["id"]: c["results"][0] for c in json.loads(out.output)["claims"]}
    assert results["stable-evaluator-all-zero"]["answer"] == "fails"  # pg holds the goal on PushCube here
    assert results["energy-beats-pg-pushcube"]["answer"] == "missing"
    assert "run dags/paper-131k.yaml" in results["energy-beats-pg-pushcube"]["reason"]


def test_a_claim_of_many_checks_shows_its_count_and_the_first_that_do_not_hold(tmp_path):
    root = build(tmp_path / "s", {"pg": [16, 15, 17], "l1": [4, 5, 3], "vanilla": [8, 9, 7], "smooth": [2, 3, 1]})
    result = one(root, claim(a=["pg", "l1"], b=["vanilla", "smooth"])).results[0][0]
    assert [(c.subject, c.answer) for c in result.checks] == [
        ("l1 vs smooth", "holds"), ("l1 vs vanilla", "fails"), ("pg vs smooth", "holds"), ("pg vs vanilla", "holds")]
    assert result.answer == "fails"
    assert result.figure.startswith("3 of 4 checks hold; PushCube l1 vs vanilla fails: ")
    assert "PushCube l1 vs vanilla: CI below 0" in result.reason


# -- settings: the store's runs under each choice the paper leaves open ---------------------------------------------

def test_settings_are_the_identity_fields_that_differ_between_runs_of_one_task_and_method():
    identities = [
        ("r1", {"task": TASK, "method": {"name": "pg", "lambda": 0.05}, "seed": 0, "budget": 1,
                "env": {"control_mode": "pd_joint_delta_pos", "horizon": 50}, "ppo": {"gamma": 0.8}}),
        ("r2", {"task": TASK, "method": {"name": "pg", "lambda": 0.05}, "seed": 1, "budget": 2,
                "env": {"control_mode": "pd_ee_delta_pos", "horizon": 50}, "ppo": {"gamma": 0.8}}),
        # another method differs in lambda and another task in horizon: neither is an axis
        ("r3", {"task": TASK, "method": {"name": "l1", "lambda": 0.1}, "seed": 0, "budget": 1,
                "env": {"control_mode": "pd_joint_delta_pos", "horizon": 50}, "ppo": {"gamma": 0.8}}),
        ("r4", {"task": "PullCube-v1", "method": {"name": "pg", "lambda": 0.05}, "seed": 0, "budget": 1,
                "env": {"control_mode": "pd_joint_delta_pos", "horizon": 80}, "ppo": {"gamma": 0.8}}),
    ]
    found = settings_of(identities)
    assert found.axes == ("env.control_mode",)
    assert found.of("r1").label == "controller pd_joint_delta_pos" == found.of("r3").label
    assert found.of("r2").label == "controller pd_ee_delta_pos"
    assert found.of("unknown") == DEFAULT and DEFAULT.label == ""
    assert found.of("r2").to_dict() == {"controller": "pd_ee_delta_pos"}
    assert settings_of(identities[:1] + identities[2:]).axes == ()  # one controller per (task, method): no axis


def test_the_committed_store_differs_in_the_controller_only():
    found = run_settings(Store(str(ROOT / "results" / "paper")))
    assert found.axes == ("env.control_mode",) and not found.unexpanded
    assert {s.label for s in found.settings.values()} == {"controller pd_joint_delta_pos",
                                                            "controller pd_ee_delta_pos"}
    assert set(found.encoders.values()) == {"efficientnet_lite0"}  # clip_reward's runs: the stand-in encoder


def test_a_claim_is_judged_on_the_whole_store_under_each_setting(tmp_path):
    """No --study: the claim reads every study's cells, answered once per setting: a flip names each setting, a
    setting without the claim's subject is left out, and a setting-free store answers once, unlabelled."""
    root = tmp_path / "s"
    build(root, {"energy": [16, 15, 17], "pg": [5, 6, 4], "l1": [9, 8, 9]}, study="joint")
    build(root, {"energy": [4, 5, 3], "pg": [15, 16, 17]}, study="ee")
    runs = controllers(root, joint="pd_joint_delta_pos", ee="pd_ee_delta_pos")
    report = one(root, claim(id="flip"), claim(id="same", a="pg", b="pg", relation="not_greater"),
                 claim(id="only-joint", a="l1"), runs=runs)
    flip, same, only = report.results
    assert [(r.setting, r.answer) for r in flip] == [("controller pd_ee_delta_pos", "fails"),
                                                    ("controller pd_joint_delta_pos", "holds")]
    assert report.across(0) == "flips" and report.answer(0) == "flips"
    assert report.across_text(0) == ("flips: fails under controller pd_ee_delta_pos; holds under controller "
                                     "pd_joint_delta_pos")
    assert report.across(1) == "robust" and {r.answer for r in same} == {"holds"}
    assert [r.setting for r in only] == ["controller pd_joint_delta_pos"] and report.across(2) == "single setting"
    assert report.counts()["flips"] == 1 and report.exit_code == 1
    # Without settings the two studies' runs are one setting, and their seeds collide: one line, --study.
    with pytest.raises(AnalysisError, match="comes from several train cells .* pass --study"):
        one(root, claim())
    # --study narrows to one study's cells, still labelled by setting.
    narrowed = one(root, claim(), studies=["ee"], runs=runs).results[0]
    assert [(r.column, r.answer) for r in narrowed] == [("ee, controller pd_ee_delta_pos", "fails")]


def test_a_shared_cell_counts_once_and_its_fullest_replay_is_read(tmp_path):
    """A train cell two studies record is one seed, whichever studies the rows are seen under."""
    root = build(tmp_path / "s", {"energy": [16, 15, 17], "pg": [5, 6, 4]}, study="first")
    for cell_id in Store(str(root)).study_cells("first"):
        Store(str(root)).add_study_cells("second", [Cell(cell_id, "replay", {})])
    both = one(root, claim()).results[0]
    assert [r.answer for r in both] == ["holds"]
    assert both[0].figure == one(root, claim(), studies=["first"]).results[0][0].figure


def test_untestable_where_every_compared_method_is_at_the_floor(tmp_path):
    root = build(tmp_path / "s", {"l1": [0, 0, 0], "pg": [0, 0, 0], "energy": [16, 15, 17]},
                 extra_families=("action_ood",))
    report = one(root, claim(id="cmp", a="l1", b="pg"), claim(id="best", relation="best", a="l1", b=["pg"]),
                 claim(id="learned", a="energy", b="pg"), claim(id="low-floor", a="l1", b="pg", floor=1))
    cmp_, best, learned, low = (row[0] for row in report.results)
    assert cmp_.answer == "untestable" and "below the 5% floor (l1 4.0, pg 4.0)" in cmp_.reason
    assert best.answer == "untestable" and "the task did not learn here" in best.reason
    assert learned.answer == "holds"  # one side learned: a real comparison
    assert low.answer == "undecided"  # at a 1% floor the same pair is judged (a tie: the CI straddles 0)
    assert combine([Check(TASK, "", "holds", ""), Check(TASK, "", "untestable", "")]) == "untestable"
    only_floor = one(root, claim(id="cmp", a="l1", b="pg"))
    assert only_floor.exit_code == 3 and only_floor.counts()["untestable"] == 1  # counted apart from fails


def test_all_zero_reads_the_families_it_names(tmp_path):
    root = build(tmp_path / "s", {"pg": [5, 6]}, stable=2, extra_families=("action_ood",))
    everywhere = claim(id="all", relation="all_zero", metric="stable", a=["pg"], b=[])
    result = one(root, everywhere, {**everywhere, "id": "nominal", "families": ["nominal"]}).results
    assert result[0][0].answer == "fails" and "of nominal" not in result[0][0].figure
    assert result[1][0].answer == "fails"
    assert result[1][0].figure.startswith(f"{2 * 2} of {2 * EPISODES} episodes of nominal")


def test_rank_agreement_oracle_pick_and_rank_changes(tmp_path):
    """Tables XVI, XVII and VIII: central values over methods, as the paper's tables read them."""
    levels = {"vanilla": [4, 5, 4], "smooth": [8, 9, 8], "pg": [12, 12, 13], "energy": [17, 16, 17]}
    root = build(tmp_path / "s", levels)
    ranked = ["vanilla", "smooth", "pg", "energy"]
    report = one(root,
                 claim(id="rho", relation="rank_agreement", metric="source", against=["shift_avg"], a=ranked, b=[],
                       value=0.8),
                 claim(id="oracle", relation="oracle_pick", metric="shift_avg", against=["worst_shift"], a=ranked,
                       b=[]),
                 claim(id="changes", relation="rank_changes", a=["energy", "vanilla"], b=["pg", "smooth"]),
                 claim(id="same-rank", relation="rank_changes", a=["energy", "pg"], b=["smooth", "vanilla"]))
    rho, oracle, changes, same = (row[0] for row in report.results)
    # Every method's nominal is the builder's 10 of 20: a constant source ranks nothing.
    assert rho.answer == "untestable" and "constant ranking" in rho.reason
    assert oracle.answer == "holds" and oracle.figure == "pick energy, oracle energy, regret 0.0 @131k"
    assert changes.answer == "holds" and "energy 8" in changes.figure and "(#1)" in changes.figure
    assert same.answer == "fails" and "every variant ranks #1" in same.reason
    shifted = build(tmp_path / "t", {**levels, "vanilla": [19, 19, 19]})
    assert one(shifted, claim(id="oracle", relation="oracle_pick", metric="shift_avg", against=["worst_shift"],
                              a=ranked, b=[])).results[0][0].answer == "holds"
    reversed_pick = one(shifted, claim(id="rho", relation="rank_agreement", metric="shift_avg",
                                       against=["worst_shift"], a=ranked, b=[], value=0.8)).results[0][0]
    assert reversed_pick.answer == "holds" and reversed_pick.figure.startswith("ρ 1.00 over 4 methods")


def test_a_claim_about_an_encoder_answers_a_stand_in_apart(tmp_path):
    root = build(tmp_path / "s", {"clip_reward@0.05": [1, 2, 1], "pg": [5, 6, 4]})
    runs = run_ids(root, "built")
    stand_in = RunSettings({r: Setting() for r in runs}, {r: "efficientnet_lite0" for r in runs})
    about_clip = claim(relation="not_greater", a="clip_reward@0.05", b="pg", encoder="clip")
    report = one(root, about_clip, runs=stand_in)
    own, other = report.results[0]
    assert (own.answer, own.stand_in, own.setting) == ("missing", None, "encoder clip")
    assert "no evidence with encoder clip" in own.reason
    assert (other.answer, other.stand_in) == ("holds", "efficientnet_lite0")
    assert report.answer(0) == "missing" and report.exit_code == 3  # the stand-in's holds is not the paper's
    assert "*with stand-in efficientnet_lite0*: holds" in render_markdown(report)
    plain = one(root, {**about_clip, "encoder": "efficientnet_lite0"}, runs=stand_in).results[0]
    assert [(r.answer, r.stand_in) for r in plain] == [("holds", None)]


@pytest.mark.parametrize("fields, expected", [
    ({"floor": 120}, "claims.yaml: claims[0] (c).floor: expected a percentage from 0 to 100"),
    ({"encoder": "clipp"}, "claims.yaml: claims[0] (c).encoder: unknown encoder 'clipp'"),
    ({"relation": "rank_agreement", "a": ["pg", "l1", "energy"], "b": [], "value": 0.8},
     "claims.yaml: claims[0] (c).against: relation rank_agreement needs against"),
    ({"relation": "oracle_pick", "a": ["pg", "l1"], "b": [], "against": "shift_avg"},
     "claims.yaml: claims[0] (c).a: relation oracle_pick ranks the methods of a (at least three)"),
    ({"against": "shift_avg"}, "claims.yaml: claims[0] (c).against: only relations rank_agreement and oracle_pick"),
    ({"relation": "rank_changes", "a": ["energy"]}, "claims.yaml: claims[0] (c).a: relation rank_changes needs two"),
])
def test_the_new_fields_are_checked_one_line_each(fields, expected):
    with pytest.raises(SpecError) as error:
        parsed(claim(**fields))
    assert len(error.value.lines) == 1 and error.value.lines[0].startswith(expected), error.value.lines


def test_the_paper_claims_on_the_whole_committed_store():
    """Issue 33's done-when: no --study; both controllers where the end-effector grid meets a claim; the flip
    named; floor effects untestable; Table XV on the nominal replay; nothing missing that a whole study holds."""
    out = runner.invoke(app, ["claims", "--store", str(ROOT / "results" / "paper"), "--format", "json"])
    assert out.exit_code == 1, out.output
    claims = {c["id"]: c for c in json.loads(out.output)["claims"]}
    joint, ee = "controller pd_joint_delta_pos", "controller pd_ee_delta_pos"
    energy = claims["energy-beats-pg-pushcube"]
    assert energy["across"] == "flips"
    assert {r["setting"]: r["answer"] for r in energy["results"]} == {joint: "fails", ee: "holds"}
    l1 = {r["setting"]: r for r in claims["l1-best-pull-poke"]["results"]}
    assert {c["task"]: c["answer"] for c in l1[joint]["checks"]}["PokeCube-v1"] == "untestable"
    stable = {r["setting"]: r for r in claims["stable-evaluator-all-zero"]["results"]}
    assert all("of nominal" in check["figure"] for check in stable[joint]["checks"])
    assert {c["task"]: c["answer"] for c in stable[joint]["checks"]}["PokeCube-v1"] == "holds"  # 0 of 480
    for claim_id, found in claims.items():
        own = [r for r in found["results"] if r["stand_in"] is None]
        if found.get("encoder") != "clip":
            assert all(r["answer"] != "missing" for r in own), (claim_id, own)
        else:  # no CLIP weights here: the paper's encoder is missing, the stand-in answers on its own
            assert own[0]["answer"] == "missing"
            assert any(r["stand_in"] == "efficientnet_lite0" for r in found["results"]), claim_id
    single = {c["id"]: c["across"] for c in claims.values()}
    assert single["source-pick-is-the-oracle-262k"] == "single setting"  # the ee grid has no 262k runs


def test_replays_at_other_replay_settings_are_a_setting_of_their_own(tmp_path):
    """A study replayed until the first success (or with sampled actions) means another success rate: its replays
    answer apart, never merged with the defaults' as 'the replay with the most episodes'."""
    root = tmp_path / "s"
    build(root, {"energy": [16, 15, 17], "pg": [5, 6, 4]}, study="full")
    build(root, {"energy": [4, 5, 3], "pg": [15, 16, 17]}, study="stop")
    runs = RunSettings(replays={"stop": "replay horizon until_success"})
    assert runs.replay_groups(["full", "stop"]) == {"": ["full"], "replay horizon until_success": ["stop"]}
    assert RunSettings().replay_groups(["full", "stop"]) == {"": None}
    report = one(root, claim(), runs=runs)
    assert [(r.setting, r.answer) for r in report.results[0]] == [("", "holds"),
                                                                  ("replay horizon until_success", "fails")]
    assert report.across(0) == "flips"
    assert report.results[0][0].figure == one(root, claim(), studies=["full"]).results[0][0].figure
    zero = one(root, claim(id="z", relation="all_zero", metric="stable", a=["pg"], b=[]), runs=runs).results[0]
    assert [r.setting for r in zero] == ["", "replay horizon until_success"]


def test_run_settings_reads_the_replay_settings_of_each_recorded_spec(tmp_path):
    from pgsim.schema.cells import expand_cells
    from pgsim.schema.spec import parse_spec_text

    store = Store(str(tmp_path / "s"))
    toy = (ROOT / "dags" / "toy.yaml").read_text()
    stop = toy.replace("study: toy", "study: toy-stop").replace("  episodes: 20\n",
                                                                 "  episodes: 20\n  horizon: until_success\n")
    for name, text in (("toy", toy), ("toy-stop", stop)):
        store.record_study(name, text, f"{name}.yaml", expand_cells(parse_spec_text(text, f"{name}.yaml")))
    found = run_settings(store)
    assert found.replays == {"toy-stop": "replay horizon until_success"}
    assert found.axes == ()  # the same runs: the replay setting is not a run setting


def test_the_toy_claims_hold_on_the_committed_toy_store():
    out = runner.invoke(app, ["claims", str(ROOT / "claims" / "toy.yaml"), "--store", str(ROOT / "results" / "toy"),
                              "--format", "json"])
    assert out.exit_code == 0, out.output
    found = json.loads(out.output)
    assert found["counts"]["holds"] == len(found["claims"]) == 3
