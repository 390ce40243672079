"""What every figure shares: the FigureResult a figure function returns, colours and panel grids, the study and
budget a figure shows and how its title says so, and the per-seed family success several figures plot."""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pgsim.analysis.aggregates import check_budget, largest_budget, query_rows
from pgsim.analysis.vocabulary import (
    PAPER_METHOD_ORDER,
)
from pgsim.errors import AnalysisError

# The toy's goal band (workers/envs/point_mass.py GOAL_LOW, GOAL_HIGH; a test checks they agree). Analysis may
# not import workers, and other tasks' progress coordinate has no band: their in-goal steps are marked instead.
GOAL_BANDS = {"PointMass1D-v0": (0.8, 1.4)}
TOY_TASK = "PointMass1D-v0"

PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
            "#17becf"]
EFFORT_METRICS = {"action_energy": "mean action energy ‖a‖²", "torque_power": "mean torque power |τ·q̇|"}


@dataclass
class FigureResult:
    key: str
    """file stem, e.g. fig3_energy_sweep"""
    title: str
    figure: Figure
    data: dict[str, Any] | dict[tuple[str, str], Any] = field(default_factory=dict)
    """the plotted arrays, by panel: a task (Fig. 8: a (task, metric))"""
    study: str | None = None
    budget: int | None = None
    """the study and training budget the figure shows (None: the store has none / every budget)"""

    def png(self, dpi: int = 100) -> bytes:
        buffer = io.BytesIO()
        self.figure.savefig(buffer, format="png", dpi=dpi, metadata={"Software": None})
        return buffer.getvalue()

    def svg(self) -> str:
        buffer = io.StringIO()
        with matplotlib.rc_context({"svg.hashsalt": self.key}):  # stable ids: same data, same file
            self.figure.savefig(buffer, format="svg", metadata={"Date": None, "Creator": None})
        return buffer.getvalue()

    def save(self, out_dir: str | Path) -> list[Path]:
        """Write `<key>.png` and `<key>.svg` into out_dir; returns both paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        png, svg = out / f"{self.key}.png", out / f"{self.key}.svg"
        png.write_bytes(self.png(dpi=150))
        svg.write_text(self.svg())
        return [png, svg]


def method_color(method: str) -> str:
    if method in PAPER_METHOD_ORDER:
        return PALETTE[PAPER_METHOD_ORDER.index(method)]
    return PALETTE[7 + sum(map(ord, method)) % 3]  # overrides: the three colours no built-in uses


def panel_grid(count: int, width: float = 4.6, height: float = 3.4, rows: int = 1) -> tuple[Figure, np.ndarray]:
    # A bare Figure on an Agg canvas: no pyplot, so no global figure registry to leak into and no GUI backend.
    figure = Figure(figsize=(width * count, height * rows), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, count, squeeze=False)
    return figure, axes


def view_names(con: duckdb.DuckDBPyConnection) -> set[str]:
    return {name for (name,) in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()}


# -- which study and budget a figure shows ----------------------------------------------------------------------
class SeveralStudies(AnalysisError, ValueError):
    """The connection shows several studies and no study was named: a figure pooling them would mix selections."""


SHOWN_STUDIES_SQL = """
SELECT study FROM episodes WHERE study IS NOT NULL UNION SELECT study FROM train_log WHERE study IS NOT NULL
ORDER BY study"""


def shown_study(con: duckdb.DuckDBPyConnection, study: str | None) -> str | None:
    """The study a figure is of: `study`, else the only one the connection's views show (None: no rows at all)."""
    if study is not None:
        return study
    studies = [name for (name,) in con.execute(SHOWN_STUDIES_SQL).fetchall()]
    if len(studies) > 1:
        raise SeveralStudies(f"the store's views show several studies ({', '.join(studies)}); a figure is of one: "
                             "pass its study (pgsim figures --study NAME)")
    return studies[0] if studies else None


def figure_budget(con: duckdb.DuckDBPyConnection, study: str | None, budget: int | None) -> int | None:
    """The budget a figure is drawn at: `budget`, which must be one the study has replay episodes at (else
    aggregates.UnknownBudget, one line), or the study's largest (None when it has no episodes)."""
    return check_budget(con, study, budget) if budget is not None else largest_budget(con, study)


def selection_label(study: str | None, budget: int | None) -> str:
    """'study paper-131k, 131,072 env steps': what every figure's title says it shows."""
    parts = ([f"study {study}"] if study else []) + ([f"{budget:,} env steps"] if budget is not None else [])
    return ", ".join(parts)


def success_heatmap(axis, success: np.ndarray, columns: list[str], rows: list[str], column_fontsize: int):
    """A methods x columns heatmap of success % (0-100), each cell written in it; returns the image (colorbar)."""
    image = axis.imshow(success, vmin=0, vmax=100, cmap="viridis", aspect="auto")
    axis.set_xticks(range(len(columns)), columns, rotation=30, ha="right", fontsize=column_fontsize)
    axis.set_yticks(range(len(rows)), rows, fontsize=8)
    for (i, j), value in np.ndenumerate(success):
        if not np.isnan(value):
            axis.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=7,
                      color="white" if value < 60 else "black")
    return image


def labelled(result: FigureResult, study: str | None, budget: int | None) -> FigureResult:
    """The figure with its study and budget in its title (the HTML caption) and above its panels (PNG/SVG)."""
    text = selection_label(study, budget)
    if text:
        result.title = f"{result.title} ({text})"
        result.figure.suptitle(text, fontsize=9)
    result.study, result.budget = study, budget
    return result


# -- per-seed family success -----------------------------------------------------------------------------------
# Float sums happen in numpy over rows in a fixed ORDER BY, never in DuckDB aggregates: a parallel aggregate adds
# partial sums in whatever order its threads finish, and a last-bit difference changes a rendered figure.
VARIANT_SQL = """
SELECT task, budget, method, study, train_cell_id, seed, family, variant, success
FROM variant_success
WHERE ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
      AND list_contains($families, family)
ORDER BY task, budget, method, study, seed, train_cell_id, family, variant
"""


def family_seed_success(con: duckdb.DuckDBPyConnection, families: Sequence[str], study: str | None = None,
                        budget: int | None = None) -> list[dict[str, Any]]:
    """One row per (task, budget, method, study, seed, family): success = mean over the family's variants of the
    variant's success rate, worst = its worst variant (fractions). At `budget`, or at every budget with None."""
    groups: dict[tuple, list[float]] = {}
    params = {"study": study, "budget": budget, "families": list(families)}
    for row in query_rows(con, VARIANT_SQL, params):
        key = tuple(row[k] for k in ("task", "budget", "method", "study", "train_cell_id", "seed", "family"))
        groups.setdefault(key, []).append(row["success"])
    names = ("task", "budget", "method", "study", "train_cell_id", "seed", "family")
    return [{**dict(zip(names, key)), "success": float(np.mean(values)), "worst": float(np.min(values))}
            for key, values in groups.items()]


def mean_sd(values: list[float]) -> tuple[float, float, int]:
    array = np.asarray(values, dtype=np.float64)
    sd = float(array.std(ddof=1)) if array.size > 1 else float("nan")
    return float(array.mean()), sd, int(array.size)
