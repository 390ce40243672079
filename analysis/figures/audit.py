"""The visual audit's figures (paper Figs. 9, 10, 11, 13), one study at one budget each, as analysis/figures/__init__.py
draws the others: a `FigureResult` with the plotted arrays in `data`, the study, budget and encoder in the title,
and `MissingEvidence` (never an empty plot) when the store lacks the inputs.

  9   combined selection score vs action-shift average, one point per checkpoint (method x seed)   (episodes)
  10  bootstrap diagnostic: the resampled Δ regret (source-only − combined) of each task and target (episodes)
  11  audit gap: nominal visual cost vs the source − shift-average gap, one point per checkpoint     (episodes)
  13  saved nominal frames, a row per method: qualitative only                                      (frames)

Each is drawn at the study's largest budget unless given one, as every figure (Tables XVIII-XIX select at the
smallest unless given: `pgsim figures --budget B` draws Fig. 10 at the budget of `pgsim tables` XIX; the report
passes one budget to all of them).
"""

from __future__ import annotations

import io
from collections.abc import Callable

import duckdb
import numpy as np

from pgsim.analysis.audit_data import AUDIT_HINT, AuditSettings, audit_settings, checkpoints, target_label
from pgsim.analysis.evidence import MissingEvidence
from pgsim.analysis.figures.base import FigureResult, figure_budget, labelled, method_color, panel_grid, shown_study
from pgsim.analysis.formatting import at_budget, join_and, of_study
from pgsim.analysis.selection import combined_score
from pgsim.analysis.stats import spearman
from pgsim.analysis.tables.audit import bootstrap_cells, selection_cells
from pgsim.analysis.vocabulary import encoder_label, method_order, method_rank, short_label, task_rank

FRAME_COLUMNS = 6
"""Fig. 13 shows at most this many frames of an episode, evenly spaced, the first and the last included."""


def _encoder_text(con: duckdb.DuckDBPyConnection, study: str | None) -> tuple[str, AuditSettings]:
    """The study's primary encoder as a title names it, and its settings (MissingEvidence without an audit)."""
    settings = audit_settings(con, study).get(study) if study else None
    if settings is None:
        raise MissingEvidence(f"the visual audit's figures need a study with an audit{of_study(study)}: the store "
                              f"has no visual costs ({AUDIT_HINT})")
    return encoder_label(settings.encoder), settings


def _checkpoint_panels(con, study: str | None, budget: int | None, figure: str,
                       pool_only: bool) -> tuple[dict, AuditSettings]:
    """Per task: the checkpoints with a visual cost and an action-shift average (of the pool's methods, when
    `pool_only`), at the budget; tasks with fewer than two such checkpoints are left out."""
    encoder, settings = _encoder_text(con, study)
    panels, pool = {}, settings.pool
    for slot, points in checkpoints(con, study, budget).items():
        kept = [p for p in points.values() if p.cost is not None and p.shift is not None
                and (not pool_only or pool is None or p.method in pool)]
        kept.sort(key=lambda p: (method_rank(p.method), p.seed))
        if len(kept) >= 2:
            panels[slot.task] = kept
    if not panels:
        raise MissingEvidence(f"Fig. {figure} needs two or more checkpoints with a visual cost ({encoder}) and "
                              f"nominal and action_shift replays{of_study(study)}{at_budget(budget)}; the store has "
                              "fewer — audit a study whose replay families include action_shift")
    return dict(sorted(panels.items(), key=lambda item: task_rank(item[0]))), settings


def _scatter(con, study, budget, key: str, title: str, figure: str, pool_only: bool,
             coordinates: Callable, axes_labels: tuple[str, str]) -> FigureResult:
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    panels, settings = _checkpoint_panels(con, study, budget, figure, pool_only)
    data = {}
    chart, axes = panel_grid(len(panels))
    for axis, (task, points) in zip(axes[0], panels.items()):
        x, y = coordinates(points, settings)
        rho = spearman(x, y)
        data[task] = {"methods": [p.method for p in points], "seeds": [p.seed for p in points], "x": x, "y": y,
                      "rho": rho}
        for method in method_order(p.method for p in points):
            mine = [i for i, p in enumerate(points) if p.method == method]
            axis.scatter(x[mine], y[mine], color=method_color(method), s=30, label=short_label(method), zorder=3)
        axis.set(title=f"{task} (Spearman ρ {'n/a' if np.isnan(rho) else f'{rho:.2f}'})", xlabel=axes_labels[0],
                 ylabel=axes_labels[1])
        axis.legend(fontsize=7)
    title = f"{title}; encoder {encoder_label(settings.encoder)}"
    return labelled(FigureResult(key, title, chart, data), study, budget)


