"""`pgsim verdict`: stores built so the answer is known by construction, the real toy store, and the CLI.

Constructed stores hold exact success counts per (method, seed, variant), so every expected shift average,
worst shift and delta is computed here from those counts, and every expected interval from a plain-loop bootstrap.
"""

import hashlib
import json
import math
import re
import subprocess
import sys
from statistics import NormalDist

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import write_spec
from test_stats import resample_seeds
from test_tables import run_recorded
from typer.testing import CliRunner

from pgsim.analysis.verdict import CI_WIDTH_THRESHOLD_PP, SEED_SD_THRESHOLD_PP, VerdictError, judge, render_text
from pgsim.analysis.verdict.stability import GATE_RESAMPLES, STABILITY_RESAMPLES, STABLE_SHARE
from pgsim.analysis.verdict.studies import compare_studies
from pgsim.orchestrator.cli import app
from pgsim.schema.cells import Cell
from pgsim.schema.registry import DEFAULT_VARIANTS, METHODS
from pgsim.store.duck import connect
from pgsim.store.files import Store
from pgsim.store.synthetic import SYNTHETIC_METHODS, write_synthetic_store

pytestmark = [pytest.mark.slow]

TASK = "PushCube-v1"
EPISODES = 20
BUDGET = 131072
SHIFT_VARIANTS = [variant["name"] for variant in DEFAULT_VARIANTS["action_shift"]]


# -- building stores whose answer is known --------------------------------------------------------------------

def write_method(root, method, seed, shift_counts, *, nominal=10, task=TASK, budget=BUDGET, study="built",
                 stable=0, visual=False, extra_families=()):
    """One checkpoint's episodes: `nominal` of EPISODES succeed on the nominal family, shift_counts[i] on the i-th
    action_shift variant; the first `stable` successes of each variant also hold the goal."""
    spec = METHODS.get(method, {"cost": "energy", "lambda": 0.02, "dr": None})
    train_cell = hashlib.sha256(repr((study, task, method, seed)).encode()).hexdigest()
    store = Store(str(root))
    families = {"nominal": [("nominal", nominal)]}
    if shift_counts is not None:
        families["action_shift"] = list(zip(SHIFT_VARIANTS, shift_counts))
    for family in extra_families:
        families[family] = [(variant["name"], nominal) for variant in DEFAULT_VARIANTS[family]]
    for family, variants in families.items():
        cell_id = hashlib.sha256(repr((train_cell, budget, family)).encode()).hexdigest()
        rows = [{"cell_id": cell_id, "train_cell_id": train_cell, "run_id": train_cell[:20], "task": task,
                 "method": method,
                 "cost": spec["cost"], "lambda": spec["lambda"], "dr": None if spec["dr"] is None else "{}",
                 "seed": seed, "budget": budget, "family": family, "variant": variant, "shift_scale": 1.0,
                 "shift_noise": 0.0, "shift_bias": 0.0, "shift_params": None, "episode": episode,
                 "episode_seed": episode, "success_once": episode < successes, "success_at_end": False,
                 "stable_success": episode < min(stable, successes), "task_return": 0.0, "cost_return": 0.0,
                 "length": 50, "action_l1": 1.0, "action_energy": 1.0, "action_norm": 1.0, "action_delta": 0.1,
                 "torque_abs": 1.0, "torque_power": 1.0, "entry_speed": None, "peak_speed": None, "exploit": None,
                 "plausible": None, "visual_cost": 0.5 if visual else None, "wall_s": 0.0}
                for variant, successes in variants for episode in range(EPISODES)]
        store.write_part("episodes", rows, cell_id)
        store.add_study_cells(study, [Cell(cell_id, "replay", {})])


def level_counts(level):
    """Five action_shift variants around a level; the worst is level - 1."""
    return [min(EPISODES, max(0, level + offset)) for offset in (0, 1, 2, 1, -1)]


def shift_pp(counts):
    return 100.0 * np.mean(counts) / EPISODES


def worst_pp(counts):
    return 100.0 * min(counts) / EPISODES


def loop_interval(deltas, seed=0, n_resamples=10_000, confidence=0.95):
    """Plain-loop paired bootstrap with the generator the verdict documents: default_rng(seed) per comparison."""
    rng = np.random.default_rng(seed)
    means = [np.mean([deltas[i] for i in resample_seeds(rng, len(deltas))]) for _ in range(n_resamples)]
    tail = (1 - confidence) / 2
    low, high = np.quantile(means, [tail, 1 - tail])
    return float(np.mean(deltas)), float(low), float(high)


BASELINES = ["vanilla", "smooth", "dr", "pg", "l1"]
ENERGY_LEVELS = [14, 15, 16, 14, 15]


def baseline_level(index, seed):
    return ENERGY_LEVELS[seed] - (3 + (seed + index) % 4)


def clear_winner_store(root, skip=(), stable=0, seeds=range(5)):
    """energy beats every baseline on every seed, on both shift average and worst shift."""
    for seed in seeds:
        write_method(root, "energy", seed, level_counts(ENERGY_LEVELS[seed]), stable=stable)
        for index, baseline in enumerate(BASELINES):
            if baseline not in skip:
                write_method(root, baseline, seed, level_counts(baseline_level(index, seed)))
    return Store(str(root))


