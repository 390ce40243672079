"""Executors run cells; the driver knows nothing else about them (submitit's core/backend split).

Every executor has the shape of `Executor`: `submit` a cell with its kind's resources, `wait` for some to finish,
`close`. `RayExecutor` is the real backend: each cell is a Ray task with declared CPUs, GPUs and memory; Ray reruns
a task whose worker process died (`max_retries`) but not one whose code raised (`retry_exceptions=False`), so a
bug fails its cell once, with its traceback. `InProcessExecutor` runs the same cells one by one in this process,
for pdb and tests.

Where the Ray cluster comes from (`RayExecutor(address=...)`):
- no address: a private local cluster of this process alone (`ray.init(address="local")`, so a cluster started
  with `ray start` on the same machine is never joined by accident), every port bound to 127.0.0.1;
- `auto`: the cluster `ray start` runs on this machine (or `RAY_ADDRESS`);
- `HOST:PORT`: that cluster's GCS; `ray://HOST:PORT`: through Ray Client.
Every address is checked before a cell is submitted: unreachable, or no node able to hold a cell's request, is one
`ExecutorError` line, not a hang.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Hashable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol, cast

from pgsim.errors import ClusterError
from pgsim.schema.cell_models import CellPayload, Manifest
from pgsim.schema.spec import ResourceRequest
from pgsim.workers.run import Inputs, describe_failure, run_cell

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
CONNECT_TIMEOUT_S = 5.0
CLIENT_INIT_ATTEMPTS = 3  # Ray Client per-client server starts (connect_ray)
CLIENT_RETRY_PAUSE_S = 2.0
# Ray picks the node's IP from the route to the outside and binds its servers to it; with this set, the node IP of
# a local cluster is 127.0.0.1 and gcs_server, raylet, the agents and every worker listen on loopback only.
_LOOPBACK_ONLY = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class ExecutorError(ClusterError):
    """A cluster that cannot run the grid: unreachable, or no node can hold a cell's resource request."""


@dataclass
class Outcome:
    ok: bool
    manifest: Manifest | None = None
    error: str | None = None


class Executor(Protocol):
    """What the driver needs from a backend."""

    name: str

    def check_resources(self, requests: Mapping[str, ResourceRequest]) -> None:
        """Raise ExecutorError if some kind's request (num_cpus, num_gpus, memory) fits no node."""

    def slots(self, requests: Mapping[str, ResourceRequest]) -> int | None:
        """How many cells of the smallest of `requests` the cluster can run at once now (None: no bound known)."""

    def submit(self, payload: CellPayload, inputs: Inputs, resources: ResourceRequest) -> Hashable:
        """Start one cell; `inputs` maps each dependency's id to its manifest; returns a handle for `wait`."""

    def wait(self, handles: list[Any], timeout: float) -> list[tuple[Hashable, Outcome]]:
        """Those of `handles` that finished within `timeout` seconds (at least one if any can finish)."""

    def close(self) -> None:
        """Release what the executor started (a local cluster)."""


class InProcessExecutor:
    name = "inprocess"

    def __init__(self, store_root: str):
        self.store_root = store_root
        self._queue: dict[int, tuple[CellPayload, Inputs]] = {}
        self._next = 0

    def check_resources(self, requests: Mapping[str, ResourceRequest]) -> None:
        pass  # cells run here, one at a time, whatever they declare

    def slots(self, requests: Mapping[str, ResourceRequest]) -> int | None:
        return 1

    def submit(self, payload: CellPayload, inputs: Inputs, resources: ResourceRequest) -> int:
        self._next += 1
        self._queue[self._next] = (payload, inputs)
        return self._next

    def wait(self, handles: list[Any], timeout: float) -> list[tuple[Hashable, Outcome]]:
        if not handles:
            return []
        handle = handles[0]
        payload, inputs = self._queue.pop(handle)
        try:
            return [(handle, Outcome(True, manifest=run_cell(payload, self.store_root, inputs)))]
        except Exception as exc:  # noqa: BLE001 - a failing cell is recorded, the grid goes on
            return [(handle, Outcome(False, error=describe_failure(exc)))]

    def close(self) -> None:
        pass


def _remote_run_cell(payload: CellPayload, store_root: str, inputs: Inputs) -> dict[str, Any]:
    # The traceback is formatted here, in the worker, so the ledger gets the cell's own traceback rather than
    # Ray's wrapped and colored rendering of it.
    try:
        return {"manifest": run_cell(payload, store_root, inputs)}
    except Exception as exc:  # noqa: BLE001
        return {"error": describe_failure(exc)}


