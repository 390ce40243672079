"""The one error type of a cell that cannot run (every kind of cell raises it; executors record its line alone)."""

from __future__ import annotations

from pgsim.errors import CellError

__all__ = ["CellError"]