def numbers(text):
    return [float(x) for x in re.findall(r"[+-]?\d+\.\d", text)]


# -- verdicts known by construction ---------------------------------------------------------------------------

def test_clear_winner_is_credited(tmp_path):
    store = clear_winner_store(tmp_path / "store")
    result = judge(connect(store), "energy")
    assert result.baselines == ("vanilla", "smooth", "dr", "pg", "l1")
    (task,) = result.tasks
    assert (task.task, task.budget, task.seeds, task.credited) == (TASK, BUDGET, (0, 1, 2, 3, 4), True)
    assert task.line == f"VERDICT {TASK}: credited" and result.exit_code == 0
    for index, comparison in enumerate(task.comparisons):
        assert comparison.baseline == BASELINES[index] and comparison.ruled_out
        mine = [level_counts(level) for level in ENERGY_LEVELS]
        theirs = [level_counts(baseline_level(index, seed)) for seed in range(5)]
        shift_delta = [shift_pp(m) - shift_pp(t) for m, t in zip(mine, theirs)]
        worst_delta = [worst_pp(m) - worst_pp(t) for m, t in zip(mine, theirs)]
        for got, deltas in ((comparison.shift, shift_delta), (comparison.worst, worst_delta)):
            assert min(deltas) > 0
            assert (got.mean_delta, got.low, got.high) == pytest.approx(loop_interval(deltas), abs=1e-9)
            assert got.low > 0
    assert task.shift[0] == pytest.approx(np.mean([shift_pp(level_counts(x)) for x in ENERGY_LEVELS]))
    rows = {row.item: row for row in task.checklist}
    assert rows["cost baselines"].present and rows["paired-seed uncertainty"].present
    assert rows["source success (nominal)"].present and rows["worst shift"].present
    assert not rows["strict replay families"].present
    assert rows["strict replay families"].detail == "lacks " + ", ".join(
        ["action_ood", "friction_proxy", "true_friction", "restitution", "geometry"])
    assert not rows["audit signals (visual_cost)"].present
    text = render_text(result)
    assert text.rstrip().splitlines()[-3] == f"VERDICT {TASK}: credited"
    assert "- [ ] strict replay families: MISSING" in text and "- [x] cost baselines: present" in text


def test_tie_with_energy_is_not_credited_and_names_energy(tmp_path):
    root = tmp_path / "store"
    pg_levels, offsets = [12, 13, 14, 12, 13], [1, -1, 2, -2, 1]
    for seed in range(5):
        write_method(root, "pg", seed, level_counts(pg_levels[seed]))
        write_method(root, "energy", seed, level_counts(pg_levels[seed] + offsets[seed]))
        for baseline in ("vanilla", "smooth", "dr", "l1"):
            write_method(root, baseline, seed, level_counts(pg_levels[seed] - 6))
    result = judge(connect(Store(str(root))), "pg")
    (task,) = result.tasks
    assert not task.credited and result.exit_code == 1
    assert task.explained_by == ("energy",)
    deltas = [shift_pp(level_counts(p)) - shift_pp(level_counts(p + o)) for p, o in zip(pg_levels, offsets)]
    mean, low, high = loop_interval(deltas)
    assert low < 0 < high
    prefix = f"VERDICT {TASK}: NOT credited — explained by energy (shift Δ "
    assert task.line.startswith(prefix)
    assert numbers(task.line[len(prefix):]) == pytest.approx([mean, low, high], abs=0.05 + 1e-9)
    energy = next(c for c in task.comparisons if c.baseline == "energy")
    assert energy.note == "shift CI includes 0; worst CI includes 0" and not energy.ruled_out
    assert all(c.ruled_out for c in task.comparisons if c.baseline != "energy")


def test_worst_shift_alone_can_explain_the_gain(tmp_path):
    root = tmp_path / "store"
    for seed in range(5):
        # energy averages more over the shifts, but its worst variant is no better than vanilla's.
        write_method(root, "energy", seed, [18, 18, 18, 18, 5 + seed % 2])
        write_method(root, "vanilla", seed, [8, 8, 8, 8, 6 - seed % 2])
    (task,) = judge(connect(Store(str(root))), "energy", ["vanilla"]).tasks
    (comparison,) = task.comparisons
    assert comparison.shift.low > 0 and comparison.worst.low <= 0 and not task.credited
    worst_delta = [100 * ((5 + s % 2) - (6 - s % 2)) / EPISODES for s in range(5)]
    prefix = f"VERDICT {TASK}: NOT credited — explained by vanilla (worst Δ "
    assert task.line.startswith(prefix)
    assert numbers(task.line[len(prefix):]) == pytest.approx(loop_interval(worst_delta), abs=0.05 + 1e-9)


def test_missing_baselines_are_listed_and_the_verdict_still_judges(tmp_path):
    root = tmp_path / "store"
    clear_winner_store(root, skip=("smooth", "dr"))
    write_method(root, "dr", 0, level_counts(3), budget=65536)  # dr exists, but at another budget only
    (task,) = judge(connect(Store(str(root))), "energy").tasks
    assert task.credited
    assert task.missing_baselines == {"smooth": "not in the store for this task", "dr": "only at budget 65536"}
    assert [c.baseline for c in task.comparisons] == ["vanilla", "pg", "l1"]
    row = next(row for row in task.checklist if row.item == "cost baselines")
    assert not row.present
    assert row.detail == ("lacks smooth (not in the store for this task), dr (only at budget 65536); judged on "
                          "vanilla, pg, l1")


