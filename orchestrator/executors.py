"""Executors run cells; the driver knows nothing else about them (submitit's core/backend split).

`RayExecutor` is the real backend: each cell is a Ray task with declared CPUs; Ray reruns a task whose worker
process died (`max_retries`) but not one whose code raised (`retry_exceptions=False`), so a bug fails its cell
once, with its traceback. `InProcessExecutor` runs the same cells one by one in this process, for pdb and tests.
"""

from __future__ import annotations

import logging
import re
import traceback
from dataclasses import dataclass
from typing import Any

from pgsim.workers.run import run_cell


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass
class Outcome:
    ok: bool
    manifest: dict[str, Any] | None = None
    error: str | None = None


class InProcessExecutor:
    name = "inprocess"

    def __init__(self, store_root: str):
        self.store_root = store_root
        self._queue: dict[int, tuple[dict, dict]] = {}
        self._next = 0

    def submit(self, payload: dict, inputs: dict, resources: dict) -> int:
        self._next += 1
        self._queue[self._next] = (payload, inputs)
        return self._next

    def wait(self, handles: list[int], timeout: float) -> list[tuple[int, Outcome]]:
        if not handles:
            return []
        handle = handles[0]
        payload, inputs = self._queue.pop(handle)
        try:
            return [(handle, Outcome(True, manifest=run_cell(payload, self.store_root, inputs)))]
        except Exception:  # noqa: BLE001 - a failing cell is recorded, the grid goes on
            return [(handle, Outcome(False, error=traceback.format_exc()))]

    def close(self) -> None:
        pass


def _remote_run_cell(payload: dict, store_root: str, inputs: dict) -> dict:
    # The traceback is formatted here, in the worker, so the ledger gets the cell's own traceback rather than
    # Ray's wrapped and colored rendering of it.
    try:
        return {"manifest": run_cell(payload, store_root, inputs)}
    except Exception:  # noqa: BLE001
        return {"error": traceback.format_exc()}


class RayExecutor:
    name = "ray"

    def __init__(self, store_root: str, address: str | None = None, num_cpus: int | None = 2):
        import ray

        self.ray = ray
        self.store_root = store_root
        self.started_cluster = False
        if not ray.is_initialized():
            if address:
                ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
            else:
                # The local two-core cluster; no dashboard, so nothing listens beyond this machine.
                ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level=logging.WARNING,
                         log_to_driver=False)
                self.started_cluster = True
        self._remote = ray.remote(_remote_run_cell)

    def submit(self, payload: dict, inputs: dict, resources: dict):
        return self._remote.options(num_cpus=resources["num_cpus"], max_retries=resources["max_retries"],
                                    retry_exceptions=False).remote(payload, self.store_root, inputs)

    def wait(self, handles: list, timeout: float) -> list[tuple[Any, Outcome]]:
        if not handles:
            return []
        ready, _ = self.ray.wait(handles, num_returns=len(handles), timeout=timeout, fetch_local=True)
        outcomes = []
        for ref in ready:
            try:
                result = self.ray.get(ref)
                outcomes.append((ref, Outcome("manifest" in result, result.get("manifest"), result.get("error"))))
            except self.ray.exceptions.RayTaskError as exc:
                outcomes.append((ref, Outcome(False, error=_ANSI.sub("", str(exc)))))
            except self.ray.exceptions.RayError as exc:  # worker died more than max_retries times, etc.
                outcomes.append((ref, Outcome(False, error=f"{type(exc).__name__}: {exc}")))
        return outcomes

    def close(self) -> None:
        if self.started_cluster:
            self.ray.shutdown()


def make_executor(kind: str, store_root: str, address: str | None = None, num_cpus: int | None = 2):
    if kind == "ray":
        return RayExecutor(store_root, address=address, num_cpus=num_cpus)
    if kind == "inprocess":
        return InProcessExecutor(store_root)
    raise ValueError(f"unknown executor {kind!r}; expected ray or inprocess")
