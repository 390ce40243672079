"""The docs stay true to the code: every module is on the architecture page, and every `pgsim` command the docs
quote (in code blocks and inline code) parses against the live CLI: its command exists, its options exist and
take the values given."""

from __future__ import annotations

import inspect
import re
import shlex
from pathlib import Path

import pytest
import typer
from typer import _click as click  # typer's own click, whose exceptions its commands raise
from typer._click import exceptions as errors
from typer.main import get_command
from typer.testing import CliRunner

from pgsim.orchestrator.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "results" / "README.md", ROOT / "docker" / "README.md",
        *sorted((ROOT / "docs").glob("*.md"))]
PACKAGE_FOLDERS = ("pgsim", "schema", "store", "workers", "analysis", "orchestrator")
FENCE = re.compile(r"```[a-z]*\n(.*?)```", re.DOTALL)
INLINE = re.compile(r"(?<!`)`(pgsim [^`]+)`(?!`)")


def quoted_commands() -> list[tuple[str, str]]:
    """(where, command) of every pgsim command in the docs: code-block lines (after an optional `$ `, up to a
    `#` comment) and inline code; optional parts written as [--flag ...] are left out."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        name = doc.relative_to(ROOT)
        for block in FENCE.findall(text):
            prompted = any(line.startswith("$ ") for line in block.splitlines())  # then the rest is output
            for line in block.splitlines():
                if prompted and not line.startswith("$ "):
                    continue
                line = line.removeprefix("$ ").strip()
                if line.startswith("pgsim "):
                    found.append((f"{name}", line))
        found += [(f"{name} (inline)", span) for span in INLINE.findall(FENCE.sub("", text))
                  if " / " not in span]  # `pgsim validate / run / resume`: a list of commands, not a command line
    return found


def parses(command: str) -> None:
    line = re.sub(r"\s#\s.*$", "", command)
    line = re.sub(r"\[[^\]]*\]", "", line).replace("...", "")
    args = shlex.split(line)[1:]
    group = get_command(app)
    ctx = click.Context(group, info_name="pgsim")
    sub = group.get_command(ctx, args[0])
    if sub is None:
        raise errors.UsageError(f"no command {args[0]!r}")
    sub.make_context(args[0], args[1:], parent=ctx)


def test_the_docs_quote_many_commands():
    commands = quoted_commands()
    assert len(commands) > 40
    assert {c.split()[1] for _, c in commands} >= {"run", "resume", "status", "query", "tables", "verdict",
                                                    "report", "figures", "plan", "submit", "jobs", "logs"}


@pytest.mark.parametrize("where, command", quoted_commands())
def test_a_quoted_command_parses_against_the_cli(where, command):
    """A code-block line must be a whole command line; inline code may leave out required values (prose names
    `pgsim tables --only VII` without its store), but not name a command or option the CLI lacks."""
    try:
        parses(command)
    except typer.Exit:  # --help
        pass
    except (errors.MissingParameter, errors.BadOptionUsage) as exc:  # a value left out
        if not where.endswith("(inline)"):
            pytest.fail(f"{where}: `{command}` does not parse: {exc.format_message()}")
    except errors.ClickException as exc:
        pytest.fail(f"{where}: `{command}` does not parse: {exc.format_message()}")


def test_every_module_is_on_the_architecture_page():
    page = (ROOT / "docs" / "architecture.md").read_text()
    modules = [str(p.relative_to(ROOT)) for folder in PACKAGE_FOLDERS for p in sorted((ROOT / folder).rglob("*.py"))
               if p.name not in ("__init__.py", "__main__.py") and "__pycache__" not in p.parts]
    missing = [m for m in modules if f"`{m}`" not in page]
    assert not missing, f"docs/architecture.md does not list {', '.join(missing)}"


def test_each_paragraph_of_a_commands_help_wraps_to_the_terminal_not_to_the_docstring():
    """A docstring's paragraphs are written in lines of ~115 characters; the help shows each paragraph whole, so
    on a wide terminal it is one line, not the docstring's breaks wrapped again (typer keeps them after the
    first paragraph)."""
    group = get_command(app)
    ctx = click.Context(group, info_name="pgsim")
    many = [name for name in group.list_commands(ctx) if "\n\n" in (group.get_command(ctx, name).help or "")]
    assert {"prune", "status"} <= set(many)
    for name in many:
        shown = CliRunner().invoke(app, [name, "--help"], env={"COLUMNS": "2000"}, terminal_width=2000).output
        lines = [" ".join(line.split()) for line in shown.splitlines()]
        for paragraph in inspect.cleandoc(group.get_command(ctx, name).help).split("\n\n"):
            assert " ".join(paragraph.split()) in lines, f"pgsim {name} --help breaks: {paragraph[:60]}..."


GENERATED = re.compile(r"<!-- output( md)?: .+? -->\n.*?<!-- /output -->\n", re.DOTALL)
STALE = {  # issue 33: figures the docs gave that the committed store does not (found by an independent read)
    "27.0 / 24.4 / 6.0": "pullcube-ee-131k's vanilla (the store's cells give other numbers)",
    "22.0 / 44.0 / 25.0": "pullcube-ee-131k's l1",
    "55.0 / 40.0 / 10.0": "PushCube energy called the default (not the store's)",
    "79.4 / 61.4 / 30.0": "PushCube l1 called the default (not the store's)",
    "43.1 / 11.5": "controller-joint's energy (a study not in the store)",
    "24.6 / 1.0": "controller-ee's PullCube energy (a study not in the store)",
    "+29.6 [+23.8, +34.4]": "a credit that is a tie in the store",
    "likelier reading": "the ee controller as the paper's, while PushCube's vanilla is far above the paper's",
    "This traces to the replay horizon": "the horizon study is not in the store",
    "255 with paper-131k": "the store shares 270 cells between energy-sweep and paper-131k",
    "on every true-dynamics target": "the paper's PokeCube geometry row is -0.0",
    "scale, while vanilla, smoothness and L1": "holds only on PushCube",
}


def test_the_stale_figures_are_gone_unless_a_generated_block_gives_them():
    """Outside the generated output blocks (which a test reruns), none of the figures issue 33 found stale."""
    for doc in DOCS:
        prose = GENERATED.sub("", doc.read_text())
        found = [f"{text!r} ({why})" for text, why in STALE.items() if text in prose]
        assert not found, f"{doc.relative_to(ROOT)}: {'; '.join(found)}"


RESULT_DOCS = [ROOT / "README.md", ROOT / "results" / "README.md",
               *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "benchmarks.md")]
"""The pages whose figures are results; docs/benchmarks.md is the speed page, every figure a benchmark's output."""
FENCED = re.compile(r"```.*?```", re.DOTALL)
DECIMAL = re.compile(r"(?<![\w.])[+\-−]?\d+\.\d+(?![\w.])")
SETTING_VALUE = re.compile(
    r"(?:[λγα]|learning rate|noise sd|noise|bias ±|scale|clip|Mesa|Ray|Python|PostgreSQL|torch|Debian 12's Mesa)"
    r"\s*(?:=|≥|>=|∈|from)?"
    r"\s*[\[{]?[+\-−]?\d+\.\d+(?:\s*[-,/]\s*[+\-−]?\d+\.\d+)*[\]}]?|\d+\.\d+\s*m/s")