def test_no_baseline_at_all_cannot_be_credited(tmp_path):
    root = tmp_path / "store"
    for seed in range(3):
        write_method(root, "energy", seed, level_counts(15))
    (task,) = judge(connect(Store(str(root))), "energy").tasks
    assert not task.credited and task.comparisons == ()
    assert "no cheap-control baseline on this task" in task.line
    assert "missing: vanilla, smooth, dr, pg, l1" in task.line


def test_without_action_shift_evidence_nothing_is_credited(tmp_path):
    root = tmp_path / "store"
    for seed in range(3):
        write_method(root, "energy", seed, None)
        write_method(root, "vanilla", seed, level_counts(5))
        write_method(root, "pg", seed, None)  # a baseline without shifts is missing evidence, not a comparison
    (task,) = judge(connect(Store(str(root))), "energy", ["vanilla", "pg"]).tasks
    assert task.line == f"VERDICT {TASK}: NOT credited — no action_shift evidence for energy at budget {BUDGET}"
    assert task.missing_baselines == {"pg": "no action_shift episodes"}
    assert task.comparisons[0].note == "no shared seed with action_shift evidence"
    rows = {row.item: row.present for row in task.checklist}
    assert rows["source success (nominal)"] and not rows["held-out shifts (action_shift)"]
    assert not rows["worst shift"]


def test_explaining_baselines_come_strongest_first(tmp_path):
    root = tmp_path / "store"
    for seed in range(5):
        write_method(root, "pg", seed, level_counts(10))
        write_method(root, "l1", seed, level_counts(14 + seed % 2))  # clearly better than pg
        write_method(root, "energy", seed, level_counts(10 + (1, -1)[seed % 2]))  # a tie
        write_method(root, "vanilla", seed, level_counts(4))  # ruled out
    (task,) = judge(connect(Store(str(root))), "pg", ["vanilla", "energy", "l1"]).tasks
    assert task.explained_by == ("l1", "energy")
    l1 = next(c for c in task.comparisons if c.baseline == "l1")
    assert l1.note == "shift baseline better; worst baseline better"
    assert task.line.startswith(f"VERDICT {TASK}: NOT credited — explained by l1 (shift Δ -")
    assert ", energy (shift Δ " in task.line


def test_pairing_uses_only_shared_seeds_and_one_seed_is_not_enough(tmp_path):
    root = tmp_path / "store"
    for seed in range(5):
        write_method(root, "energy", seed, level_counts(ENERGY_LEVELS[seed]))
    for seed in (1, 3, 4):
        write_method(root, "vanilla", seed, level_counts(seed))
    write_method(root, "pg", 2, level_counts(1))
    (task,) = judge(connect(Store(str(root))), "energy", ["vanilla", "pg"]).tasks
    vanilla, pg = task.comparisons
    assert vanilla.seeds == (1, 3, 4) and vanilla.ruled_out
    deltas = [shift_pp(level_counts(ENERGY_LEVELS[s])) - shift_pp(level_counts(s)) for s in (1, 3, 4)]
    assert vanilla.shift.mean_delta == pytest.approx(np.mean(deltas))
    assert vanilla.baseline_shift == pytest.approx(np.mean([shift_pp(level_counts(s)) for s in (1, 3, 4)]))
    assert pg.seeds == (2,) and not pg.ruled_out and "1 shared seed" in pg.note
    assert not task.credited and task.explained_by == ("pg",)
    assert task.line == f"VERDICT {TASK}: NOT credited — explained by pg (1 shared seed (2); a paired CI needs >= 2)"
    row = next(row for row in task.checklist if row.item == "paired-seed uncertainty")
    assert not row.present and row.detail == "fewer than 2 shared seeds with pg (1)"


def test_stable_all_zero_flag(tmp_path):
    zero = judge(connect(clear_winner_store(tmp_path / "zero")), "energy").tasks[0]
    (flag,) = [f for f in zero.flags if f.startswith("stable-final-state evaluator is all-zero")]
    assert f"none of {6 * EPISODES * 5} episodes of energy" in flag and "source success overstates" in flag
    some = judge(connect(clear_winner_store(tmp_path / "some", stable=2)), "energy").tasks[0]
    assert not [f for f in some.flags if f.startswith("stable")]
    row = next(row for row in some.checklist if row.item == "failure cases (stable evaluator)")
    held = 5 * 6 * 2  # 5 seeds x 6 variants x 2 stable episodes each
    assert row.present and row.detail.startswith(f"{100 * held / (5 * 6 * EPISODES):.1f}% of {5 * 6 * EPISODES}")


