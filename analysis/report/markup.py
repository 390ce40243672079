"""The bundle's HTML: its inline CSS, the Content-Security-Policy that forbids loading anything, and a table or
a figure as an HTML fragment."""

from __future__ import annotations

import base64
import html
from typing import Any

from pgsim.analysis.figures import FigureResult
from pgsim.analysis.report.verdict import (
    VERDICT_METHOD,  # noqa: F401  (report.VERDICT_METHOD, as before)
)
from pgsim.analysis.tables import (
    TableResult,
)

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