"""a setting or version, not a result: `λ = 0.05`, `Mesa ≥ 24.3`, `scale from [0.8, 1.2]`, `0.6 m/s`"""
SOURCE = re.compile(r"paper|generated|benchmarks/|docs/benchmarks\.md"
                    r"|(?:Tables?|Fig\.|query|block|output)\b[^.;]{0,80}?\b(?:above|below)\b", re.IGNORECASE)
"""how a paragraph names where its figures come from: the paper, a generated block of the page, a benchmark"""


def prose_paragraphs(text: str) -> list[tuple[int, str]]:
    """(first line, text) of each paragraph outside generated blocks and code fences: a list item starts one, a
    heading is one, and a table is one together with the paragraph just before it (its caption)."""
    blank = lambda match: "\n" * match.group(0).count("\n")  # noqa: E731 - keeps line numbers
    lines = FENCED.sub(blank, GENERATED.sub(blank, text)).split("\n")
    paragraphs: list[tuple[int, list[str]]] = []
    gap = True
    for number, line in enumerate(lines, 1):
        if not line.strip():
            gap = True
            continue
        item = line.startswith("#") or bool(re.match(r"\s*(?:[-*]|\d+\.)\s", line))
        caption = line.startswith("|") and gap and paragraphs and not paragraphs[-1][1][-1].startswith(("#", "|"))
        if paragraphs and ((not gap and not item) or caption):
            paragraphs[-1][1].append(line)
        else:
            paragraphs.append((number, [line]))
        gap = False
    return [(number, " ".join(body)) for number, body in paragraphs]


def test_every_result_figure_in_the_docs_is_generated_or_cites_its_source():
    """Issue 33: a figure with a decimal point in README.md, results/README.md or docs/ sits in a generated output
    block (which test_readme_outputs reruns), or its paragraph names where it comes from: the paper, a generated
    block of the page ("above", "below", "generated") or a benchmark script. Settings and versions are not results.
    A figure typed by hand from a store goes stale the day the store changes; this keeps it out."""
    unsourced = []
    for doc in RESULT_DOCS:
        for number, paragraph in prose_paragraphs(doc.read_text()):
            figures = DECIMAL.findall(SETTING_VALUE.sub("", re.sub(r"`[^`]*`", "", paragraph)))
            if figures and not SOURCE.search(paragraph):
                unsourced.append(f"{doc.relative_to(ROOT)}:{number}: {', '.join(figures[:4])} in "
                                 f"{paragraph[:90]!r}")
    assert not unsourced, "\n".join(unsourced)


def test_the_paragraph_rule_sees_what_it_should():
    text = ("Intro 12.5 from the store, shown below.\n\n- **The paper:** 37.6 [+5.2, +68.6]\n  continued 14.0\n\n"
            "<!-- output md: pgsim x -->\n| a | 99.9 |\n<!-- /output -->\n\nCaption (generated below):\n\n"
            "| m | 3.4 |\n| n | 5.6 |\n\nAt λ = 0.05 and Mesa ≥ 24.3, `2.5` in code.\n")
    paragraphs = prose_paragraphs(text)
    assert [n for n, _ in paragraphs] == [1, 3, 10, 15]
    assert "continued 14.0" in paragraphs[1][1]  # a list item's continuation line is its paragraph
    assert paragraphs[2][1] == "Caption (generated below): | m | 3.4 | | n | 5.6 |"  # a table with its caption
    assert "99.9" not in " ".join(p for _, p in paragraphs)  # a generated block is not prose
    sourced = [bool(SOURCE.search(p)) for _, p in paragraphs]
    figures = [DECIMAL.findall(SETTING_VALUE.sub("", re.sub(r"`[^`]*`", "", p))) for _, p in paragraphs]
    assert figures[0] == ["12.5"] and not sourced[0]  # a bare store figure ("below" names no block): refused
    assert sourced[1] and sourced[2] and figures[3] == []  # settings, versions and code are not results