def test_high_seed_variance_flags(tmp_path):
    root = tmp_path / "spread"
    levels = [2, 18, 5, 17, 10]
    for seed in range(5):
        write_method(root, "energy", seed, level_counts(levels[seed]))
        write_method(root, "vanilla", seed, level_counts(levels[seed] - 2))
    (task,) = judge(connect(Store(str(root))), "energy", ["vanilla"]).tasks
    sd = np.std([shift_pp(level_counts(x)) for x in levels], ddof=1)
    assert sd > SEED_SD_THRESHOLD_PP
    (flag,) = [f for f in task.flags if f.startswith("high seed variance")]
    assert f"{sd:.1f} pp (threshold 20 pp)" in flag

    # Steady method, wildly varying baseline: the paired CI is wide although M's own sd is small.
    root = tmp_path / "wide"
    baseline_levels = [18, 0, 18, 0, 18]
    for seed in range(5):
        write_method(root, "energy", seed, [19, 19, 19, 19, 19])
        write_method(root, "vanilla", seed, [baseline_levels[seed]] * 5)
    (task,) = judge(connect(Store(str(root))), "energy", ["vanilla"]).tasks
    _, low, high = loop_interval([100 * (19 - x) / EPISODES for x in baseline_levels])
    assert high - low > CI_WIDTH_THRESHOLD_PP and task.shift[1] == 0.0
    (flag,) = [f for f in task.flags if f.startswith("high seed variance")]
    assert f"widest paired CI {high - low:.1f} pp, vs vanilla (threshold 50 pp)" in flag

    calm = judge(connect(clear_winner_store(tmp_path / "calm")), "energy").tasks[0]
    assert not [f for f in calm.flags if f.startswith("high seed variance")]


def test_budget_choice_and_errors(tmp_path):
    root = tmp_path / "store"
    clear_winner_store(root)
    for seed in range(3):
        write_method(root, "energy", seed, level_counts(2), budget=65536)
        write_method(root, "vanilla", seed, level_counts(12), budget=65536)
    con = connect(Store(str(root)))
    assert judge(con, "energy").tasks[0].budget == BUDGET
    early = judge(con, "energy", budget=65536)
    assert early.tasks[0].budget == 65536 and early.tasks[0].explained_by == ("vanilla",)
    write_method(root, "energy", 0, level_counts(9), task="PullCube-v1")
    both = judge(connect(Store(str(root))), "energy", budget=65536)
    assert [t.task for t in both.tasks] == [TASK] and both.not_at_budget == {"PullCube-v1": (BUDGET,)}
    assert f"not judged: PullCube-v1 has energy only at budget {BUDGET}" in render_text(both)
    with pytest.raises(VerdictError, match=r"has no episodes at budget 5; its budgets: 65536, 131072"):
        judge(con, "energy", budget=5)
    with pytest.raises(VerdictError, match=r"no episodes of method 'pg\+dr'; it has: dr, energy, l1, pg, smooth, "
                                           r"vanilla \(pass one of them to --method\)"):
        judge(con, "pg+dr")
    with pytest.raises(VerdictError, match="baseline.s. energie unknown to the store; it has: dr, energy"):
        judge(con, "pg", ["vanilla", "energie"])
    with pytest.raises(VerdictError, match="names the judged method 'pg' itself"):
        judge(con, "pg", ["pg", "vanilla"])
    with pytest.raises(VerdictError, match="no study 'other' in the store; it has: built"):
        judge(con, "pg", study="other")


def test_one_seed_from_two_studies_needs_study(tmp_path):
    root = tmp_path / "store"
    clear_winner_store(root)
    write_method(root, "energy", 0, level_counts(3), study="rerun")
    con = connect(Store(str(root)))
    with pytest.raises(VerdictError, match=r"energy seed 0 on PushCube-v1 at budget 131072 comes from several "
                                           r"train cells \(studies built, rerun\); pass --study"):
        judge(con, "energy")
    assert judge(con, "energy", study="built").credited
    with pytest.raises(VerdictError, match="no episodes of method 'vanilla' in study 'rerun'; it has: energy"):
        judge(con, "vanilla", study="rerun")


def test_synthetic_store_every_task_and_family(tmp_path):
    root = tmp_path / "synthetic"
    cheap = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "smooth", "dr", "pg", "l1", "energy")]
    write_synthetic_store(str(root), methods=cheap, seeds=range(3), episodes=4)
    con = connect(Store(str(root)))
    result = judge(con, "energy")
    assert [t.task for t in result.tasks] == sorted(["PushCube-v1", "PullCube-v1", "PokeCube-v1"])
    rows = [row for path in (root / "episodes").rglob("*.parquet") for row in pq.read_table(path).to_pylist()
            for row in [{**row, **dict(part.split("=") for part in path.parent.relative_to(root / "episodes").parts)}]]
    for task in result.tasks:
        rows_here = {"energy": {}, "vanilla": {}}
        for row in rows:
            if row["task"] == task.task and row["family"] == "action_shift" and row["method"] in rows_here:
                rows_here[row["method"]].setdefault((row["seed"], row["variant"]), []).append(row["success_once"])
        per_seed = {m: [100 * np.mean([np.mean(v) for (s, _), v in cells.items() if s == seed]) for seed in range(3)]
                    for m, cells in rows_here.items()}
        vanilla = next(c for c in task.comparisons if c.baseline == "vanilla")
        deltas = np.array(per_seed["energy"]) - np.array(per_seed["vanilla"])
        assert (vanilla.shift.mean_delta, vanilla.shift.low, vanilla.shift.high) == pytest.approx(
            loop_interval(list(deltas)), abs=1e-9)
        checklist = {row.item: row for row in task.checklist}
        assert checklist["strict replay families"].present and checklist["cost baselines"].present
        assert task.credited == all(c.ruled_out for c in task.comparisons)
    assert result.exit_code == (0 if all(t.credited for t in result.tasks) else 1)