def _combined_vs_shift(points, settings) -> tuple[np.ndarray, np.ndarray]:
    source = np.array([p.source for p in points])
    score = combined_score(source, np.array([p.cost for p in points]), settings.alpha)
    return score, 100 * np.array([p.shift for p in points])


def selection_score_vs_shift(con: duckdb.DuckDBPyConnection, study: str | None = None,
                             budget: int | None = None) -> FigureResult:
    """Fig. 9: each checkpoint's combined selection score (source − α × its visual cost min-max normalized over
    the task's checkpoints of the pool) vs its action-shift average %, per task; Spearman ρ in the panel title.

    data[task] = {"methods", "seeds", "x" (score), "y" (shift %), "rho"}.
    """
    return _scatter(con, study, budget, "fig9_selection_score", "Fig. 9. Combined selection score (source − α × "
                    "normalized visual cost) vs shifted success, per checkpoint", "9", True, _combined_vs_shift,
                    ("combined score: source − α × normalized cost", "action-shift avg. success %"))


def _cost_vs_gap(points, settings) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([p.cost for p in points]), 100 * np.array([p.source - p.shift for p in points]))


def audit_gap(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None) -> FigureResult:
    """Fig. 11: each checkpoint's mean nominal visual cost vs its source − action-shift-average gap (pp), per task,
    every method with a cost.

    data[task] = {"methods", "seeds", "x" (cost), "y" (gap, pp), "rho"}.
    """
    return _scatter(con, study, budget, "fig11_audit_gap", "Fig. 11. Audit gap: nominal visual cost vs the "
                    "source − shift gap, per checkpoint", "11", False, _cost_vs_gap,
                    ("mean nominal visual cost", "source − shift avg. (pp)"))


def bootstrap_diagnostic(con: duckdb.DuckDBPyConnection, study: str | None = None,
                         budget: int | None = None) -> FigureResult:
    """Fig. 10: per task, the distribution over paired-seed resamples of Δ regret = source-only − combined regret
    (pp; positive: combined better) for each non-stable target, as Table XIX summarizes it.

    data[task] = {"targets", "deltas" (one array per target), "mean", "low", "high"}.
    """
    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    _, cells = selection_cells(con, "XIX", study, budget)
    data: dict[str, dict] = {}
    for cell, target, result in bootstrap_cells(cells):
        panel = data.setdefault(cell.slot.task, {"targets": [], "deltas": [], "mean": [], "low": [], "high": []})
        panel["targets"].append(target)
        panel["held_out"] = cell.held_out
        panel["deltas"].append(result.deltas)
        panel["mean"].append(result.delta_mean)
        panel["low"].append(result.low)
        panel["high"].append(result.high)
    if not data:
        raise MissingEvidence(f"Fig. 10 needs a strict target besides the stable one{of_study(study)}"
                              f"{at_budget(budget)}")
    chart, axes = panel_grid(len(data))
    for axis, (task, panel) in zip(axes[0], data.items()):
        positions = np.arange(len(panel["targets"]))
        axis.boxplot(panel["deltas"], positions=positions, widths=0.5, whis=(2.5, 97.5), showfliers=False)
        axis.plot(positions, panel["mean"], "D", color="#d62728", markersize=5, label="mean Δ")
        axis.axhline(0.0, color="#444444", linewidth=0.8, linestyle="--")
        axis.set_xticks(positions, [target_label(t, panel["held_out"]) for t in panel["targets"]], rotation=20,
                        fontsize=8)
        axis.set(title=task, ylabel="Δ regret pp (> 0: combined better)")
        axis.legend(fontsize=7)
    encoders = join_and(sorted({encoder_label(cell.settings.encoder) for cell in cells}))
    return labelled(FigureResult("fig10_selection_bootstrap", "Fig. 10. Visual selection bootstrap diagnostic: "
                                  "Δ regret over paired-seed resamples (whiskers: 95% interval); encoder "
                                  f"{encoders}", chart, data), study, budget)


