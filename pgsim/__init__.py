"""pgsim: run the falsification checklist for simulator-RL safety claims.

`pgsim.open_store(uri, study=None)` opens a store for reading from Python (pgsim.orchestrator.api); it is loaded on
first use, so `import pgsim` stays light (no DuckDB, Arrow, numpy or torch)."""

from pgsim.arithmetic import pin_kernels

pin_kernels()  # before numpy or torch load their kernels: see pgsim/arithmetic.py

__version__ = "0.1.0"
__all__ = ["open_store"]


def __getattr__(name: str):
    if name == "open_store":
        from pgsim.orchestrator.api import open_store

        return open_store
    raise AttributeError(f"module 'pgsim' has no attribute {name!r}")