# -- the metric: event success or the goal held ------------------------------------------------------------------

def test_stable_metric_sees_what_event_success_does_not(tmp_path):
    """Both methods enter the goal equally often; only energy holds it. Event success cannot tell them apart, the
    stable metric credits energy, each from its own per-variant rates."""
    root = tmp_path / "store"
    held = [12, 14, 13, 12, 15]
    for seed in range(5):
        counts = level_counts(16)
        write_method(root, "energy", seed, counts, nominal=16, stable=held[seed])
        write_method(root, "vanilla", seed, counts, nominal=16, stable=seed % 2)
    con = connect(Store(str(root)))
    event = judge(con, "energy", ["vanilla"])
    stable = judge(con, "energy", ["vanilla"], metric="stable_success")
    assert not event.tasks[0].credited and event.tasks[0].comparisons[0].shift.mean_delta == 0.0
    (task,) = stable.tasks
    assert task.credited and stable.metric == task.metric == "stable_success"
    assert task.line == f"VERDICT {TASK} [stable_success]: credited" and event.tasks[0].line.startswith(
        f"VERDICT {TASK}: NOT credited")
    # Per seed, stable shift avg. = mean over the variants of min(held, successes) / EPISODES; worst the min.
    mine = [[min(held[s], c) for c in level_counts(16)] for s in range(5)]
    theirs = [[min(s % 2, c) for c in level_counts(16)] for s in range(5)]
    shift = [shift_pp(m) - shift_pp(t) for m, t in zip(mine, theirs)]
    worst = [worst_pp(m) - worst_pp(t) for m, t in zip(mine, theirs)]
    (comparison,) = task.comparisons
    for got, deltas in ((comparison.shift, shift), (comparison.worst, worst)):
        assert (got.mean_delta, got.low, got.high) == pytest.approx(loop_interval(deltas), abs=1e-9)
    assert task.source[0] == pytest.approx(100 * np.mean(held) / EPISODES)
    rows = {row.item: row for row in task.checklist}
    assert "% stable success (goal held over the final 5 steps) over 5 seeds" in rows["source success (nominal)"].detail
    assert "% event success over 5 seeds" in {r.item: r for r in event.tasks[0].checklist}[
        "source success (nominal)"].detail
    text = render_text(stable)
    assert text.splitlines()[0].endswith("on stable_success") and text.endswith("1 of 1 task(s), on stable_success")


def test_event_metric_reads_the_same_numbers_as_seed_summary(tmp_path):
    store = clear_winner_store(tmp_path / "store")
    con = connect(store)
    task = judge(con, "energy").tasks[0]
    values = con.execute("SELECT 100 * source, 100 * shift_avg, 100 * worst_shift FROM seed_summary WHERE "
                         "method = 'energy' ORDER BY seed").fetchall()
    for index, stats in enumerate((task.source, task.shift, task.worst)):
        column = [row[index] for row in values]
        assert stats == (np.mean(column), np.std(column, ddof=1))
    with pytest.raises(VerdictError, match=r"^--metric 'stable': expected success_once or stable_success$"):
        judge(con, "energy", metric="stable")


# -- how stable a verdict is -------------------------------------------------------------------------------------

def delta_store(root, deltas, base=8):
    """energy = vanilla + deltas[seed] successes on every action_shift variant: shift and worst deltas are both
    100 * deltas[seed] / EPISODES pp."""
    for seed, delta in enumerate(deltas):
        write_method(root, "energy", seed, [base + delta] * 5)
        write_method(root, "vanilla", seed, [base] * 5)
    return judge(connect(Store(str(root))), "energy", ["vanilla"]).tasks[0]


def needed_seeds(deltas):
    """The documented normal-approximation sample size, by hand."""
    pp = 100 * np.array(deltas) / EPISODES
    z = NormalDist().inv_cdf(0.975) + NormalDist().inv_cdf(STABLE_SHARE)
    return max(2, math.ceil((z * pp.std(ddof=1) / pp.mean()) ** 2))


def test_a_huge_effect_is_stable_and_needs_few_seeds(tmp_path):
    task = delta_store(tmp_path / "huge", [10, 11, 12, 10, 11])
    assert task.credited and task.stability.agreement == 1.0 and task.stability.stable
    assert task.stability.resamples == STABILITY_RESAMPLES == 400 and GATE_RESAMPLES == 1000
    assert task.stability.seeds_needed == needed_seeds([10, 11, 12, 10, 11]) == 2
    assert task.stability.seeds == 5 and task.stability.binding == "vanilla, shift avg."
    assert task.stability.text(True) == ("stability: stable — the gate answers credited under 100% of 400 seed "
                                         "resamples; the observed per-seed spread needs ~2 seeds for a credit in 80% "
                                         "of fresh draws (binding: vanilla, shift avg.; 5 observed)")


