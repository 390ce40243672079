"""The one error type of a cell that cannot run (every kind of cell raises it; executors record its line alone)."""

from __future__ import annotations


class CellError(RuntimeError):
    """A cell failure whose message is the whole story, on one line (which cell, what is wrong, what to do):
    executors record the message alone, not a traceback through pgsim's code."""
