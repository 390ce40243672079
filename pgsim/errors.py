"""pgsim's one error model: every error a user can meet is a PgsimError whose message is the whole story (what is
wrong, where — file, field, store, cell — and what to do), one line per problem.

    PgsimError
    ├── SpecError        a study spec, claims file or custom term that cannot be used (schema)
    ├── StoreError       a store that cannot be opened, read or written as named (store)
    ├── LedgerError      the ledger's database (orchestrator.ledger)
    ├── ClusterError     Ray: starting, reaching or submitting to a cluster (orchestrator.executors, .jobs)
    ├── CellError        a cell that cannot run on this worker (workers)
    └── AnalysisError    a reading command asked for what the store cannot show (analysis)

The CLI catches PgsimError once (orchestrator.cli_common's command group) and prints its lines with exit 2; a
notebook gets the exception itself. Each class keeps the builtin base it had before the hierarchy existed
(ValueError, RuntimeError, LookupError), so `except ValueError` in user code still catches what it caught.
This module sits below every layer and imports nothing.
"""

from __future__ import annotations


class PgsimError(Exception):
    """An error meant for the user: str(error) is one line per problem, no traceback needed."""

    @property
    def lines(self) -> list[str]:
        return [line for line in str(self).splitlines() if line.strip()] or [type(self).__name__]


class SpecError(PgsimError, ValueError):
    """A study spec is malformed. `lines` holds one message per problem: 'file: field: what was expected'."""

    def __init__(self, lines: list[str] | str):
        self._lines = lines.splitlines() if isinstance(lines, str) else list(lines)  # a str: unpickled
        super().__init__("\n".join(self._lines))

    @property
    def lines(self) -> list[str]:
        return self._lines


class StoreError(PgsimError, ValueError):
    """A store that cannot be used as named: one line naming the store and the fix, never a secret."""


class LedgerError(PgsimError, RuntimeError):
    """The ledger cannot be opened or written (its URL, its server, its schema), as one line."""


class ClusterError(PgsimError, RuntimeError):
    """A Ray cluster that cannot be started, reached or used (the address, the job, the resources), as one line."""


class CellError(PgsimError, RuntimeError):
    """A cell failure whose message is the whole story, on one line (which cell, what is wrong, what to do):
    executors record the message alone, not a traceback through pgsim's code."""


class AnalysisError(PgsimError, LookupError):
    """A reading command asked for something the store cannot show (a study, budget, method, table), as one
    line saying what the store has instead or what to run."""


__all__ = ["AnalysisError", "CellError", "ClusterError", "LedgerError", "PgsimError", "SpecError", "StoreError"]