def test_a_null_effect_is_stably_not_credited_and_no_seed_count_helps(tmp_path):
    task = delta_store(tmp_path / "null", [-2, -1, 0, 1, 2])
    assert not task.credited
    # "NOT credited" repeats unless a resample draws mostly the positive seeds (documented: a high agreement).
    assert 0.85 <= task.stability.agreement < 1.0
    assert task.stability.seeds_needed is None
    assert task.stability.note == ("mean Δ vs vanilla on shift avg. is +0.0 pp: no number of seeds would credit it "
                                   "(more would make NOT credited surer)")


def test_a_borderline_effect_is_a_coin_flip_and_its_seed_estimate_holds(tmp_path):
    pattern = [-1, 0, 1, 2, 3]  # mean +5 pp, sd 7.9 pp: the CI's lower end sits at about zero with 5 seeds
    five = delta_store(tmp_path / "five", pattern)
    assert abs(five.comparisons[0].shift.low) <= 2.0
    assert 0.35 <= five.stability.agreement <= 0.75 and not five.stability.stable
    assert five.stability.seeds_needed == needed_seeds(pattern) == 20
    # With the seeds it asks for (the same spread four times over) the credit comes out about as often as promised.
    twenty = delta_store(tmp_path / "twenty", pattern * 4)
    assert twenty.credited and twenty.stability.seeds == 20
    assert twenty.stability.agreement >= STABLE_SHARE - 0.05 and twenty.stability.agreement > five.stability.agreement
    again = delta_store(tmp_path / "again", pattern)
    assert again.stability == five.stability  # its own generators: the same numbers every time


def test_stability_is_not_assessed_without_evidence_and_one_seed_has_no_spread(tmp_path):
    root = tmp_path / "store"
    for seed in range(3):
        write_method(root, "energy", seed, level_counts(15))
    (alone,) = judge(connect(Store(str(root))), "energy").tasks
    assert alone.stability.agreement is None and "rests on missing evidence" in alone.stability.text(False)
    write_method(root, "vanilla", 1, level_counts(2))
    (task,) = judge(connect(Store(str(root))), "energy", ["vanilla"]).tasks
    assert task.stability.agreement == 1.0 and task.stability.seeds_needed is None
    assert task.stability.note.startswith("1 shared seed with vanilla: no per-seed spread")


# -- two studies side by side --------------------------------------------------------------------------------------

def two_study_store(root):
    """Study A: energy clearly beats vanilla on PushCube and PullCube. Study B: the same on PushCube, a tie on
    PullCube (its credit flips); B also has PokeCube, where A has nothing; and pg only in A."""
    for seed in range(4):
        for study in ("A", "B"):
            write_method(root, "energy", seed, level_counts(15), study=study)
            write_method(root, "vanilla", seed, level_counts(5), study=study)
        write_method(root, "energy", seed, level_counts(15), task="PullCube-v1", study="A")
        write_method(root, "vanilla", seed, level_counts(4), task="PullCube-v1", study="A")
        write_method(root, "energy", seed, level_counts(10 + (1, -1)[seed % 2]), task="PullCube-v1", study="B")
        write_method(root, "vanilla", seed, level_counts(10), task="PullCube-v1", study="B")
        write_method(root, "energy", seed, level_counts(15), task="PokeCube-v1", study="B")
        write_method(root, "vanilla", seed, level_counts(3), task="PokeCube-v1", study="B")
        write_method(root, "pg", seed, level_counts(3), study="A")
    return Store(str(root))


def test_two_studies_side_by_side_mark_the_flip(tmp_path):
    store = two_study_store(tmp_path / "store")
    verdicts = {study: judge(connect(store, study=study), "energy", ["vanilla"], study=study) for study in "AB"}
    comparison = compare_studies("energy", "success_once", verdicts)
    assert comparison.flipped == ("PullCube-v1",) and comparison.exit_code == 1
    rows = [(r.task, r.study, r.credited, r.credit) for r in comparison.rows]
    assert rows == [("PokeCube-v1", "A", None, "only in B"), ("PokeCube-v1", "B", True, "only in B"),
                    ("PullCube-v1", "A", True, "FLIPS"), ("PullCube-v1", "B", False, "FLIPS"),
                    ("PushCube-v1", "A", True, "same"), ("PushCube-v1", "B", True, "same")]
    pull_b = comparison.rows[3]
    assert pull_b.answer == verdicts["B"].tasks[1].line.split(": ", 1)[1]
    assert pull_b.answer.startswith("NOT credited — explained by vanilla")
    assert pull_b.agreement == verdicts["B"].tasks[1].stability.agreement
    assert comparison.rows[0].answer == "not judged: the study has no PokeCube-v1 episodes of the method"

    out = invoke("--store", store.paths.root, "--method", "energy", "--baselines", "vanilla", "--study", "A",
                 "--study", "B")
    assert out.exit_code == 1, out.output
    lines = out.stdout.splitlines()
    assert lines[0] == "# pgsim verdict: energy on success_once, studies A, B side by side"
    table = [line for line in lines if line.startswith("| Pu")]
    assert [line.split(" | ")[1] for line in table] == ["A", "B", "A", "B"]
    assert [line.rstrip(" |").rsplit(" | ", 1)[1] for line in table] == ["FLIPS", "FLIPS", "same", "same"]
    assert lines[-1] == "credit flips between studies on 1 of 3 task(s): PullCube-v1"
    data = json.loads(invoke("--store", store.paths.root, "--method", "energy", "--baselines", "vanilla", "--study",
                             "B", "--study", "A", "--format", "json").stdout)
    assert data["studies"] == ["B", "A"] and data["flipped"] == ["PullCube-v1"] and data["exit_code"] == 1
    assert data["verdicts"]["A"] == json.loads(json.dumps(verdicts["A"].to_dict()))
    same = invoke("--store", store.paths.root, "--method", "energy", "--baselines", "vanilla", "--study", "A",
                  "--study", "A")  # a repeated name is one study
    assert same.exit_code == 0 and "side by side" not in same.stdout  # A credits energy on both of its tasks


