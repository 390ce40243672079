"""`pgsim report`: one self-contained HTML evidence bundle, checked in a real headless Chromium (no console errors,
figures visible in a screenshot) and against independent recomputations of its summaries from the Parquet rows."""

import base64
import datetime
import html.parser
import re
import subprocess
import sys
from collections import defaultdict
from importlib import metadata
from pathlib import Path

import matplotlib.image
import numpy as np
import pyarrow.dataset as ds
import pytest
from conftest import tiny_spec
from test_figures import episode_trace, toy_positions, write_trajectories
from test_tables import run_recorded

from pgsim.analysis import report as report_module
from pgsim.analysis.report import UnknownMethod, UnknownStudy, build_report, summaries, write_report
from pgsim.analysis.tables import TABLES, MissingEvidence, UnknownBudget
from pgsim.analysis.vocabulary import FAMILY_LABELS
from pgsim.store.files import Store
from pgsim.store.synthetic import SYNTHETIC_METHODS, write_synthetic_store

pytestmark = [pytest.mark.browser]

CHROMIUM = "/usr/bin/chromium"
INSTALL_HINT = ("run scripts/ensure_chromium.sh as root (it runs `apt-get update && apt-get install -y "
                "--no-install-recommends chromium`)")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--no-first-run", "--enable-logging=stderr", "--v=0",
                  "--hide-scrollbars"]
# Console messages as Chromium logs them with --enable-logging=stderr ("INFO:CONSOLE:1] ..." or "CONSOLE(1)"),
# plus the words of uncaught exceptions, failed loads and blocked (CSP) loads. The report has no script, so any
# console line at all is a fault.
CONSOLE_PROBLEM = re.compile(r":CONSOLE[:(]|Uncaught|Failed to load|violates the following Content Security Policy")
# Screenshots at half scale: a whole report fits in one capture without a huge image.
SCALE, WIDTH, HEIGHT = 0.5, 1200, 24000
TOY_SPEC = tiny_spec("toy-report", seeds=[0, 1], budgets=[512], replay={"trajectories": 2})


def chromium() -> str:
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"{CHROMIUM} is missing: {INSTALL_HINT}")
    return CHROMIUM


def load_in_chromium(page: Path, screenshot: Path, profile: Path) -> list[str]:
    """Load `page` in headless Chromium, screenshot it, and return the console-problem lines of its log."""
    done = subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                           f"--force-device-scale-factor={SCALE}", f"--window-size={WIDTH},{HEIGHT}",
                           f"--screenshot={screenshot}", page.resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and screenshot.is_file(), done.stderr[-2000:]
    return [line for line in done.stderr.splitlines() if CONSOLE_PROBLEM.search(line)]


def coloured_mask(screenshot: Path) -> np.ndarray:
    """Pixels with a saturated colour: plot marks. The report's own CSS is greys only."""
    rgb = matplotlib.image.imread(screenshot)[..., :3]
    return rgb.max(axis=2) - rgb.min(axis=2) > 0.25


