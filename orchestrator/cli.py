"""`pgsim` command line: validate, run, resume, status, prune, submit, jobs, logs, query, tables, report, figures,
verdict.

The commands live in cli_run (running studies, on this machine or a cluster) and cli_results (reading a store);
both register on the one typer app of cli_common.
"""

from __future__ import annotations

# Importing them registers their commands, in this order in `pgsim --help`: running a study, then reading a store.
from pgsim.orchestrator import cli_run  # noqa: F401  isort: skip
from pgsim.orchestrator import cli_plan  # noqa: F401  isort: skip
from pgsim.orchestrator import cli_results  # noqa: F401  isort: skip
from pgsim.orchestrator.cli_common import app

__all__ = ["app", "main"]


def main() -> None:
    app()
