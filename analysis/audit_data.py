"""What the visual audit's tables and figures read: the study's audit settings (primary encoder, compared
encoders, candidate pool, alpha) and, per (study, budget, task), every checkpoint's rates and nominal visual cost.

Per checkpoint (one method and seed), all rates 0-1 and means over its episodes:
  source        nominal success_once rate (the mean over the nominal variants)
  target F      success_once rate over strict family F's variants, for every strict family the store has
  target stable nominal stable_success rate (the goal held over the final 5 steps)
  held out      the nominal_heldout replay's success_once and stable_success rates: the same conditions on other
                episode draws, where the nominal and stable targets are scored apart from the source signal
  visual cost   mean episodes.visual_cost of its nominal episodes: the study's primary encoder (audit.encoder)
  shift         the action_shift average (Figs. 9, 11)

The settings come from the stored study spec's audit section (`attach_audit_settings`, which the CLI and report
call on their connection), or, on a connection without them, from the data (`audit_settings`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import duckdb

from pgsim.analysis.aggregates import fetch_aggregates, query_rows, study_budgets
from pgsim.analysis.evidence import GridTask
from pgsim.analysis.vocabulary import FAMILY_LABELS, STRICT_FAMILIES, encoder_label, method_order, short_label
from pgsim.schema.audit_spec import AuditConfig, SelectionConfig
from pgsim.store.files import Store

STABLE_TARGET = "stable"
HELD_OUT_FAMILY = "nominal_heldout"
HELD_OUT_TARGETS = ("nominal", STABLE_TARGET)
"""The targets a held-out nominal replay scores: the nominal conditions, on draws the source signal did not see."""
SELECTOR_HEADINGS = {"source": "Source", "combined": "Combined", "visual": "Visual-cost"}
AUDIT_HINT = "run a study with an audit: section (e.g. dags/selection-65k.yaml)"


def target_label(target: str, held_out: bool = False) -> str:
    """A selection target's name; `held_out`: scored on the nominal_heldout replay (the nominal and stable ones)."""
    if held_out and target in HELD_OUT_TARGETS:
        return "Stable (held-out nominal)" if target == STABLE_TARGET else "Nominal (held-out draws)"
    return "Stable (nominal)" if target == STABLE_TARGET else FAMILY_LABELS.get(target, target)


# -- the audit's settings ---------------------------------------------------------------------------------------
SETTINGS_TABLE = "pgsim_audit_settings"


@dataclass(frozen=True)
class AuditSettings:
    encoder: str
    """the primary encoder: its cost is episodes.visual_cost"""
    compare: tuple[str, ...] = ()
    pool: tuple[str, ...] | None = None
    alpha: float = SelectionConfig.model_fields["alpha"].default
    from_spec: bool = True
    """False: the connection had no recorded settings; the encoder was read off the data, pool and alpha are the
    defaults"""

    @property
    def encoders(self) -> tuple[str, ...]:
        return (self.encoder, *self.compare)

    def pool_text(self) -> str:
        return "every method" if self.pool is None else ", ".join(short_label(m) for m in method_order(self.pool))

    def describe(self) -> str:
        """'encoder X, pool P, α = 0.05' for a title."""
        where = "" if self.from_spec else " (no recorded spec: encoder read off the data, default pool and α)"
        return f"encoder {encoder_label(self.encoder)}, pool: {self.pool_text()}, α = {self.alpha:g}{where}"


def read_audit_settings(store: Store, study: str | None) -> dict[str, AuditSettings]:
    """Study -> its stored spec's audit settings (studies without an audit section are left out). The spec is
    read as YAML, not validated again: a reader need not have the files it names (the CLIP weights)."""
    settings = {}
    for name in store.studies() if study is None else [study]:
        data = store.study_spec_data(name)
        audit = data.get("audit") if data else None
        if isinstance(audit, dict):
            selection = SelectionConfig.model_validate(audit.get("selection") or {})
            settings[name] = AuditSettings(str(audit.get("encoder", AuditConfig.model_fields["encoder"].default)),
                                           tuple(audit.get("compare") or ()),
                                           None if selection.pool is None else tuple(selection.pool),
                                           float(selection.alpha))
    return settings


def attach_audit_settings(con: duckdb.DuckDBPyConnection, store: Store, study: str | None) -> None:
    """Record the studies' audit settings in a temp table of `con`, where the audit tables and figures read them."""
    rows = [(name, s.encoder, list(s.compare), None if s.pool is None else list(s.pool), s.alpha)
            for name, s in read_audit_settings(store, study).items()]
    con.execute(f"CREATE OR REPLACE TEMP TABLE {SETTINGS_TABLE} (study VARCHAR, encoder VARCHAR, compare VARCHAR[], "
                "pool VARCHAR[], alpha DOUBLE)")
    if rows:
        con.executemany(f"INSERT INTO {SETTINGS_TABLE} VALUES (?, ?, ?, ?, ?)", rows)


# A study's audit cells score each audited episode once per encoder, except a clip_reward method's manifold cell,
# which scores its source method's nominal episodes again: of the cells that scored an episode, the one that scored
# the most episodes is the study's (then the smaller id), as episodes.visual_cost takes it (schema/views.py).
MAIN_COSTS_SQL = """
SELECT * FROM (SELECT c.*, count(*) OVER (PARTITION BY c.study, c.cell_id) AS cell_rows FROM visual_costs AS c)
QUALIFY row_number() OVER (PARTITION BY study, encoder, replay_cell_id, variant, episode
                           ORDER BY cell_rows DESC, cell_id) = 1"""
