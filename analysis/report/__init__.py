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

The package: `summaries` (the bundle's own tables), `markup` (its HTML), `verdict` (the checklist verdict's
tables); this module puts them together.
"""

from __future__ import annotations

import datetime
import html
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import duckdb

from pgsim.analysis import figures as figure_module
from pgsim.analysis.audit_data import attach_audit_settings
from pgsim.analysis.claims import claims_table, evaluate_claims
from pgsim.analysis.figures import FIGURES, FigureResult
from pgsim.analysis.replay_settings import replay_settings_text, study_environment_mix, study_mixed_runs
from pgsim.analysis.report.markup import (
    CSP,
    CSS,
    figure_html,
    table_html,
)
from pgsim.analysis.report.summaries import (
    SUMMARIES,
)
from pgsim.analysis.report.verdict import (
    PLAIN_RL,
    VERDICT_METHOD,  # noqa: F401  (report.VERDICT_METHOD, as before)
    UnknownMethod,
    judged_methods,
    verdict_tables,
)
from pgsim.analysis.settings import run_settings
from pgsim.analysis.tables import (
    TABLE_SECTIONS,
    TABLES,
    MissingEvidence,
    at_budget,
    check_budget,
    largest_budget,
    of_study,
    study_budgets,
)
from pgsim.analysis.verdict import DEFAULT_METRIC, METRICS
from pgsim.errors import AnalysisError, StoreError
from pgsim.schema.claims import load_claims, packaged_claims
from pgsim.store.duck import connect
from pgsim.store.files import Store, resolve_study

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


def store_overview(con: duckdb.DuckDBPyConnection, study: str | None) -> tuple[list[str], dict[str, int]]:
    """Studies in the store (or the one asked for) and row counts per view."""
    studies = sorted({s for view in ("episodes", "train_log") for (s,) in
                      con.execute(f"SELECT DISTINCT study FROM {view} WHERE study IS NOT NULL").fetchall()})
    counts: dict[str, int] = {}
    for view in ("episodes", "train_log", "frames", "trajectories", "cells"):
        if view in figure_module.view_names(con):
            count_row = con.execute(f"SELECT count(*) FROM {view} WHERE ($study IS NULL OR study = $study)",
                                    {"study": study}).fetchone()
            assert count_row is not None  # count(*) gives one row
            (counts[view],) = count_row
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

    # make() is called bare; `...`: the lambdas below bind their loop variable as a default argument, which mypy
    # cannot infer against Callable[[], Any].
    def attempt(kind: str, name: str, section: str, make: Callable[..., Any]) -> None:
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
            lambda: claims_table(evaluate_claims(con, claims_file, [study] if study else None,
                                                 runs=run_settings(store))))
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
            *([("Runs across environments", mixed)] if (mixed := study_mixed_runs(store, study)) else []),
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
