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

from pgsim.analysis.claims import combine, evaluate_claims, render_markdown, render_text
from pgsim.analysis.paired import paired_delta
from pgsim.analysis.selection import SELECTORS
from pgsim.analysis.stats import paired_bootstrap
from pgsim.errors import SpecError
from pgsim.orchestrator.cli import app
from pgsim.schema import claims as claims_schema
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


def one(store_root, *claims, studies=None):
    return evaluate_claims(connect(Store(str(store_root))), parsed(*claims), studies)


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
            "ranking-kept-at-262k", "combined-selector-improves-4-of-9", "clip-separates-the-exploit",
            "clip-reward-does-not-beat-pg"} <= ids
    assert all(c.paper and c.where and c.needs for c in paper.claims)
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
    assert "first: answer" in table and "second: answer" in table and "| FLIPS |" in table
    assert "FLIPS" in render_text(report)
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
