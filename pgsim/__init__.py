"""pgsim: run the falsification checklist for simulator-RL safety claims.

From Python (pgsim.orchestrator.api, loaded on first use, so `import pgsim` stays light: no DuckDB, Arrow, numpy or
torch): `pgsim.validate(spec)`, `pgsim.plan(specs, store=...)`, `pgsim.run(spec, store=...)`,
`pgsim.resume(store)` run studies as the CLI does, `pgsim.prune(store)` drops its resume states;
`pgsim.open_store(uri, study=None)` reads a store."""

from typing import Any

from pgsim.arithmetic import pin_kernels

pin_kernels()  # before numpy or torch load their kernels: see pgsim/arithmetic.py

__version__ = "0.1.0"
__all__ = ["open_store", "plan", "prune", "resume", "run", "validate"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from pgsim.orchestrator import api

        return getattr(api, name)
    raise AttributeError(f"module 'pgsim' has no attribute {name!r}")
