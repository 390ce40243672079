"""The evidence bundle (paper Table IV) as one self-contained HTML file.

Sections follow Table IV's rows: source task, held-out replay, control baselines, uncertainty, failures and
audits. Each holds the bundle's own summaries, every table of `pgsim.analysis.tables.TABLES` that belongs to it
(whatever the registry holds when the report runs) and its figures. Whatever a store cannot show is listed under
"Missing evidence" with the reason, never left out silently or drawn as an empty plot.

A bundle shows one study (the store's selection rule: the one asked for, else its only one) at one training
budget: the one asked for, else the study's largest. Every summary, table, figure and the verdict is given that
same budget, so a figure never shows other checkpoints than the table beside it; the header names the budget and
any others the study has.

The file needs nothing else: figures are base64 PNG, CSS is inline, there is no script, and a Content-Security-
Policy forbids loading anything (a browser reports any attempt as a console error).
"""

from __future__ import annotations

import base64
import datetime
import html
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import duckdb
import numpy as np

from pgsim.analysis import figures as figure_module
from pgsim.analysis.audit_data import attach_audit_settings, audit_settings
from pgsim.analysis.claims import claims_table, evaluate_claims
from pgsim.analysis.figures import FIGURES, FigureResult, family_seed_success
from pgsim.analysis.formatting import pct, pm
from pgsim.analysis.replay_settings import replay_settings_text, study_environment_mix
from pgsim.analysis.report_verdict import (
    PLAIN_RL,
    VERDICT_METHOD,  # noqa: F401  (report.VERDICT_METHOD, as before)
    UnknownMethod,
    judged_methods,
    verdict_tables,
)
from pgsim.analysis.stats import mean_and_sd, pair_seeds, paired_bootstrap
from pgsim.analysis.tables import (
    TABLE_SECTIONS,
    TABLES,
    MissingEvidence,
    TableResult,
    at_budget,
    check_budget,
    largest_budget,
    of_study,
    query_rows,
    study_budgets,
)
from pgsim.analysis.verdict import DEFAULT_METRIC, METRICS
from pgsim.analysis.vocabulary import FAMILY_LABELS, LEARNED_SAFETY_METHOD, encoder_label, method_order
from pgsim.analysis.vocabulary import short_label as label
from pgsim.errors import AnalysisError
from pgsim.schema.claims import load_claims, packaged_claims
from pgsim.schema.registry import COST_FORMS, FAMILIES
from pgsim.store.duck import connect
from pgsim.store.files import Store, resolve_study
from pgsim.store.paths import StoreError

# (key, heading, minimum report, why it matters): Table IV of the paper.
SECTIONS = [
    ("verdict", "Checklist verdict", "", "Could a method's robustness already be explained by a cheap action-cost "
     "baseline under the same held-out shifts? (`pgsim verdict --method NAME`; `pgsim report --method NAME` judges "
     "one method only)"),
    ("claims", "The paper's claims", "", "Each claim of the paper's results (a claims file; by default the seed "
     "paper's, claims/paper.yaml) checked against this study: holds, fails, undecided (its paired-seed CI straddles "
     "the boundary) or missing (the study that supplies it is not here). `pgsim claims --store S` prints it."),
    ("source", "Source task", "Nominal success, reward terms, training budget",
     "Shows what the policy was actually optimized to satisfy."),
    ("replay", "Held-out replay", "Mean and worst success under action, contact, material, and geometry shifts",
     "Tests whether success depends on one simulator setting."),
    ("baselines", "Control baselines", "Action norm, L1 effort, squared energy, smoothness, and randomization",
     "Rules out cheap effort explanations before crediting a learned safety signal."),
    ("uncertainty", "Uncertainty", "Paired seeds or bootstrap intervals",
     "Prevents high-variance central estimates from becoming mechanism claims."),
    ("failures", "Failures and audits", "Stable-state tests, qualitative rollouts, visual manifold audits, negative "
     "baselines", "Makes the non-deployment boundary explicit."),
    ("other", "Other tables", "Tables of the registry that no Table IV row names", ""),
]
# Where each figure goes (each table's section is in its tables.REGISTRY entry: TABLE_SECTIONS); a figure or table
# with no section lands in "other".
FIGURE_SECTIONS = {"learning": "source", "4": "replay", "5": "replay", "6": "replay", "7": "replay", "3": "baselines",
                   "8": "baselines", "12": "baselines", "2": "failures", "9": "failures", "10": "uncertainty",
                   "11": "failures", "13": "failures"}