def vertical_bands(mask: np.ndarray, gap: int = 12) -> list[tuple[int, int]]:
    rows = np.flatnonzero(mask.sum(axis=1) > 3)
    if rows.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(rows) > gap)
    starts, ends = np.r_[rows[0], rows[cuts + 1]], np.r_[rows[cuts], rows[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


class Outline(html.parser.HTMLParser):
    """Which table headings and figures each <section> holds, and every URL-bearing attribute."""

    def __init__(self):
        super().__init__()
        self.section, self.sections, self.urls = None, defaultdict(list), []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "section":
            self.section = attrs["id"]
        elif tag in ("h3", "figure") and self.section:
            self.sections[self.section].append(attrs["id"])
        for name in ("src", "href", "srcset", "action", "poster", "data", "background"):
            if name in attrs:
                self.urls.append(attrs[name])


def outline(text: str) -> Outline:
    parser = Outline()
    parser.feed(text)
    return parser


@pytest.fixture(scope="module")
def synthetic_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("report") / "synthetic store"
    write_synthetic_store(str(root), tasks=("PushCube-v1", "PullCube-v1"), seeds=range(3), episodes=4,
                          rng=np.random.default_rng(2))
    for method, kind in (("vanilla", "shortcut"), ("pg", "coast")):
        write_trajectories(root, "synthetic", "PointMass1D-v0", "nominal", f"toy-{method}",
                           episode_trace(method, 0, 0, toy_positions(kind, 0.0)))
    return root


@pytest.fixture(scope="module")
def synthetic_report(synthetic_store, tmp_path_factory):
    path, report = write_report(Store(str(synthetic_store)), tmp_path_factory.mktemp("out") / "bundle.html")
    return path, report


@pytest.fixture(scope="module")
def toy_store(tmp_path_factory):
    folder = tmp_path_factory.mktemp("toy")
    spec_path = folder / "toy.yaml"
    spec_path.write_text(TOY_SPEC)
    run_recorded(spec_path, folder / "store")
    return folder / "store"


def rows_of(root: Path, table: str) -> list[dict]:
    return ds.dataset(root / table, format="parquet", partitioning="hive").to_table().to_pylist()


def test_report_loads_in_chromium_without_console_errors_and_shows_its_figures(synthetic_report, tmp_path):
    path, report = synthetic_report
    assert report.figures == ["2", "3", "4", "5", "6", "7", "8", "12", "learning"] and not report.errors
    problems = load_in_chromium(path, tmp_path / "shot.png", tmp_path / "profile")
    assert problems == []
    coloured = coloured_mask(tmp_path / "shot.png")
    blank_tail = coloured.shape[0] // 20
    assert not coloured[-blank_tail:].any(), "the report is taller than the screenshot; raise HEIGHT"
    bands = vertical_bands(coloured)
    assert len(bands) >= len(report.figures)
    assert coloured.sum() > 20_000 * len(report.figures) * SCALE ** 2

    # The same page with every figure swapped for a 1x1 white PNG has (almost) no coloured pixels: what the
    # check above counts are the figures.
    white = base64.b64encode(matplotlib_png_white()).decode()
    control = tmp_path / "control.html"
    control.write_text(re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", f"data:image/png;base64,{white}",
                              path.read_text()))
    assert load_in_chromium(control, tmp_path / "control.png", tmp_path / "profile2") == []
    assert coloured_mask(tmp_path / "control.png").sum() < 0.01 * coloured.sum()


def matplotlib_png_white() -> bytes:
    import io

    buffer = io.BytesIO()
    matplotlib.image.imsave(buffer, np.ones((1, 1, 3)), format="png")
    return buffer.getvalue()


def test_the_console_check_catches_injected_errors(synthetic_report, tmp_path):
    path, _ = synthetic_report
    # Into the real report: a script and an external image, both refused by its Content-Security-Policy.
    injected = tmp_path / "injected.html"
    injected.write_text(path.read_text().replace(
        "</body>", '<script>console.error("deliberate")</script><img src="https://example.invalid/x.png"></body>'))
    problems = load_in_chromium(injected, tmp_path / "injected.png", tmp_path / "p1")
    assert any("inline script" in line for line in problems) and any("example.invalid" in line for line in problems)
    # A page without a policy: the script runs and throws.
    thrower = tmp_path / "thrower.html"
    thrower.write_text('<!DOCTYPE html><html><body><p>x</p><script>throw new Error("deliberate boom")</script>'
                       "</body></html>")
    problems = load_in_chromium(thrower, tmp_path / "thrower.png", tmp_path / "p2")
    assert any("Uncaught Error: deliberate boom" in line for line in problems)


def test_report_is_self_contained(synthetic_report):
    text = synthetic_report[0].read_text()
    assert re.search(r"https?://", text) is None
    assert re.search(r"@import|url\(", text) is None
    urls = outline(text).urls
    assert urls and all(url.startswith("data:image/png;base64,") for url in urls)
    assert '<meta http-equiv="Content-Security-Policy" content="default-src \'none\'; img-src data:' in text
    assert "<script" not in text


def test_sections_follow_table_iv_and_hold_every_registry_table(synthetic_report):
    path, report = synthetic_report
    sections = outline(path.read_text()).sections
    assert list(sections)[:7] == ["verdict", "claims", "source", "replay", "baselines", "uncertainty", "failures"]
    assert "claims-paper-yaml" in sections["claims"]  # the seed paper's claims, checked against this study
    assert "figure-learning" in sections["source"] and "summary-source-summary" in sections["source"]
    assert {"figure-4", "figure-5", "summary-held-out-replay-summary"} <= set(sections["replay"])
    assert {"figure-3", "figure-8"} <= set(sections["baselines"])
    assert "summary-paired-seed-bootstrap" in sections["uncertainty"]
    assert {"figure-2", "summary-stable-state-audit"} <= set(sections["failures"])
    # Every registry table is shown in its section or listed as missing, with its reason, never dropped.
    missing = dict(report.missing)
    for name in TABLES:
        anchor = f"table-{name.lower()}"
        shown = [key for key, items in sections.items() if anchor in items]
        assert (shown == [report_module.TABLE_SECTIONS.get(name, "other")]) != (f"table {name}" in missing)
    assert "table VI" in missing and "toy" in missing["table VI"]  # the synthetic store has no exploit criterion
    assert "visual_cost" in missing["summary visual audit"]
    assert all(f"<b>{item}</b>" in path.read_text() for item in missing)


def test_header_names_store_studies_counts_version_and_time(synthetic_store, synthetic_report):
    text = synthetic_report[0].read_text()
    episodes, train_log = len(rows_of(synthetic_store, "episodes")), len(rows_of(synthetic_store, "train_log"))
    trajectories = len(rows_of(synthetic_store, "trajectories"))
    escaped = str(synthetic_store.resolve()).replace("'", "&#x27;")
    assert f"<td>Store</td><td>{escaped}</td>" in text
    assert "<td>Studies</td><td>synthetic</td>" in text
    assert "<td>Budget</td><td>131,072 env steps, every table and figure</td>" in text  # the store's only budget
    assert (f"episodes {episodes:,}, train_log {train_log:,}, frames 0, trajectories {trajectories:,}, cells 0"
            in text)
    assert f"<td>pgsim version</td><td>{metadata.version('pgsim')}</td>" in text
    (stamp,) = re.findall(r"<td>Generated</td><td>([^<]+)</td>", text)
    age = datetime.datetime.now(datetime.UTC) - datetime.datetime.fromisoformat(stamp)
    assert datetime.timedelta(0) <= age < datetime.timedelta(hours=1)


def test_source_and_stable_summaries_equal_a_recomputation(synthetic_store):
    from pgsim.store.duck import connect

    rows = rows_of(synthetic_store, "episodes")
    con = connect(Store(str(synthetic_store)))
    source = summaries.source_summary(con)
    per_seed = defaultdict(list)
    for r in rows:
        if r["family"] == "nominal":
            per_seed[r["task"], r["method"], r["seed"]].append(r["success_once"])
    assert len(source.rows) == 2 * 9
    for task, method_label, budget, cost_term, lam, dr, seeds, success in source.rows:
        method = {"Vanilla": "vanilla", "Smooth": "smooth", "DR": "dr", "PG": "pg", "PG+DR": "pg+dr", "L1": "l1",
                  "Energy": "energy"}.get(method_label, method_label)
        values = [100 * np.mean(v) for (t, m, _), v in sorted(per_seed.items()) if (t, m) == (task, method)]
        assert success == f"{np.mean(values):.1f} ± {np.std(values, ddof=1):.1f}" and seeds == "0,1,2"
        first = next(r for r in rows if r["method"] == method)
        assert lam == f"{first['lambda']:g}" and budget == 131072
        assert (cost_term == "none") == (first["cost"] == "none") and (dr == "off") == (first["dr"] is None)
    stable = summaries.stable_audit(con)
    for task, method_label, episodes, families, event, held, transient in stable.rows:
        mine = [r for r in rows if r["task"] == task and summaries.label(r["method"]) == method_label]
        assert episodes == len(mine) and families == 7
        assert event == pytest.approx(100 * np.mean([r["success_once"] for r in mine]))
        assert held == pytest.approx(100 * np.mean([r["stable_success"] for r in mine])) == 0.0  # the paper's zero
        assert transient == pytest.approx(event)


def test_bootstrap_summary_pairs_the_recomputed_seed_values(synthetic_store):
    from pgsim.analysis.stats import paired_bootstrap
    from pgsim.store.duck import connect

    rows = rows_of(synthetic_store, "episodes")
    shift = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["family"] == "action_shift":
            shift[r["task"], r["method"], r["seed"]][r["variant"]].append(r["success_once"])
    table = summaries.bootstrap_summary(connect(Store(str(synthetic_store))))
    assert len(table.rows) == 2 * 8  # every method but pg, on both tasks
    for task, budget, method_label, baseline, seeds, mine, base, delta, positive in table.rows:
        assert baseline == "PG" and seeds == 3 and budget == 131072
        method = next(m for (t, m, _) in shift if summaries.label(m) == method_label)

        def per_seed(name):
            return [100 * np.mean([np.mean(v) for v in shift[task, name, s].values()]) for s in range(3)]

        a, b = per_seed(method), per_seed("pg")
        assert (mine, base) == (f"{np.mean(a):.1f}", f"{np.mean(b):.1f}")
        # The interval is stats.paired_bootstrap's (tested against a plain loop in its own tests) on these seed
        # values, each row from a fresh generator, so any row can be reproduced alone.
        result = paired_bootstrap(a, b, summaries.BOOTSTRAP_RESAMPLES, rng=np.random.default_rng(0))
        assert result.low <= result.mean_delta <= result.high
        assert delta == f"{np.mean(a) - np.mean(b):+.1f} [{result.low:+.1f}, {result.high:+.1f}]"
        assert positive == f"{100 * result.prob_positive:.1f}"


def test_toy_store_report_embeds_table_vi_and_real_trajectories(toy_store, tmp_path):
    path, report = write_report(Store(str(toy_store)), tmp_path / "toy.html")
    assert "VI" in report.tables and "2" in report.figures and "learning" in report.figures
    assert not report.errors
    missing = dict(report.missing)
    assert "figure 4" in missing and "strict-replay" in missing["figure 4"]
    assert "figure 3" in missing and "energy-sweep" in missing["figure 3"]
    sections = outline(path.read_text()).sections
    assert "table-vi" in sections["failures"] and "figure-2" in sections["failures"]


def test_a_failing_table_is_shown_as_an_error_and_the_rest_still_renders(synthetic_store, monkeypatch):
    def broken(con, study=None, budget=None):
        raise RuntimeError("deliberate bug\nsecond line")

    def absent(con, study=None, budget=None):
        raise MissingEvidence("Table Z needs nothing the store has")

    monkeypatch.setattr(report_module, "TABLES", {"ZZ": broken, "VII": TABLES["VII"], "ZY": absent})
    monkeypatch.setattr(report_module, "FIGURES", {"learning": report_module.FIGURES["learning"]})
    monkeypatch.setattr(report_module, "SUMMARIES", {})
    moment = datetime.datetime(2026, 1, 2, 3, 4, 5, tzinfo=datetime.UTC)
    report = build_report(Store(str(synthetic_store)), generated_at=moment)
    assert report.errors == [("table ZZ", "RuntimeError: deliberate bug")]
    assert ("table ZY", "Table Z needs nothing the store has") in report.missing
    assert "VII" in report.tables and report.figures == ["learning"]
    assert '<section id="errors">' in report.html
    assert "<td>Generated</td><td>2026-01-02T03:04:05+00:00</td>" in report.html
    sections = outline(report.html).sections
    assert "table-vii" in sections["replay"] and "table-zz" not in str(sections)


def test_pgsim_report_cli(toy_store, tmp_path):
    out = tmp_path / "nested dir" / "r.html"
    command = [sys.executable, "-m", "pgsim.orchestrator", "report", "--store", str(toy_store)]
    done = subprocess.run([*command, "--out", str(out), "--study", "toy-report"], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == str(out.resolve()) and out.is_file()
    assert "missing evidence: figure 4: Fig. 4 needs strict-replay episodes" in done.stderr
    assert "<td>Studies</td><td>toy-report</td>" in out.read_text()
    bad = subprocess.run([*command, "--out", str(out), "--study", "nope"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2
    assert bad.stderr.strip() == (f"error: --study 'nope': store {toy_store.resolve()} has no study of that name; it "
                                  "holds toy-report")
    nowhere = subprocess.run([*command[:-1], str(tmp_path / "absent")], capture_output=True, text=True, timeout=300)
    assert nowhere.returncode == 2 and len(nowhere.stderr.strip().splitlines()) == 1


def test_the_verdict_judges_pg_and_every_method_outside_the_cheap_controls(synthetic_store, synthetic_report):
    from pgsim.analysis.verdict import judge
    from pgsim.store.duck import connect

    path, report = synthetic_report
    text = path.read_text()
    # The synthetic store's methods: the seven built-ins and energy@0.02, energy@0.1.
    assert report.judged == ["pg", "pg+dr", "energy@0.02", "energy@0.1"] and report.metric == "success_once"
    assert report.judged_because == ("pg and each method outside the cheap-control baselines (vanilla, smooth, dr, "
                                     "pg, l1, energy) that the store has")
    assert ('<p class="judged">Judged on success_once: pg, pg+dr, energy@0.02, energy@0.1 (pg and each method '
            "outside the cheap-control baselines") in text
    assert [f"verdict {name}" for name in report.judged] == [t for t in report.tables if t.startswith("verdict")]
    assert outline(text).sections["verdict"][:2] == ["verdict-pg", "verdict-pg-1"]
    for method in report.judged:
        verdict = judge(connect(Store(str(synthetic_store))), method)
        assert len(verdict.tasks) == 2
        for task in verdict.tasks:
            stability = task.stability
            assert f"<td>{task.line}</td><td>{'stable' if stability.stable else 'UNSTABLE'}: " \
                   f"{stability.agreement:.0%} of 400 seed resamples repeat it;" in text
            for row in task.checklist:
                assert f"<td>{row.item}</td><td>{'yes' if row.present else 'MISSING'}</td>" in text
            assert task.strict_wins  # the synthetic store has every strict family
            for wins in task.strict_wins:
                assert (f"<td>{task.task}</td><td>{wins.baseline}</td><td class=\"num\">{len(wins.families)}</td>"
                        f"<td>{', '.join(wins.won) or '-'}</td>") in text


def test_a_store_of_cheap_controls_judges_each_but_vanilla_and_method_picks_one(tmp_path):
    root = tmp_path / "no pg"
    methods = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "energy", "l1")]
    write_synthetic_store(str(root), tasks=("PushCube-v1",), methods=methods, seeds=range(3), episodes=4,
                          families=("nominal", "action_shift"), train_iterations=2)
    report = build_report(Store(str(root)))
    assert report.judged == ["l1", "energy"] and "verdict l1" in report.tables and "verdict energy" in report.tables
    assert report.judged_because == ("the store has no pg and no method outside the cheap-control baselines: each "
                                     "method but vanilla, against the others")
    assert "Nothing in this store for this row" not in report.html.split('<section id="source">')[0]
    one = build_report(Store(str(root)), method="energy", metric="stable_success")
    assert one.judged == ["energy"] and one.judged_because == "the method --method names"
    assert [t for t in one.tables if t.startswith("verdict")] == ["verdict energy"]
    assert "Checklist (Table IV) behind the verdict for energy on stable_success" in one.html
    assert "VERDICT PushCube-v1 [stable_success]: NOT credited" in one.html  # the synthetic stable rate is 0
    with pytest.raises(UnknownMethod, match=r"^--method 'pg': the study has no episodes of it; it has: vanilla, "
                                            r"l1, energy$"):
        build_report(Store(str(root)), method="pg")
    with pytest.raises(UnknownMethod, match=r"^--metric 'held': expected success_once or stable_success$"):
        build_report(Store(str(root)), metric="held")
    only_vanilla = tmp_path / "vanilla"
    write_synthetic_store(str(only_vanilla), tasks=("PushCube-v1",), methods=methods[:1], seeds=range(2), episodes=2,
                          families=("nominal", "action_shift"), train_iterations=2)
    bare = build_report(Store(str(only_vanilla)))
    assert bare.judged == [] and dict(bare.missing)["verdict"] == ("the checklist verdict needs a method besides "
                                                                   "vanilla; the store has none")


def test_pgsim_report_cli_method_and_metric(tmp_path):
    from typer.testing import CliRunner

    from pgsim.orchestrator.cli import app

    root = tmp_path / "store"
    methods = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "energy")]
    write_synthetic_store(str(root), tasks=("PushCube-v1",), methods=methods, seeds=range(2), episodes=2,
                          families=("nominal", "action_shift"), train_iterations=2)
    command = ["report", "--store", str(root), "--out", str(tmp_path / "r.html")]
    done = CliRunner().invoke(app, [*command, "--metric", "stable_success"])
    assert done.exit_code == 0, done.output
    assert done.stdout.splitlines()[0] == ("verdict on stable_success: energy (the store has no pg and no method "
                                           "outside the cheap-control baselines: each method but vanilla, against "
                                           "the others)")
    for extra, message in ((["--method", "pg"], "error: --method 'pg': the study has no episodes of it; it has: "
                                                "vanilla, energy"),
                           (["--metric", "x"], "error: --metric 'x': expected success_once or stable_success")):
        bad = CliRunner().invoke(app, [*command, *extra])
        assert bad.exit_code == 2 and bad.stdout == "" and bad.stderr.strip() == message