def test_a_study_without_the_method_is_a_row_not_an_error(tmp_path):
    store = two_study_store(tmp_path / "store")
    out = invoke("--store", store.paths.root, "--method", "pg", "--baselines", "vanilla", "--study", "A", "--study",
                 "B")
    assert out.exit_code == 1, out.output
    (row,) = [line for line in out.stdout.splitlines() if line.startswith("| PushCube-v1 | B |")]
    assert "the store has no episodes of method 'pg' in study 'B'; it has: energy, vanilla" in row
    assert out.stdout.splitlines()[-1] == "the credit does not flip between studies on any of 1 task(s)"
    out = invoke("--store", store.paths.root, "--method", "l1", "--study", "A", "--study", "B")
    assert out.exit_code == 2 and out.stderr.startswith("error: no study judged 'l1': A: the store has no episodes")


# -- the CLI --------------------------------------------------------------------------------------------------

def invoke(*args):
    return CliRunner().invoke(app, ["verdict", *map(str, args)])


def test_cli_exit_codes_lines_and_json(tmp_path):
    winner = clear_winner_store(tmp_path / "winner")
    out = invoke("--store", winner.paths.root, "--method", "energy")
    assert out.exit_code == 0, out.output
    assert f"VERDICT {TASK}: credited" in out.stdout.splitlines()
    assert "sd > 20 pp or a CI wider than 50 pp" in out.stdout
    out = invoke("--store", winner.paths.root, "--method", "pg", "--baselines", "vanilla,energy")
    assert out.exit_code == 1
    (line,) = [line for line in out.stdout.splitlines() if line.startswith("VERDICT")]
    assert line.startswith(f"VERDICT {TASK}: NOT credited — explained by energy (shift Δ -")
    out = invoke("--store", winner.paths.root, "--method", "energy", "--format", "json", "--seed", "3")
    assert out.exit_code == 0
    data = json.loads(out.stdout)
    expected = judge(connect(winner, study="built"), "energy", study="built", seed=3).to_dict()
    assert data == json.loads(json.dumps(expected))
    assert data["credited"] is True and data["tasks"][0]["verdict_line"] == f"VERDICT {TASK}: credited"
    assert data["thresholds"] == {"seed_sd_pp": 20.0, "ci_width_pp": 50.0, "stability_resamples": 400,
                                  "gate_resamples": 1000, "stable_share": 0.8}
    assert data["tasks"][0]["stability"]["agreement"] == expected["tasks"][0]["stability"]["agreement"] == 1.0


@pytest.mark.parametrize("args, message", [
    (["--method", "nope"], "error: the store has no episodes of method 'nope' in study 'built'; it has: dr, energy, "
                           "l1, pg, smooth, vanilla (pass one of them to --method)"),
    (["--method", "energy", "--baselines", "vanilla,energie"], "error: baseline(s) energie unknown to the store"),
    (["--method", "energy", "--format", "yaml"], "error: --format 'yaml': expected text or json"),
    (["--method", "energy", "--metric", "held"], "error: --metric 'held': expected success_once or stable_success"),
    (["--method", "energy", "--study", "built", "--study", "other"],
     "error: --study 'other': store "),
])
def test_cli_errors_are_one_line_exit_2(tmp_path, args, message):
    store = clear_winner_store(tmp_path / "store", seeds=range(2))
    out = invoke("--store", store.paths.root, *args)
    assert out.exit_code == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and out.stderr.startswith(message)
    if "--study" in args:
        assert out.stderr.strip().endswith("has no study of that name; it holds built")


def test_cli_missing_store_and_empty_store(tmp_path):
    out = invoke("--store", tmp_path / "nowhere", "--method", "pg")
    assert out.exit_code == 2 and "does not exist" in out.stderr
    (tmp_path / "empty").mkdir()
    out = invoke("--store", tmp_path / "empty", "--method", "pg")
    assert out.exit_code == 2
    assert out.stderr.strip() == ("error: the store has no episodes of method 'pg'; it has: no episodes at all "
                                  "(pass one of them to --method)")


