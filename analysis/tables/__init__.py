"""The paper's tables from the store: SQL pulls per-seed arrays from the aggregate views (schema/views.py), the
pure statistics of `pgsim.analysis.stats` turn them into rows.

Definitions (paper Sec. III-IV and the table captions):
  source         a checkpoint's nominal-replay event success (`success_once`)
  shift avg.     the mean over the five `action_shift` variants; worst shift: the minimum over them
  strict target  event success per strict replay family (nominal, action_ood, friction_proxy, true_friction,
                 restitution, geometry), the mean over the family's variants; the all-zero stable-final-state
                 evaluator (`stable_success`) is left out of the strict targets and audited on its own (Table XV)
  ±              the sample sd across seeds of the per-seed values
  Δ [95% CI]     paired-seed bootstrap of the mean per-seed difference: 10,000 resamples from a fixed generator seed
Methods are the paper's names (vanilla, smooth, dr, pg, pg+dr, l1, energy), except where the paper varies lambda or
DR (Tables VIII, XXI): there the cost, lambda and dr columns identify them.

Every table is computed per study and training budget (a "grid"); when a store holds several, the rows say which.
A table given a `budget` shows that budget only (the report passes the one its figures are drawn at).
A task whose inputs are incomplete is named in a note under the table; a table with no complete task raises
MissingEvidence naming what is missing, never a row of zeros.

Table VI's columns are defined in `pgsim.analysis.tables.effort`.

This module is the tables' one registry and their public face; the tables live by theme:
  tables_shift      I, II, VII, X     the main action-shift results
  tables_strict     III, IX, XI       strict replay families
  tables_effort     VI, XII-XV        the nominal replay's exploit, effort and stable-final-state audits
  tables_alignment  XVI, XVII         source vs shift rank agreement and the source selector, at one budget
  tables_variants   VIII, XXI         methods told apart by cost form and lambda, or by train-time DR
  audit_tables      XVIII-XX          the visual audit: checkpoint selection, its bootstrap, the scorer ablation
  tables_clip_reward XXII             the CLIP-reward stress baseline and its measured cost per training step
and what they share in evidence.py (what is complete, what is missing), aggregates.py (the SQL, scope, per-seed
groups, budgets, bootstrap settings) and formatting.py (numbers, seed sets, labels). A theme module never imports
this one, so a table added here cannot make an import cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pgsim.analysis.aggregates import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    MATERIALIZED_PREFIX,
    TIE_TOLERANCE,
    UnknownBudget,
    check_budget,
    largest_budget,
    materialize_aggregates,
    query_rows,
    store_studies,
    study_budgets,
)
from pgsim.analysis.evidence import Evidence, GridTask, MissingEvidence
from pgsim.analysis.formatting import at_budget, of_study
from pgsim.analysis.render import TableResult
from pgsim.analysis.tables.alignment import table_xvi, table_xvii
from pgsim.analysis.tables.audit import table_xix, table_xviii, table_xx
from pgsim.analysis.tables.clip_reward import table_xxii
from pgsim.analysis.tables.effort import EFFORT_COLUMNS, table_vi, table_xii, table_xiii, table_xiv, table_xv
from pgsim.analysis.tables.shift import HIGH_VARIANCE_RATIO, table_i, table_ii, table_vii, table_x
from pgsim.analysis.tables.strict import table_iii, table_ix, table_xi
from pgsim.analysis.tables.variants import table_viii, table_xxi
from pgsim.analysis.vocabulary import FAMILY_LABELS, STRICT_FAMILIES, short_label


@dataclass(frozen=True)
class TableEntry:
    """One registered table: how it is built, what it reads and where the report shows it."""

    build: Callable[..., TableResult]
    """(connection, study=None, budget=None) -> TableResult; MissingEvidence (one line) when it cannot be shown"""
    reads: str
    """the view(s) it reads (docs/usage.md, "Tables")"""
    section: str
    """the evidence bundle's section (report.SECTIONS: Table IV's rows) it belongs to"""


REGISTRY: dict[str, TableEntry] = {
    "I": TableEntry(table_i, "seed_summary", "baselines"),
    "II": TableEntry(table_ii, "seed_summary", "baselines"),
    "III": TableEntry(table_iii, "family_success", "baselines"),
    "VI": TableEntry(table_vi, "seed_effort", "failures"),
    "VII": TableEntry(table_vii, "seed_summary", "replay"),
    "VIII": TableEntry(table_viii, "seed_summary", "baselines"),
    "IX": TableEntry(table_ix, "family_success", "replay"),
    "X": TableEntry(table_x, "seed_summary", "uncertainty"),
    "XI": TableEntry(table_xi, "family_success", "replay"),
    "XII": TableEntry(table_xii, "seed_effort", "baselines"),
    "XIII": TableEntry(table_xiii, "seed_effort", "baselines"),
    "XIV": TableEntry(table_xiv, "seed_effort", "baselines"),
    "XV": TableEntry(table_xv, "seed_effort, family_success", "failures"),
    "XVI": TableEntry(table_xvi, "seed_summary", "replay"),
    "XVII": TableEntry(table_xvii, "seed_summary", "failures"),
    "XVIII": TableEntry(table_xviii, "family_success, episodes (visual_cost)", "failures"),
    "XIX": TableEntry(table_xix, "family_success, episodes (visual_cost)", "uncertainty"),
    "XX": TableEntry(table_xx, "visual_costs, episodes", "failures"),
    "XXI": TableEntry(table_xxi, "seed_summary", "baselines"),
    "XXII": TableEntry(table_xxii, "seed_summary, train_log", "baselines"),
}
"""Every table by its paper number, in paper order: adding a table is one line here (and the import of its
builder). Each takes (connection, study=None, budget=None): budget None shows every budget the study has (Study /
Budget columns when there are several), except Tables XVI and XVII, which are at one budget, the largest unless
given, and Tables XVIII and XIX, at the smallest unless given (the paper's early-budget selection)."""

TABLES: dict[str, Callable[..., TableResult]] = {number: table.build for number, table in REGISTRY.items()}
"""The builders of REGISTRY, by paper number (`pgsim tables --only`, the report)."""
TABLE_SECTIONS = {number: table.section for number, table in REGISTRY.items()}
"""The report section each table is shown in."""

__all__ = [
    "BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "EFFORT_COLUMNS", "Evidence", "FAMILY_LABELS", "GridTask",
    "HIGH_VARIANCE_RATIO", "MATERIALIZED_PREFIX", "MissingEvidence", "REGISTRY", "STRICT_FAMILIES",
    "TABLES", "TABLE_SECTIONS", "TIE_TOLERANCE", "TableEntry", "TableResult", "UnknownBudget",
    "at_budget", "check_budget", "largest_budget", "materialize_aggregates", "of_study", "query_rows",
    "short_label", "store_studies", "study_budgets",
    "table_i", "table_ii", "table_iii", "table_vi", "table_vii", "table_viii", "table_ix", "table_x", "table_xi",
    "table_xii", "table_xiii", "table_xiv", "table_xv", "table_xvi", "table_xvii", "table_xviii", "table_xix",
    "table_xx", "table_xxi",
    "table_xxii",
]