# -- one budget for the whole bundle ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_budget_store(tmp_path_factory):
    """One study whose runs have checkpoints at 65,536 and 131,072 steps (as dags/budget-262k.yaml has two)."""
    root = tmp_path_factory.mktemp("two budgets") / "store"
    write_synthetic_store(str(root), tasks=("PushCube-v1",), seeds=range(3), episodes=3, budgets=(65536, 131072),
                          rng=np.random.default_rng(4))
    return root


def recording(registry: dict, calls: dict, kind: str) -> dict:
    """The registry with each entry wrapped to remember the budget the report passes it, and its result."""
    def wrap(name, make):
        def made(con, study=None, budget=None):
            result = make(con, study, budget)
            calls[kind, name] = (budget, result)
            return result
        return made
    return {name: wrap(name, make) for name, make in registry.items()}


@pytest.mark.parametrize("budget", [None, 65536])
def test_every_section_shows_the_same_budget_fig_4_beside_table_ix(two_budget_store, monkeypatch, budget):
    calls: dict = {}
    monkeypatch.setattr(report_module, "TABLES", recording(TABLES, calls, "table"))
    monkeypatch.setattr(report_module, "FIGURES", recording(report_module.FIGURES, calls, "figure"))
    report = build_report(Store(str(two_budget_store)), budget=budget)
    shown = budget or 131072  # the largest unless asked
    assert (report.study, report.budget) == ("synthetic", shown) and not report.errors
    assert {budget for budget, _ in calls.values()} == {shown}
    assert {("figure", "4"), ("table", "IX"), ("figure", "5"), ("table", "XI"), ("figure", "8"),
            ("table", "XII")} <= set(calls)
    # Fig. 4 and Table IX show the same checkpoints: each Table IX cell is the heatmap's cell of that method and
    # family (both: the mean over seeds of the per-seed family success).
    heatmap = calls["figure", "4"][1]
    assert heatmap.budget == shown and heatmap.data["PushCube-v1"]["budget"] == shown
    panel = heatmap.data["PushCube-v1"]
    table = calls["table", "IX"][1]
    assert table.title.endswith(f"(synthetic, {shown:,} steps)") and "Budget" not in table.columns
    label_to_family = {label: family for family, label in FAMILY_LABELS.items()}
    for row in table.rows:
        family = label_to_family[row[1]]
        for method, value in zip(("pg", "l1", "energy"), row[2:]):
            expected = panel["success"][panel["methods"].index(method), panel["families"].index(family)]
            assert float(value) == pytest.approx(expected, abs=0.05 + 1e-9)
    # The page says it: the header, the title, every figure's caption.
    other = 65536 if shown == 131072 else 131072
    assert (f"<td>Budget</td><td>{shown:,} env steps, every table and figure; the study also has {other:,} "
            "(pgsim report --budget B)</td>") in report.html
    assert f"<h1>Evidence bundle of study &#x27;synthetic&#x27; at {shown:,} steps</h1>" in report.html
    captions = re.findall(r"<figcaption>([^<]*)</figcaption>", report.html)
    assert len(captions) == len(report.figures) >= 5
    assert all(caption.endswith(f"(study synthetic, {shown:,} env steps)") for caption in captions)


def test_a_budget_or_study_the_store_lacks_is_one_line(two_budget_store, tmp_path):
    with pytest.raises(UnknownBudget) as caught:
        build_report(Store(str(two_budget_store)), budget=4096)
    assert str(caught.value) == ("budget 4,096 steps: study 'synthetic' has no replay episodes there; it has "
                                 "65,536 and 131,072 steps (pass one of them to --budget)")
    root = tmp_path / "two studies"
    pair = [m for m in SYNTHETIC_METHODS if m["name"] in ("vanilla", "pg")]
    for study in ("alpha", "beta"):
        write_synthetic_store(str(root), study=study, tasks=("PushCube-v1",), methods=pair, seeds=range(2),
                              episodes=2, families=("nominal", "action_shift"), train_iterations=2)
    with pytest.raises(UnknownStudy, match=r"several studies \(alpha, beta\): pass --study NAME$"):
        build_report(Store(str(root)))
    assert build_report(Store(str(root)), "beta").study == "beta"