BOOTSTRAP_RESAMPLES = 10_000


class UnknownStudy(AnalysisError):
    """--study names a study the store does not hold (or it holds several and none was named)."""


@dataclass
class Report:
    """What went into a bundle: the HTML, and what each section showed or lacked."""

    html: str
    study: str | None = None
    budget: int | None = None
    """the study and the training budget every section shows"""
    tables: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    missing: list[tuple[str, str]] = field(default_factory=list)
    """(item, why) for every table, figure or summary whose inputs the store lacks"""
    errors: list[tuple[str, str]] = field(default_factory=list)
    """(item, error) for every item that failed for another reason (a bug, not a gap in the store)"""
    judged: list[str] = field(default_factory=list)
    """the methods the checklist verdict judges, and why those (`judged_because`)"""
    judged_because: str = ""
    metric: str = DEFAULT_METRIC


# -- the bundle's own summaries --------------------------------------------------------------------------------
def _pct(mean: float, sd: float) -> str:
    return pm(100 * mean, 100 * sd)  # fractions as '% ± sd', the mean alone where sd is undefined


SOURCE_SQL = """
WITH methods AS (SELECT DISTINCT study, train_cell_id, cost, "lambda", dr FROM episodes
                 WHERE family = 'nominal' AND ($study IS NULL OR study = $study))
SELECT s.task, s.method, s.budget, m.cost, m."lambda" AS "lambda", m.dr, s.seed, s.source
FROM seed_summary s JOIN methods m ON s.study = m.study AND s.train_cell_id = m.train_cell_id
WHERE s.source IS NOT NULL AND ($budget IS NULL OR s.budget = $budget)
ORDER BY s.task, s.budget, s.seed
"""