def _host_port(text: str) -> tuple[str, int] | None:
    host, colon, port = text.rpartition(":")
    if not colon or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def check_reachable(address: str, what: str = "--address") -> None:
    """One TCP connect to HOST:PORT, bounded in time, so a wrong address fails in seconds with one line."""
    target = _host_port(address.removeprefix("ray://"))
    if target is None:
        raise ExecutorError(f"{what} {address!r}: expected auto, HOST:PORT (the head's GCS port, e.g. "
                            "127.0.0.1:6379) or ray://HOST:10001")
    try:
        with socket.create_connection(target, timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ExecutorError(f"{what} {address}: no Ray cluster answers there ({reason}); start one with "
                            "`ray start --head` or check the host and port") from None


def loopback_switch() -> Any:  # the module, Any: pgsim sets one of its constants
    """Ray's private module whose ENABLE_RAY_CLUSTER constant (read from _LOOPBACK_ONLY at import) keeps a local
    cluster on 127.0.0.1: the one private Ray name pgsim uses, checked here so that a Ray release that renames it
    fails in one line instead of quietly binding to the outside address (tests/test_scheduler.py checks it too)."""
    from ray._private import ray_constants

    if (getattr(ray_constants, "ENABLE_RAY_CLUSTERS_ENV_VAR", None) != _LOOPBACK_ONLY
            or not isinstance(getattr(ray_constants, "ENABLE_RAY_CLUSTER", None), bool)):
        import ray

        raise ExecutorError(f"ray {ray.__version__} no longer has ray._private.ray_constants.ENABLE_RAY_CLUSTER read "
                            f"from {_LOOPBACK_ONLY}, which keeps pgsim's local cluster on 127.0.0.1: install the "
                            "ray pyproject.toml pins, or find that switch in this release")
    return ray_constants


@contextmanager
def _signal_handlers_kept() -> Iterator[None]:
    """ray.init takes over the driver's SIGTERM (and SIGINT) handlers; put back the ones this process had, so a
    `pgsim run` stopped by SIGTERM stops as the CLI says (cli_run.stopped_by_sigterm), not with Ray's exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    kept = {signum: signal.getsignal(signum) for signum in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for signum, handler in kept.items():
            if handler is not None:
                signal.signal(signum, handler)


def start_local_ray(num_cpus: int | None) -> None:
    """A private Ray cluster for this process, every port on 127.0.0.1, no dashboard."""
    import ray

    ray_constants = loopback_switch()

    # Set only while the cluster starts: gcs_server and raylet inherit it (and the raylet passes it to every worker
    # it spawns), while processes this one starts later, such as `ray start` nodes of another cluster, do not.
    saved_variable, saved_constant = os.environ.get(_LOOPBACK_ONLY), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[_LOOPBACK_ONLY] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False  # ray read the variable at import, which may have been earlier
    try:
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, logging_level=logging.WARNING,
                 log_to_driver=False)
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_constant
        if saved_variable is None:
            os.environ.pop(_LOOPBACK_ONLY, None)
        else:
            os.environ[_LOOPBACK_ONLY] = saved_variable


def check_address(address: str) -> None:
    """ExecutorError unless `address` is auto or names a cluster's GCS (or Ray Client) port that answers."""
    if address.startswith(("http://", "https://")):
        raise ExecutorError(f"--address {address}: that is a dashboard (Jobs API) address; `pgsim run` joins a "
                            "cluster by its GCS address (HOST:6379, auto or ray://HOST:10001), `pgsim submit` "
                            "takes the dashboard's")
    if address != "auto":
        check_reachable(address)


def connect_ray(address: str) -> None:
    """Join an existing cluster: `auto`, `HOST:PORT` or `ray://HOST:PORT`; ExecutorError when that fails."""
    import ray

    check_address(address)
    attempts = CLIENT_INIT_ATTEMPTS if address.startswith("ray://") else 1
    for attempt in range(1, attempts + 1):
        try:
            # No runtime_env for the kernel pins (pgsim/arithmetic.py): a fresh Ray worker has not loaded numpy or
            # torch when it unpickles its first cell, which imports pgsim and so sets them first; a worker that
            # cannot be pinned refuses the cell in one line (run_cell). A runtime_env would cost Ray Client a
            # per-job server.
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
            return
        except ConnectionAbortedError as exc:
            # Ray Client's proxier starts one server process per client; on a loaded head that start can fail
            # (an empty "Initialization failure from server"). The cluster itself answered, so a fresh client is
            # worth a bounded number of tries; anything else is a real refusal.
            ray.shutdown()
            if attempt == attempts:
                raise ExecutorError(f"--address {address}: cannot join the Ray cluster ({_first_line(exc)}; "
                                    f"{attempts} tries)") from None
            time.sleep(CLIENT_RETRY_PAUSE_S * attempt)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ExecutorError(f"--address {address}: cannot join the Ray cluster ({_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    text = _ANSI.sub("", str(exc)).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _fits(request: ResourceRequest, node: dict[str, float]) -> bool:
    return (node.get("CPU", 0) >= request.num_cpus and node.get("GPU", 0) >= request.num_gpus
            and node.get("memory", 0) >= (request.memory or 0))


def check_requests_fit(requests: Mapping[str, ResourceRequest], nodes: list[dict[str, float]], where: str) -> None:
    """ExecutorError naming the first kind whose request no node can hold, with what the nodes have."""
    for kind, request in requests.items():
        if not any(_fits(request, node) for node in nodes):
            have = "; ".join(f"CPU {node.get('CPU', 0):g}, GPU {node.get('GPU', 0):g}, memory "
                             f"{node.get('memory', 0) / 2**30:.1f} GiB" for node in nodes) or "no alive nodes"
            raise ExecutorError(f"resources.{kind}: {request.describe()} fits no node of {where} "
                                f"({have}); lower it in the spec's resources: or with --resource {kind}.FIELD=VALUE")


class RayExecutor:
    """Cells as Ray tasks. The cluster is started or joined when a cell first needs it (`check_resources`, which
    the driver calls once it knows cells are left to run, or `submit`): a run of a study whose cells are all done
    starts no Ray (a local cluster costs ~10 s to start and stop on two cores). An explicit HOST:PORT or ray://
    address is still checked at once, so a wrong one is refused even then."""

    name = "ray"

    def __init__(self, store_root: str, address: str | None = None, num_cpus: int | None = 2):
        import ray

        self.ray = ray
        self.store_root = store_root
        self.address = address
        self.num_cpus = num_cpus
        self.started_cluster = False
        self._remote: Any = None
        if address and not ray.is_initialized():
            check_address(address)

    def _connected(self) -> Any:
        """The remote cell function, once this process is on a cluster (started or joined here if need be)."""
        if self._remote is None:
            if not self.ray.is_initialized():
                with _signal_handlers_kept():
                    if self.address:
                        connect_ray(self.address)
                    else:
                        start_local_ray(self.num_cpus)
                        self.started_cluster = True
            self._remote = self.ray.remote(_remote_run_cell)
        return self._remote

    def _nodes(self) -> list[dict[str, float]]:
        self._connected()
        cluster_nodes = cast(Callable[[], list[dict[str, Any]]], self.ray.nodes)  # ray leaves it unannotated
        return [node["Resources"] for node in cluster_nodes() if node.get("Alive")]

    def check_resources(self, requests: Mapping[str, ResourceRequest]) -> None:
        where = f"the Ray cluster at {self.address}" if self.address else "the local Ray cluster"
        check_requests_fit(requests, self._nodes(), where)

    def slots(self, requests: Mapping[str, ResourceRequest]) -> int | None:
        """The alive nodes' CPUs over the smallest CPU request (an autoscaler's nodes count once they are up)."""
        smallest = min((request.num_cpus for request in requests.values() if request.num_cpus > 0), default=0)
        if not smallest:
            return None
        return sum(int(node.get("CPU", 0) // smallest) for node in self._nodes())

    def submit(self, payload: CellPayload, inputs: Inputs, resources: ResourceRequest) -> Hashable:
        options: dict[str, Any] = {"num_cpus": resources.num_cpus, "max_retries": resources.max_retries,
                                   "retry_exceptions": False}
        if resources.num_gpus:
            options["num_gpus"] = resources.num_gpus
        if resources.memory:
            options["memory"] = resources.memory
        handle: Hashable = self._connected().options(**options).remote(payload, self.store_root, inputs)
        return handle

    def wait(self, handles: list[Any], timeout: float) -> list[tuple[Any, Outcome]]:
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


def make_executor(kind: str, store_root: str, address: str | None = None, num_cpus: int | None = 2) -> Executor:
    if kind == "ray":
        return RayExecutor(store_root, address=address, num_cpus=num_cpus)
    if kind == "inprocess":
        if address:
            raise ExecutorError("--executor inprocess runs cells in this process; it takes no --address")
        return InProcessExecutor(store_root)
    raise ExecutorError(f"--executor {kind!r}: expected ray or inprocess")