# Which encoder's cost the episodes view shows, per study: the encoder all of whose joined costs equal it.
INFERRED_PRIMARY_SQL = f"""
SELECT v.study, v.encoder
FROM ({MAIN_COSTS_SQL}) v JOIN episodes e ON e.study = v.study AND e.cell_id = v.replay_cell_id
     AND e.variant = v.variant AND e.episode = v.episode
GROUP BY v.study, v.encoder
HAVING count(*) FILTER (WHERE e.visual_cost IS NOT DISTINCT FROM v.visual_cost) = count(*)
       AND count(e.visual_cost) > 0
ORDER BY v.study, v.encoder"""


def audit_settings(con: duckdb.DuckDBPyConnection, study: str | None) -> dict[str, AuditSettings]:
    """Study -> audit settings: those `attach_audit_settings` recorded, else read off the data (the encoder whose
    costs episodes.visual_cost shows; every other encoder of visual_costs as compared; default pool and alpha)."""
    count_row = con.execute("SELECT count(*) FROM duckdb_tables() WHERE temporary AND table_name = ?",
                            [SETTINGS_TABLE]).fetchone()
    assert count_row is not None  # count(*) gives one row
    (attached,) = count_row
    if attached:
        rows = query_rows(con, f"SELECT * FROM {SETTINGS_TABLE} WHERE $study IS NULL OR study = $study",
                          {"study": study})
        return {r["study"]: AuditSettings(r["encoder"], tuple(r["compare"] or ()),
                                          None if r["pool"] is None else tuple(r["pool"]), r["alpha"]) for r in rows}
    primary: dict[str, str] = {}
    for row in query_rows(con, INFERRED_PRIMARY_SQL, {}):
        primary.setdefault(row["study"], row["encoder"])  # first by name if two encoders agree everywhere
    others = query_rows(con, "SELECT DISTINCT study, encoder FROM visual_costs ORDER BY ALL", {})
    return {name: AuditSettings(encoder, tuple(r["encoder"] for r in others
                                               if r["study"] == name and r["encoder"] != encoder), from_spec=False)
            for name, encoder in primary.items() if study is None or name == study}


# -- per-checkpoint inputs --------------------------------------------------------------------------------------
FAMILY_RATES_SQL = """
SELECT study, budget, task, method, seed, family, success, stable_success
FROM {family_success}
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
ORDER BY study, budget, task, method, seed, family"""
SHIFT_SQL = """
SELECT study, budget, task, method, seed, shift_avg FROM {seed_summary}
WHERE shift_avg IS NOT NULL AND ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)"""
# Costs are averaged in a fixed order (a parallel avg() may differ in the last bit between runs).
NOMINAL_COST_SQL = """
SELECT study, budget, task, method, seed, count(*) AS episodes, count(visual_cost) AS scored,
       list_avg(list(visual_cost ORDER BY variant, episode) FILTER (WHERE visual_cost IS NOT NULL)) AS cost
FROM episodes
WHERE family = 'nominal' AND ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
GROUP BY study, budget, task, method, seed"""


@dataclass
class Checkpoint:
    """One (method, seed) checkpoint of a task at a budget: its rates (0-1) and nominal visual cost."""

    method: str
    seed: int
    targets: dict[str, float] = field(default_factory=dict)
    """strict family -> success_once rate; 'stable' -> nominal stable_success rate"""
    source: float | None = None
    cost: float | None = None
    scored: int = 0
    episodes: int = 0
    shift: float | None = None
    """the action_shift average (Figs. 9, 11), None without action_shift replays"""
    held_out: dict[str, float] = field(default_factory=dict)
    """'nominal' and 'stable' rates of the nominal_heldout replay (empty without one)"""


def checkpoints(con: duckdb.DuckDBPyConnection, study: str | None,
                budget: int | None) -> dict[GridTask, dict[tuple[str, int], Checkpoint]]:
    """{(study, budget, task): {(method, seed): Checkpoint}} of every checkpoint with nominal episodes."""
    params = {"study": study, "budget": budget}
    found: dict[GridTask, dict[tuple[str, int], Checkpoint]] = {}

    def slot(row) -> Checkpoint:
        points = found.setdefault(GridTask(row["study"], row["budget"], row["task"]), {})
        return points.setdefault((row["method"], row["seed"]), Checkpoint(row["method"], row["seed"]))

    for row in fetch_aggregates(con, FAMILY_RATES_SQL, params):
        point = slot(row)
        if row["family"] in STRICT_FAMILIES:
            point.targets[row["family"]] = row["success"]
        if row["family"] == "nominal":
            point.source, point.targets[STABLE_TARGET] = row["success"], row["stable_success"]
        if row["family"] == HELD_OUT_FAMILY:
            point.held_out = {"nominal": row["success"], STABLE_TARGET: row["stable_success"]}
    for row in query_rows(con, NOMINAL_COST_SQL, params):
        point = slot(row)
        point.cost, point.scored, point.episodes = row["cost"], row["scored"], row["episodes"]
    for row in fetch_aggregates(con, SHIFT_SQL, params):
        slot(row).shift = row["shift_avg"]
    return {key: {k: p for k, p in points.items() if p.source is not None} for key, points in found.items()}


def selection_budget(con: duckdb.DuckDBPyConnection, study: str | None, budget: int | None) -> int | None:
    """The budget Tables XVIII-XIX (and Fig. 10) select at: `budget`, else the study's smallest (the paper's
    early-budget selection, 65k)."""
    if budget is not None:
        return budget
    budgets = study_budgets(con, study)
    return budgets[0] if budgets else None