FRAME_KEYS_SQL = """
SELECT DISTINCT task, method, seed, variant, episode FROM frames
WHERE family = 'nominal' AND ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
ORDER BY task, method, seed, variant, episode"""
FRAME_SQL = """
SELECT step, png FROM frames
WHERE family = 'nominal' AND ($study IS NULL OR study = $study) AND ($budget IS NULL OR budget = $budget)
      AND task = $task AND method = $method AND seed = $seed AND variant = $variant AND episode = $episode
ORDER BY step"""


def saved_frames(con: duckdb.DuckDBPyConnection, study: str | None = None, budget: int | None = None, *,
                 task: str | None = None) -> FigureResult:
    """Fig. 13: the saved nominal frames of one task (`task`, else the first in the paper's order that has some):
    a row per method, its first saved episode (lowest seed, then episode), at most FRAME_COLUMNS frames of it.

    data = {"task", "rows": [{"method", "seed", "episode", "steps", "images"}]}.
    """
    from PIL import Image

    study = shown_study(con, study)
    budget = figure_budget(con, study, budget)
    keys = [dict(zip(("task", "method", "seed", "variant", "episode"), row)) for row in con.execute(
        FRAME_KEYS_SQL, {"study": study, "budget": budget}).fetchall()]
    tasks = sorted({k["task"] for k in keys}, key=task_rank)
    if not tasks or (task is not None and task not in tasks):
        raise MissingEvidence(f"Fig. 13 needs saved nominal frames{f' of {task}' if task else ''}{of_study(study)}"
                              f"{at_budget(budget)}; the store has none — set audit.saved_episodes (or "
                              "replay.frames) and rerun the nominal replays")
    task = task or tasks[0]
    rows = []
    for method in method_order(k["method"] for k in keys if k["task"] == task):
        first = next(k for k in keys if k["task"] == task and k["method"] == method)
        frames = con.execute(FRAME_SQL, {"study": study, "budget": budget, **first}).fetchall()
        chosen = np.unique(np.linspace(0, len(frames) - 1, min(FRAME_COLUMNS, len(frames))).round().astype(int))
        rows.append({"method": method, "seed": first["seed"], "episode": first["episode"],
                     "steps": [frames[i][0] for i in chosen],
                     "images": [np.asarray(Image.open(io.BytesIO(frames[i][1])).convert("RGB")) for i in chosen]})
    # One strip per method (its frames side by side, a white gap between): one axis a row keeps it quick to draw.
    width = max(len(row["images"]) for row in rows)
    chart, axes = panel_grid(1, width=1.5 * width + 0.4, height=1.6, rows=len(rows))
    for axis, row in zip(axes[:, 0], rows):
        axis.set_axis_off()
        axis.imshow(_strip(row["images"]))
        axis.set_title(f"{short_label(row['method'])}, seed {row['seed']}, episode {row['episode']}: steps "
                       f"{', '.join(map(str, row['steps']))}", fontsize=7)
    settings = audit_settings(con, study).get(study) if study else None
    rendered = f"; rendered for the {encoder_label(settings.encoder)} audit" if settings else ""
    return labelled(FigureResult("fig13_saved_frames", f"Fig. 13. Saved {task} nominal rollout frames, one episode "
                                  f"per method: qualitative only, not quantitative evidence{rendered}", chart,
                                  {"task": task, "rows": rows}), study, budget)


def _strip(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Frames of one episode side by side (uint8 RGB, equal sizes), `gap` white pixels between them."""
    height = images[0].shape[0]
    spacer = np.full((height, gap, 3), 255, dtype=np.uint8)
    parts = [part for image in images for part in (image, spacer)][:-1]
    return np.concatenate(parts, axis=1)


AUDIT_FIGURES: dict[str, Callable[..., FigureResult]] = {
    "9": selection_score_vs_shift, "10": bootstrap_diagnostic, "11": audit_gap, "13": saved_frames,
}
"""The audit's figures by paper number, each (connection, study=None, budget=None)."""
