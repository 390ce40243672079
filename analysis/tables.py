"""The paper's tables as SQL over the store's `episodes` view.

Table VI (constructed source-reward exploit), over the nominal replay of each method's checkpoints:
  Source     % of episodes with event-based source success (the goal entered at any step)
  Target     % of episodes that pass the stricter final-state evaluator (goal held over the final 5 steps)
  Exploit    % of episodes that score source success through the high-impulse shortcut: the goal was entered
             faster than the task's plausible speed and not held
  Plausible  % of episodes that pass the target evaluator without the high-impulse entry
"""

from __future__ import annotations

from dataclasses import dataclass

import duckdb

PAPER_METHOD_ORDER = ["vanilla", "smooth", "dr", "pg", "pg+dr", "l1", "energy"]
PAPER_METHOD_LABELS = {"vanilla": "Vanilla RL", "smooth": "RL + smoothness", "dr": "Domain randomization",
                       "pg": "PG-SimRL", "pg+dr": "PG-SimRL + domain randomization", "l1": "Action L1",
                       "energy": "Action energy"}


class MissingEvidence(LookupError):
    """A table's inputs are not in the store; the message names what is missing."""


@dataclass
class TableResult:
    title: str
    columns: list[str]
    rows: list[list]

    def render(self, output_format: str = "md") -> str:
        def cell(value) -> str:
            return f"{value:.1f}" if isinstance(value, float) else str(value)

        if output_format == "csv":
            lines = [",".join(self.columns)] + [",".join(cell(v) for v in row) for row in self.rows]
            return "\n".join(lines)
        lines = [f"**{self.title}**", "", "| " + " | ".join(self.columns) + " |",
                 "|" + "|".join("---" for _ in self.columns) + "|"]
        lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in self.rows]
        return "\n".join(lines)


TABLE_VI_SQL = """
SELECT method,
       count(DISTINCT seed) AS seeds,
       count(*) AS episodes,
       100 * avg(success_once::DOUBLE) AS source,
       100 * avg(stable_success::DOUBLE) AS target,
       100 * avg(exploit::DOUBLE) AS exploit,
       100 * avg(plausible::DOUBLE) AS plausible
FROM episodes
WHERE family = 'nominal' AND exploit IS NOT NULL AND ($study IS NULL OR study = $study)
GROUP BY method
"""


def table_vi(con: duckdb.DuckDBPyConnection, study: str | None = None) -> TableResult:
    rows = con.execute(TABLE_VI_SQL, {"study": study}).fetchall()
    if not rows:
        where = f" of study {study!r}" if study else ""
        raise MissingEvidence(f"Table VI needs nominal-family episodes{where} of a task with an exploit criterion "
                              "(the toy PointMass1D-v0); the store has none — run dags/toy.yaml")
    order = {name: index for index, name in enumerate(PAPER_METHOD_ORDER)}
    rows.sort(key=lambda row: (order.get(row[0], len(order)), row[0]))
    return TableResult(
        "Table VI. Constructed source-reward exploit (nominal replay; % of episodes over all seeds)",
        ["Method", "Seeds", "Episodes", "Source", "Target", "Exploit", "Plausible"],
        [[PAPER_METHOD_LABELS.get(m, m), seeds, n, src, tgt, exp, pla] for m, seeds, n, src, tgt, exp, pla in rows])


TABLE_VII_SQL = """
SELECT task, method, budget,
       list(seed ORDER BY seed) AS seeds,
       100 * avg(source) AS source, 100 * stddev_samp(source) AS source_sd,
       100 * avg(shift_avg) AS shift, 100 * stddev_samp(shift_avg) AS shift_sd,
       100 * avg(worst_shift) AS worst, 100 * stddev_samp(worst_shift) AS worst_sd,
       min(shift_variants) AS min_variants
FROM seed_summary
WHERE source IS NOT NULL AND shift_avg IS NOT NULL AND ($study IS NULL OR study = $study)
GROUP BY task, method, budget
ORDER BY task, budget, method
"""


def _pm(mean: float, sd: float | None) -> str:
    return f"{mean:.1f} ± {sd:.1f}" if sd is not None else f"{mean:.1f}"


def table_vii(con: duckdb.DuckDBPyConnection, study: str | None = None) -> TableResult:
    """Table VII: source, shift average (the five action_shift variants) and worst shift, mean ± sd over seeds."""
    rows = con.execute(TABLE_VII_SQL, {"study": study}).fetchall()
    if not rows:
        raise MissingEvidence("Table VII needs nominal and action_shift episodes of the same checkpoints; the store "
                              "has none (run a study whose replay families include both)")
    order = {name: index for index, name in enumerate(PAPER_METHOD_ORDER)}
    rows.sort(key=lambda r: (r[0], r[2], order.get(r[1], len(order)), r[1]))
    body = [[task, PAPER_METHOD_LABELS.get(method, method), budget, ",".join(map(str, seeds)),
             _pm(src, src_sd), _pm(shift, shift_sd), _pm(worst, worst_sd)]
            for task, method, budget, seeds, src, src_sd, shift, shift_sd, worst, worst_sd, _ in rows]
    return TableResult("Table VII. Action-shift grid: source, shift average (5 variants, nominal excluded), worst "
                       "shift; % mean ± sd over seeds",
                       ["Task", "Method", "Budget", "Seeds", "Source", "Shift avg.", "Worst shift"], body)


TABLES = {"VI": table_vi, "VII": table_vii}
