"""How a table prints: `TableResult` (title, columns, rows, notes) rendered as Markdown, CSV or a LaTeX booktabs
tabular. Pure text; the tables themselves are computed in `pgsim.analysis.tables`."""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any


def _text(value) -> str:
    if value is None:
        return "—"
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def _looks_numeric(value) -> bool:
    if isinstance(value, (int, float)):
        return True
    text = str(value)
    return bool(text) and (text[0].isdigit() or (text[0] in "+-−" and text[1:2].isdigit()))


_TEX_CHARACTERS = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                   "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
                   "±": r"$\pm$", "Δ": r"$\Delta$", "ρ": r"$\rho$", "τ": r"$\tau$", "λ": r"$\lambda$",
                   "−": "$-$", "—": "---", "–": "--", "·": r"$\cdot$", "≥": r"$\geq$", "≤": r"$\leq$",
                   "|": r"\textbar{}", "<": r"\textless{}", ">": r"\textgreater{}"}


def tex_escape(text: str) -> str:
    """Text as LaTeX typesets it literally: special characters escaped, the tables' few symbols in math mode."""
    out, index = [], 0
    while index < len(text):
        if text.startswith("q\u0307", index):  # q with a combining dot above: q-dot
            out.append(r"$\dot{q}$")
            index += 2
            continue
        out.append(_TEX_CHARACTERS.get(text[index], text[index]))
        index += 1
    return "".join(out)


def pipe_table(columns: Iterable, rows: Iterable[Iterable], text: Callable[[Any], str]) -> list[str]:
    """A Markdown pipe table's lines: the header, the rule, a line per row; each value written by `text`, a | in
    it escaped."""
    def cell(value: Any) -> str:
        return text(value).replace("|", "\\|")

    columns = list(columns)
    return ["| " + " | ".join(map(cell, columns)) + " |", "|" + "|".join("---" for _ in columns) + "|",
            *("| " + " | ".join(map(cell, row)) + " |" for row in rows)]


@dataclass
class TableResult:
    title: str
    columns: list[str]
    rows: list[list]
    notes: list[str] = field(default_factory=list)
    """lines under the table: tasks left out for missing inputs, conventions a reader needs"""

    def render(self, output_format: str = "md") -> str:
        """md (title, pipe table, notes), csv (header and rows only) or tex (a booktabs tabular)."""
        if output_format == "csv":
            buffer = io.StringIO()
            writer = csv.writer(buffer, lineterminator="\n")
            writer.writerow(self.columns)
            writer.writerows([_text(v) for v in row] for row in self.rows)
            return buffer.getvalue().rstrip("\n")
        if output_format == "tex":
            align = "".join("r" if self.rows and all(_looks_numeric(row[i]) for row in self.rows) else "l"
                            for i in range(len(self.columns)))
            lines = [f"% {self.title}", f"\\begin{{tabular}}{{{align}}}", r"\toprule",
                     " & ".join(tex_escape(c) for c in self.columns) + r" \\", r"\midrule"]
            lines += [" & ".join(tex_escape(_text(v)) for v in row) + r" \\" for row in self.rows]
            lines.append(r"\bottomrule")
            lines += [f"\\multicolumn{{{len(self.columns)}}}{{l}}{{\\footnotesize {tex_escape(note)}}} \\\\"
                      for note in self.notes]
            lines.append(r"\end{tabular}")
            return "\n".join(lines)
        if output_format != "md":
            raise ValueError(f"unknown table format {output_format!r}; expected md, csv or tex")

        lines = [f"**{self.title}**", "", *pipe_table(self.columns, self.rows, _text)]
        if self.notes:
            lines += [""] + [f"Note: {note}" for note in self.notes]
        return "\n".join(lines)
