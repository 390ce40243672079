#!/usr/bin/env python
"""Keep the command output quoted in the docs equal to what the commands print.

A doc marks a quoted output with an HTML comment naming the command (run from the repository root):

    <!-- output: pgsim tables --store results/paper --study stepper-lean --only VII --format md -->
    ...what the command printed...
    <!-- /output -->

`output:` quotes stdout as a fenced block headed by `$ COMMAND`; `output md:` inserts stdout as it is (markdown
tables). The docs are README.md, results/README.md and docs/*.md.

    python scripts/readme_outputs.py --check   # exit 1 naming each quoted output that differs (tests run this)
    python scripts/readme_outputs.py --write   # rerun every command and rewrite what the docs quote
    python scripts/readme_outputs.py --write docs/paper.md   # one doc only

The commands run two (or as many as the machine has cores) at a time.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "results/README.md", *sorted(f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md")))
BLOCK = re.compile(r"(?P<head><!-- output(?P<raw> md)?: (?P<command>.+?) -->\n)(?P<body>.*?)<!-- /output -->\n",
                   re.DOTALL)
WIDTH = "120"  # rich draws its tables to the terminal's width: a fixed one, so the quote is reproducible
TIMEOUT_S = 300


@dataclass(frozen=True)
class Quote:
    doc: str
    line: int
    command: str
    raw: bool
    body: str


def _quote(doc: str, text: str, match: re.Match) -> Quote:
    return Quote(doc, text.count("\n", 0, match.start()) + 1, match["command"], bool(match["raw"]), match["body"])


def quotes(doc: str) -> list[Quote]:
    text = (ROOT / doc).read_text()
    return [_quote(doc, text, m) for m in BLOCK.finditer(text)]


def refreshed(doc: str, rendered: dict[tuple[str, bool], str] | None = None) -> tuple[str, list[Quote]]:
    """The doc's text with every quoted output as its command prints it now, and the quotes that differed
    (`rendered`: outputs already rendered, by (command, raw))."""
    text = (ROOT / doc).read_text()
    stale: list[Quote] = []

    def fresh(match: re.Match) -> str:
        quote = _quote(doc, text, match)
        want = (rendered or {}).get((quote.command, quote.raw)) or render(quote)
        if want != quote.body:
            stale.append(quote)
        return f"{match['head']}{want}<!-- /output -->\n"

    return BLOCK.sub(fresh, text), stale


def render_all(docs: list[str]) -> dict[tuple[str, bool], str]:
    """Every quoted command of `docs` rendered once, as many at a time as the machine has cores (each is its own
    process, mostly one core's work)."""
    unique = {(q.command, q.raw): q for doc in docs for q in quotes(doc)}
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        return dict(zip(unique, pool.map(render, unique.values())))


def render(quote: Quote) -> str:
    """What the doc should hold between the markers: the command's stdout (fenced, after `$ COMMAND`, unless
    raw). The command runs with the venv's pgsim first on PATH, from the repository root."""
    argv = shlex.split(quote.command)
    env = {**os.environ, "COLUMNS": WIDTH, "NO_COLOR": "1", "TERM": "dumb",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S, env=env)
    if done.returncode not in (0, 1):  # 1: a verdict that does not credit; the output is still the evidence
        raise SystemExit(f"{quote.doc}:{quote.line}: `{quote.command}` exited {done.returncode}: "
                         f"{(done.stderr.strip().splitlines() or [''])[-1]}")
    output = "\n".join(line.rstrip() for line in done.stdout.rstrip("\n").splitlines()) + "\n"
    return output if quote.raw else f"```\n$ {quote.command}\n{output}```\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true")
    mode.add_argument("--write", action="store_true")
    parser.add_argument("docs", nargs="*", help=f"only these docs (default: all of {', '.join(DOCS)})")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.docs) - set(DOCS))
    if unknown:
        parser.error(f"not a doc this script keeps: {', '.join(unknown)}")
    docs = args.docs or list(DOCS)
    rendered = render_all(docs)
    stale = []
    for doc in docs:
        text, differing = refreshed(doc, rendered)
        stale += [f"{doc}:{q.line}: the quoted output of `{q.command}` is not what it prints now" for q in differing]
        if args.write and differing:
            (ROOT / doc).write_text(text)
    for line in stale:
        print(line)
    if args.check and stale:
        print("rewrite them with `python scripts/readme_outputs.py --write` (and say in the commit why they changed)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