# -- the real toy store ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def toy_store(tmp_path_factory):
    folder = tmp_path_factory.mktemp("verdict toy")
    # 2,048 steps: enough that the toy's success rates are neither all 0 nor all 100 (about 5 s on one core).
    run_recorded(write_spec(folder, methods="[vanilla, pg]", seeds="[0, 1, 2]", budgets="[2048]"), folder / "store")
    return folder / "store"


def toy_seed_values(store_root, method):
    """Per seed: (shift average, worst shift) in %, from the Parquet rows, by plain Python."""
    cells = {}
    for path in (store_root / "episodes").rglob("*.parquet"):
        if "family=action_shift" not in str(path):
            continue
        for row in pq.read_table(path).to_pylist():
            if row["method"] == method:
                cells.setdefault(row["seed"], {}).setdefault(row["variant"], []).append(row["success_once"])
    return {seed: (100 * np.mean([np.mean(v) for v in variants.values()]),
                   100 * min(np.mean(v) for v in variants.values())) for seed, variants in sorted(cells.items())}


def test_toy_store_verdict_equals_a_recomputation(toy_store):
    result = judge(connect(Store(str(toy_store))), "pg")
    (task,) = result.tasks
    assert (task.task, task.budget, task.seeds) == ("PointMass1D-v0", 2048, (0, 1, 2))
    pg, vanilla = toy_seed_values(toy_store, "pg"), toy_seed_values(toy_store, "vanilla")
    (comparison,) = task.comparisons
    assert comparison.baseline == "vanilla" and comparison.seeds == (0, 1, 2)
    for index, got in ((0, comparison.shift), (1, comparison.worst)):
        deltas = [pg[s][index] - vanilla[s][index] for s in (0, 1, 2)]
        assert (got.mean_delta, got.low, got.high) == pytest.approx(loop_interval(deltas), abs=1e-9)
    beaten = comparison.shift.low > 0 and comparison.worst.low > 0
    assert task.credited == beaten == comparison.ruled_out
    assert task.missing_baselines == {name: "not in the store for this task" for name in ("smooth", "dr", "l1",
                                                                                          "energy")}
    rows = {row.item: row for row in task.checklist}
    assert rows["strict replay families"].detail == (
        "lacks action_ood, friction_proxy, true_friction, restitution, geometry (PointMass1D-v0 cannot run "
        "friction_proxy, true_friction, restitution, geometry)")
    stable = [row["stable_success"] for path in (toy_store / "episodes").rglob("*.parquet")
              for row in pq.read_table(path).to_pylist() if row["method"] == "pg"]
    assert any(f.startswith("stable-final-state evaluator is all-zero") for f in task.flags) == (not any(stable))


def test_toy_store_through_the_installed_cli(toy_store):
    expected = judge(connect(Store(str(toy_store))), "pg", ["vanilla"])
    out = subprocess.run([sys.executable, "-m", "pgsim.orchestrator", "verdict", "--store", str(toy_store),
                          "--method", "pg", "--baselines", "vanilla"], capture_output=True, text=True, timeout=300)
    assert out.returncode == expected.exit_code, out.stderr
    verdict_lines = [line for line in out.stdout.splitlines() if line.startswith("VERDICT")]
    assert verdict_lines == [expected.tasks[0].line]


def test_strict_replay_win_counts_beside_the_gate(tmp_path):
    """Per task, M against each baseline over the strict families, counted as Tables III / IX count (higher mean
    over seeds wins, equal means tie); shown in the text, JSON and report, and not part of the gate."""
    strict = ("action_ood", "friction_proxy", "true_friction", "restitution", "geometry")
    root = tmp_path / "store"
    for seed in range(3):
        write_method(root, "energy", seed, level_counts(15), nominal=15, extra_families=strict)
        write_method(root, "vanilla", seed, level_counts(10), nominal=10, extra_families=strict)
        write_method(root, "l1", seed, level_counts(15), nominal=15, extra_families=strict[:2])
        write_method(root, "smooth", seed, level_counts(5), nominal=18 if seed else 15, extra_families=strict[:1])
    con = connect(Store(str(root)))
    result = judge(con, "energy", ["vanilla", "l1", "smooth"])
    wins = {w.baseline: w for w in result.tasks[0].strict_wins}
    assert wins["vanilla"].won == ("nominal", *strict) and not wins["vanilla"].tied and not wins["vanilla"].lost
    # l1 has three of the strict families, at energy's level: ties; smooth two, above it on the mean over seeds
    assert wins["l1"].families == ("nominal", "action_ood", "friction_proxy") and wins["l1"].tied == wins["l1"].families
    assert wins["smooth"].lost == ("nominal", "action_ood") and not wins["smooth"].won
    text = render_text(result)
    assert "- vs vanilla: won 6, tied 0, lost 0 of 6" in text and "- vs l1: won 0, tied 3, lost 0 of 3" in text
    assert "- vs smooth: won 0, tied 0, lost 2 of 2" in text
    assert result.to_dict()["tasks"][0]["strict_wins"][0]["won"] == ["nominal", *strict]
    # the gate is the paired shift CI alone: l1's tie on shift leaves energy not credited, although smooth, which
    # wins every strict family it has, is ruled out on shift
    task = result.tasks[0]
    assert not task.credited and "l1" in task.explained_by and "smooth" not in task.explained_by