def source_summary(con: duckdb.DuckDBPyConnection, study: str | None = None,
                   budget: int | None = None) -> TableResult:
    """Per task x method x budget (`budget` only, when given): the reward's cost term, lambda, train-time DR,
    seeds and nominal (source) success, % mean ± sd over seeds."""
    rows = query_rows(con, SOURCE_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence(f"source summary needs nominal-family episodes{of_study(study)}{at_budget(budget)}; "
                              "the store has none — add `nominal` to `replay.families`")
    groups: dict[tuple, list] = {}
    for row in rows:
        key = (row["task"], row["method"], row["budget"], row["cost"], row["lambda"], row["dr"])
        groups.setdefault(key, []).append(row)
    rank = {name: index for index, name in enumerate(method_order(row["method"] for row in rows))}
    body = []
    for (task, method, budget, cost, lam, dr), mine in sorted(groups.items(),
                                                              key=lambda kv: (kv[0][0], kv[0][2], rank[kv[0][1]])):
        seeds = sorted({row["seed"] for row in mine})
        cost_term = "none" if cost == "none" else f"λ·{COST_FORMS.get(cost, cost).split(' (')[0]}"
        body.append([task, label(method), budget, cost_term, f"{lam:g}", _dr_text(dr), ",".join(map(str, seeds)),
                     _pct(*mean_and_sd([row["source"] for row in mine]))])
    return TableResult("Source task: training reward r_t − λ·c(a_t), budget and nominal success (% mean ± sd over "
                       "seeds)", ["Task", "Method", "Budget", "Cost term c", "λ", "Train-time DR", "Seeds",
                                  "Nominal success"], body)


def _dr_text(dr: str | None) -> str:
    if dr is None:
        return "off"
    spec = json.loads(dr)
    scale = spec.get("scale", [1, 1])
    return f"scale {scale[0]:g}–{scale[1]:g}, noise {spec.get('noise', 0):g}"


def replay_summary(con: duckdb.DuckDBPyConnection, study: str | None = None,
                   budget: int | None = None) -> TableResult:
    """Per task x method at `budget` (default: the study's largest), per replay family: mean over seeds of the
    family success (variants weighted equally) and, in brackets, of the worst variant."""
    budget = budget if budget is not None else largest_budget(con, study)
    rows = family_seed_success(con, list(FAMILIES), study, budget)
    if not any(row["family"] != "nominal" for row in rows):
        raise MissingEvidence(f"held-out replay summary needs episodes of a shifted family{of_study(study)}"
                              f"{at_budget(budget)}; the store has only nominal replay (or none) — add shift "
                              "families to `replay.families`")
    families = [f for f in FAMILIES if any(row["family"] == f for row in rows)]
    cells: dict[tuple, dict[str, list]] = {}
    budgets: dict[str, int] = {}
    for row in rows:
        cell = cells.setdefault((row["task"], row["method"]), {}).setdefault(row["family"], [])
        cell.append((row["success"], row["worst"]))
        budgets[row["task"]] = row["budget"]
    body = []
    for task in sorted(budgets):
        for method in method_order(m for t, m in cells if t == task):
            row = [task, label(method), budgets[task]]
            for family in families:
                values = cells[task, method].get(family)
                if not values:
                    row.append("—")
                elif family == "nominal":
                    row.append(pct(np.mean([v[0] for v in values])))
                else:
                    row.append(f"{pct(np.mean([v[0] for v in values]))} "
                               f"({pct(np.mean([v[1] for v in values]))})")
            body.append(row)
    return TableResult("Held-out replay: event success per family, % mean over seeds (worst variant in brackets), "
                       f"at {budget:,} steps", ["Task", "Method", "Budget",
                                                         *(FAMILY_LABELS.get(f, f) for f in families)],
                       body)


def bootstrap_summary(con: duckdb.DuckDBPyConnection, study: str | None = None,
                      budget: int | None = None) -> TableResult:
    """Per task x budget (`budget` only, when given): every method against PG-SimRL (vanilla when there is no pg)
    on the action-shift average, paired by seed: mean delta (pp), 95% paired-seed bootstrap interval, P(delta > 0)."""
    per: dict[tuple, dict[tuple, float]] = {}
    for row in family_seed_success(con, ["action_shift"], study, budget):
        per.setdefault((row["task"], row["budget"], row["method"]), {})[row["study"], row["seed"]] = row["success"]
    body = []
    for task, budget in sorted({(t, b) for t, b, _ in per}):
        methods = method_order(m for t, b, m in per if (t, b) == (task, budget))
        baseline = next((m for m in (LEARNED_SAFETY_METHOD, "vanilla") if m in methods), None)
        if baseline is None:
            continue
        base = per[task, budget, baseline]
        for method in methods:
            mine = per[task, budget, method]
            paired = pair_seeds(mine, base)
            if method == baseline or len(paired.seeds) < 2:
                continue
            a, b = np.array(paired.a), np.array(paired.b)
            # A fresh generator per row: each interval is reproducible on its own, whatever else the store holds.
            result = paired_bootstrap(100 * a, 100 * b, BOOTSTRAP_RESAMPLES, rng=np.random.default_rng(0))
            body.append([task, budget, label(method), label(baseline), len(paired.seeds), pct(a.mean()),
                         pct(b.mean()), f"{result.mean_delta:+.1f} [{result.low:+.1f}, {result.high:+.1f}]",
                         pct(result.prob_positive)])
    if not body:
        raise MissingEvidence(f"paired-seed bootstrap needs action_shift episodes of pg (or vanilla) and another "
                              f"method on two or more shared seeds{of_study(study)}{at_budget(budget)}; the store has "
                              "none")
    return TableResult(f"Paired-seed bootstrap on the action-shift average ({BOOTSTRAP_RESAMPLES:,} resamples of "
                       "the seeds; pp)", ["Task", "Budget", "Method", "Baseline", "Seeds", "Method shift",
                                          "Base shift", "Δ [95% CI]", "P(Δ > 0) %"], body)


STABLE_SQL = """
SELECT task, method, count(*) AS episodes, count(DISTINCT family) AS families,
       100 * avg(success_once::DOUBLE) AS event, 100 * avg(stable_success::DOUBLE) AS stable,
       100 * avg((success_once AND NOT stable_success)::DOUBLE) AS transient
FROM episodes WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
GROUP BY task, method
"""


def stable_audit(con: duckdb.DuckDBPyConnection, study: str | None = None,
                 budget: int | None = None) -> TableResult:
    """Per task x method over every replayed episode (at `budget`, when given): event (source-style) success,
    stable-final-state success (goal held over the final 5 steps) and transient success (event success that did
    not hold), %."""
    rows = query_rows(con, STABLE_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence(f"stable-state audit needs episodes{of_study(study)}{at_budget(budget)}; the store "
                              "has none")
    rank = {name: index for index, name in enumerate(method_order(row["method"] for row in rows))}
    rows.sort(key=lambda row: (row["task"], rank[row["method"]]))
    return TableResult("Stable-final-state audit over all replay families (% of episodes)",
                       ["Task", "Method", "Episodes", "Families", "Event success", "Stable success",
                        "Transient (event, not held)"],
                       [[r["task"], label(r["method"]), r["episodes"], r["families"], r["event"], r["stable"],
                         r["transient"]] for r in rows])


VISUAL_SQL = """
SELECT task, method, family, count(visual_cost) AS scored, avg(visual_cost) AS cost,
       100 * avg(success_once::DOUBLE) FILTER (WHERE visual_cost IS NOT NULL) AS event
FROM episodes WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
GROUP BY task, method, family HAVING count(visual_cost) > 0
"""


def visual_audit(con: duckdb.DuckDBPyConnection, study: str | None = None,
                 budget: int | None = None) -> TableResult:
    """Per task x method x family (at `budget`, when given): mean visual cost (kNN distance to the
    successful-nominal manifold) of the scored episodes, beside their event success."""
    rows = query_rows(con, VISUAL_SQL, {"study": study, "budget": budget})
    if not rows:
        raise MissingEvidence(f"visual audit needs episodes with a visual_cost{of_study(study)}{at_budget(budget)}; "
                              "none has one — no audit: section has scored this store's replays")
    rank = {name: index for index, name in enumerate(method_order(row["method"] for row in rows))}
    order = {name: index for index, name in enumerate(FAMILIES)}
    rows.sort(key=lambda r: (r["task"], rank[r["method"]], order.get(r["family"], len(order))))
    encoders = sorted({encoder_label(s.encoder) for s in audit_settings(con, study).values()})
    return TableResult(f"Visual audit ({', '.join(encoders) or 'encoder unknown'}): mean visual cost (higher = less "
                       "like successful nominal rollouts)",
                       ["Task", "Method", "Family", "Scored episodes", "Mean visual cost", "Event success %"],
                       [[r["task"], label(r["method"]), r["family"], r["scored"], f"{r['cost']:.3f}", r["event"]]
                        for r in rows])


SUMMARIES: dict[str, tuple[str, Callable[..., TableResult]]] = {
    "source summary": ("source", source_summary),
    "held-out replay summary": ("replay", replay_summary),
    "paired-seed bootstrap": ("uncertainty", bootstrap_summary),
    "stable-state audit": ("failures", stable_audit),
    "visual audit": ("failures", visual_audit),
}




# -- HTML ------------------------------------------------------------------------------------------------------
CSS = """
body { font: 14px/1.45 system-ui, sans-serif; color: #222; margin: 0 auto; max-width: 1500px; padding: 0 24px 48px; }
h1 { font-size: 22px; margin: 24px 0 8px; } h2 { font-size: 18px; margin: 32px 0 4px; border-bottom: 1px solid #bbb; }
h3 { font-size: 14px; margin: 18px 0 6px; } p.why { color: #555; margin: 0 0 10px; }
table { border-collapse: collapse; margin: 6px 0 16px; font-size: 12.5px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #eee; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.meta td:first-child { font-weight: 600; background: #f4f4f4; }
figure { margin: 10px 0 22px; } figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 13px; color: #444; margin-top: 4px; }
ul.missing li { margin: 2px 0; } .error { color: #8a1111; }
"""
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def _text(value: Any) -> str:
    if value is None:
        return "—"
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def table_html(table: TableResult, anchor: str) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in table.columns)
    body = []
    for row in table.rows:
        cells = "".join(f'<td class="num">{html.escape(_text(v))}</td>' if isinstance(v, (int, float))
                        else f"<td>{html.escape(_text(v))}</td>" for v in row)
        body.append(f"<tr>{cells}</tr>")
    return (f'<h3 id="{anchor}">{html.escape(table.title)}</h3>\n<table><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table>')


def figure_html(result: FigureResult, anchor: str) -> str:
    encoded = base64.b64encode(result.png(dpi=100)).decode("ascii")
    return (f'<figure id="{anchor}"><img alt="{html.escape(result.title)}" src="data:image/png;base64,{encoded}">'
            f"<figcaption>{html.escape(result.title)}</figcaption></figure>")


def store_overview(con: duckdb.DuckDBPyConnection, study: str | None) -> tuple[list[str], dict[str, int]]:
    """Studies in the store (or the one asked for) and row counts per view."""
    studies = sorted({s for view in ("episodes", "train_log") for (s,) in
                      con.execute(f"SELECT DISTINCT study FROM {view} WHERE study IS NOT NULL").fetchall()})
    counts = {}
    for view in ("episodes", "train_log", "frames", "trajectories", "cells"):
        if view in figure_module.view_names(con):
            (counts[view],) = con.execute(f"SELECT count(*) FROM {view} WHERE ($study IS NULL OR study = $study)",
                                          {"study": study}).fetchone()
    return ([study] if study else studies), counts


def cache_views(con: duckdb.DuckDBPyConnection, study: str | None) -> None:
    """Read each Parquet-backed view once into memory (only the study's rows when one is asked for): the bundle
    runs dozens of queries over the same rows, and each would otherwise rescan every part (3-4x slower)."""
    for view in ("episodes", "train_log", "trajectories"):
        if view in figure_module.view_names(con):
            con.execute(f"CREATE TEMP TABLE {view}_rows AS SELECT * FROM {view} "
                        "WHERE ($study IS NULL OR study = $study)", {"study": study})
            con.execute(f"CREATE OR REPLACE VIEW {view} AS SELECT * FROM {view}_rows")


def _budget_text(shown: int | None, budgets: list[int]) -> str:
    """The header's budget line: the one every section shows, and the study's others."""
    if shown is None:
        return "none (no replay episodes)"
    others = ", ".join(f"{b:,}" for b in budgets if b != shown)
    also = f"; the study also has {others} (pgsim report --budget B)" if others else ""
    return f"{shown:,} env steps, every table and figure{also}"


def _version() -> str:
    try:
        return metadata.version("pgsim")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def build_report(store: Store, study: str | None = None, ledger_rows: list[dict] | None = None,
                 generated_at: datetime.datetime | None = None, budget: int | None = None,
                 method: str | None = None, metric: str = DEFAULT_METRIC, claims: str | Path | None = None) -> Report:
    """The bundle of one study of the store (`study`, else its only one) at one budget (`budget`, else the
    study's largest): every summary, registry table and figure that has its inputs, and the list of those that do
    not; the verdict judges `method`, else judged_methods' choice, on `metric`. UnknownStudy /
    tables.UnknownBudget / UnknownMethod (one line each) when the store cannot show what was asked for."""
    if metric not in METRICS:
        raise UnknownMethod(f"--metric {metric!r}: expected {' or '.join(METRICS)}")
    try:
        study = resolve_study(store, study)
    except StoreError as exc:
        raise UnknownStudy(str(exc)) from None
    con = connect(store, ledger_rows, study=study)
    attach_audit_settings(con, store, study)  # the audit's encoder, pool and alpha, from the stored spec
    cache_views(con, study)
    studies, counts = store_overview(con, study)
    shown = check_budget(con, study, budget) if budget is not None else largest_budget(con, study)
    judged, because = judged_methods(con, study, method)
    report = Report(html="", study=study, budget=shown, judged=judged, judged_because=because, metric=metric)
    blocks: dict[str, list[str]] = {key: [] for key, *_ in SECTIONS}

    def attempt(kind: str, name: str, section: str, make: Callable[[], Any]) -> None:
        anchor = f"{kind}-{''.join(c if c.isalnum() else '-' for c in name.lower())}"
        item = f"{kind} {name}"
        try:
            result = make()
        except MissingEvidence as exc:
            report.missing.append((item, str(exc)))
            return
        except Exception as exc:  # one broken item must not hide the rest of the bundle; it is shown as an error
            report.errors.append((item, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"))
            return
        if isinstance(result, FigureResult):
            blocks[section].append(figure_html(result, anchor))
            report.figures.append(name)
        else:
            results = result if isinstance(result, list) else [result]
            blocks[section].extend(table_html(table, f"{anchor}-{index}" if index else anchor)
                                   for index, table in enumerate(results))
            report.tables.append(name if kind == "table" else item)

    # One budget for every item: the tables beside a figure show the checkpoints it shows.
    blocks["verdict"].append(f'<p class="judged">Judged on {html.escape(metric)}: '
                             f'{html.escape(", ".join(judged) or "no method")} ({html.escape(because)}).</p>')
    if not judged:
        report.missing.append(("verdict", f"the checklist verdict needs a method besides {PLAIN_RL}; the store has "
                                          "none"))
    for name in judged:
        attempt("verdict", name, "verdict", lambda name=name: verdict_tables(con, study, shown, name, metric))
    claims_file = load_claims(claims or packaged_claims())  # a bad file: SpecError before anything is built
    attempt("claims", Path(claims_file.source).name, "claims",
            lambda: claims_table(evaluate_claims(con, claims_file, [study] if study else None)))
    for name, (section, summary) in SUMMARIES.items():
        attempt("summary", name, section, lambda summary=summary: summary(con, study, shown))
    for name, table in TABLES.items():
        attempt("table", name, TABLE_SECTIONS.get(name, "other"), lambda table=table: table(con, study, shown))
    for name, make_figure in FIGURES.items():
        attempt("figure", name, FIGURE_SECTIONS.get(name, "other"),
                lambda make_figure=make_figure: make_figure(con, study, shown))

    generated = (generated_at or datetime.datetime.now(datetime.UTC)).isoformat(timespec="seconds")
    meta = [("Store", store.paths.root), ("Studies", ", ".join(studies) or "none"),
            ("Budget", _budget_text(shown, study_budgets(con, study))),
            ("Replay", replay_settings_text(store, study)),
            *([("Numeric environments", mix)] if (mix := study_environment_mix(store, study)) else []),
            ("Rows", ", ".join(f"{view} {count:,}" for view, count in counts.items())),
            ("pgsim version", _version()), ("Generated", generated),
            ("Contents", f"{len(report.tables)} tables, {len(report.figures)} figures, "
                         f"{len(report.missing)} missing-evidence items, {len(report.errors)} errors")]
    parts = [f"<h1>Evidence bundle{html.escape(of_study(study) + at_budget(shown))}</h1>",
             '<table class="meta"><tbody>',
             *(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in meta), "</tbody></table>"]
    for key, heading, minimum, why in SECTIONS:
        if key == "other" and not blocks[key]:
            continue
        parts.append(f'<section id="{key}"><h2>{html.escape(heading)}</h2>')
        if minimum or why:
            lead = f"Minimum report: {minimum}. " if minimum else ""
            parts.append(f'<p class="why">{html.escape(lead + why)}</p>')
        parts.extend(blocks[key] or ["<p>Nothing in this store for this row; see missing evidence.</p>"])
        parts.append("</section>")
    parts.append('<section id="missing"><h2>Missing evidence</h2>')
    if report.missing:
        parts.append('<ul class="missing">' + "".join(f"<li><b>{html.escape(item)}</b>: {html.escape(why)}</li>"
                                                      for item, why in report.missing) + "</ul>")
    else:
        parts.append("<p>None: every table and figure had its inputs.</p>")
    parts.append("</section>")
    if report.errors:
        parts.append('<section id="errors"><h2 class="error">Errors</h2><ul class="error">'
                     + "".join(f"<li><b>{html.escape(item)}</b>: {html.escape(error)}</li>"
                               for item, error in report.errors) + "</ul></section>")
    title = f"pgsim evidence bundle{of_study(study)}{at_budget(shown)}"
    report.html = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                   f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
                   f"<title>{html.escape(title)}</title><style>{CSS}</style></head>\n<body>\n"
                   + "\n".join(parts) + "\n</body></html>\n")
    return report


def write_report(store: Store, out: str | Path, study: str | None = None, ledger_rows: list[dict] | None = None,
                 budget: int | None = None, method: str | None = None,
                 metric: str = DEFAULT_METRIC, claims: str | Path | None = None) -> tuple[Path, Report]:
    """Build the bundle and write it to `out` (parent folders created); returns the path and the report."""
    report = build_report(store, study, ledger_rows, budget=budget, method=method, metric=metric, claims=claims)
    path = Path(out).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(report.html, encoding="utf-8")
    temporary.replace(path)  # a reader never sees half a report
    return path.resolve(), report
