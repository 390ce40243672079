"""A real multi-node Ray cluster on loopback: a head and worker nodes, each a `ray start --block` process we own.

Every node gets its own short temp dir (unix socket paths are limited to ~107 characters) and its own free ports,
and every address is 127.0.0.1. Cleanup goes by process group and PID, never `ray stop`, which would kill every
Ray cluster on the machine.

Why a network namespace: on Linux, `ray start` replaces a loopback --node-ip-address (and a loopback --address
of the head) by the machine's outward IP, and its GCS, raylet and worker gRPC servers then listen on every
interface (`*:PORT`). RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 keeps a single node on 127.0.0.1, but a worker node
refuses to start under it. So by default the cluster runs in a private network namespace whose only interface is
`lo`: there Ray finds no outward IP, takes 127.0.0.1 for every node, and binds every server to it. The calling
thread enters the namespace for the `with` block, and everything it starts inside (the nodes, pgsim drivers, a
moto or PostgreSQL server) inherits it and reaches only the others. Start such servers inside the block, or
inside an enclosing `loopback_namespace()`: a server started outside is unreachable from in here. The same holds
for threads: a pool that starts its threads inside (pyarrow's I/O pool, on a threaded Parquet read) keeps them
there after the block, and later network requests on them fail; tests/conftest.py's `read_part` reads on the
calling thread for that reason.

Usable as a plain context manager (`with ray_nodes(num_workers=1) as cluster:`) by benchmarks, and as the
`ray_nodes_cluster` fixture by tests.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import psutil
import pytest
from processes import free_port

LOOPBACK = "127.0.0.1"
RAY = str(Path(sys.executable).with_name("ray"))
START_TIMEOUT_S = 90.0
STOP_GRACE_S = 5.0  # SIGTERM lets raylets and workers exit cleanly; SIGKILL after this
STOP_TIMEOUT_S = 10.0
WORKER_PORTS_PER_NODE = 60  # each cell worker, driver and io worker takes one port of its node's range
CLONE_NEWNET = 0x40000000
# The GCS declares a node dead after this many missed 1 s health checks (Ray's default waits ~30 s), so a test that
# kills a raylet sees its cells rescheduled, and a replacement node counted, in seconds.
HEALTH_CHECK = {"RAY_health_check_period_ms": "1000", "RAY_health_check_failure_threshold": "5"}


class ClusterStartError(RuntimeError):
    pass


# -- a network namespace with loopback only ----------------------------------------------------------------
@dataclass
class LoopbackNamespace:
    holder: subprocess.Popen  # a `sleep` that keeps the namespace alive; `nsenter --net=/proc/PID/ns/net` joins it

    @property
    def inode(self) -> int:
        return os.stat(f"/proc/{self.holder.pid}/ns/net").st_ino

    def interfaces(self) -> list[str]:
        lines = Path(f"/proc/{self.holder.pid}/net/dev").read_text().splitlines()[2:]
        return sorted(line.split(":", 1)[0].strip() for line in lines)


_current = threading.local()  # the namespace this thread is in, when it is one of ours


def _thread_namespace_path() -> str:
    return f"/proc/self/task/{threading.get_native_id()}/ns/net"


def _setns(fd: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, CLONE_NEWNET) != 0:
        error = ctypes.get_errno()
        raise OSError(error, f"setns(CLONE_NEWNET) failed: {os.strerror(error)}")


def _enter(holder: subprocess.Popen) -> None:
    fd = os.open(f"/proc/{holder.pid}/ns/net", os.O_RDONLY)
    try:
        _setns(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def loopback_namespace() -> Iterator[LoopbackNamespace]:
    """Move the calling thread into a fresh network namespace with only `lo` (up) for the block, and back on exit.
    Processes this thread starts inside inherit it. Nested use reuses the enclosing namespace."""
    if getattr(_current, "namespace", None) is not None:
        yield _current.namespace
        return
    original = os.open(_thread_namespace_path(), os.O_RDONLY)
    holder = subprocess.Popen(["unshare", "--net", "--", "sleep", "infinity"], start_new_session=True,
                              stdin=subprocess.DEVNULL)
    try:
        namespace = LoopbackNamespace(holder)
        deadline = time.monotonic() + 10
        while namespace.inode == os.fstat(original).st_ino:  # unshare has not switched yet
            if holder.poll() is not None or time.monotonic() > deadline:
                raise ClusterStartError("`unshare --net` failed: a private network namespace needs CAP_SYS_ADMIN "
                                        "(ray_nodes(isolate=False) runs on the shared loopback instead)")
            time.sleep(0.01)
        _enter(holder)
        _current.namespace = namespace
        try:
            subprocess.run(["ip", "link", "set", "lo", "up"], check=True, timeout=10)
            yield namespace
        finally:
            _current.namespace = None
            _setns(original)
    finally:
        os.close(original)
        holder.kill()
        holder.wait(timeout=STOP_TIMEOUT_S)


# -- ports ---------------------------------------------------------------------------------------------------
def _port_is_free(port: int) -> bool:
    with socket.socket() as probe:
        try:
            probe.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def _ephemeral_low(default: int = 32768) -> int:
    """The first port of the kernel's ephemeral range, where free_port()'s picks (and every outgoing connection's
    local port) land."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return default


def free_port_range(size: int, low: int = 20000, high: int | None = None) -> tuple[int, int]:
    """A run of `size` consecutive ports free right now (a random start, so parallel callers rarely collide), below
    the ephemeral range: the node's other ports come from free_port(), i.e. from that range, and one of them once
    fell inside a worker range reaching up to 40000 (Ray refused to start the node: 'worker_ports is trying to use
    a port number ... used by other components')."""
    high = min(40000, _ephemeral_low()) if high is None else high
    chooser = random.Random()
    for _ in range(200):
        start = chooser.randrange(low, high - size)
        if all(_port_is_free(port) for port in range(start, start + size)):
            return start, start + size - 1
    raise ClusterStartError(f"no {size} consecutive free ports between {low} and {high}")


def _node_ports() -> list[str]:
    """Every port a node listens on, chosen free, so two nodes on one machine never fight over Ray's defaults
    (the dashboard agent's 52365 above all)."""
    low, high = free_port_range(WORKER_PORTS_PER_NODE)
    return ["--node-manager-port", str(free_port()), "--object-manager-port", str(free_port()),
            "--metrics-export-port", str(free_port()), "--dashboard-agent-listen-port", str(free_port()),
            "--dashboard-agent-grpc-port", str(free_port()), "--runtime-env-agent-port", str(free_port()),
            "--min-worker-port", str(low), "--max-worker-port", str(high)]


# -- nodes ---------------------------------------------------------------------------------------------------
@dataclass
class RayNode:
    name: str  # "head", "w1", ...
    temp_dir: Path
    process: subprocess.Popen  # `ray start --block`, leader of its own process group
    log_path: Path

    def alive(self) -> bool:
        return self.process.poll() is None

    def raylet_pid(self) -> int:
        """This node's raylet: a descendant of its `ray start` process named 'raylet' whose command line names
        this node's temp dir."""
        for child in psutil.Process(self.process.pid).children(recursive=True):
            with contextlib.suppress(psutil.Error):
                if child.name() == "raylet" and any(str(self.temp_dir) in arg for arg in child.cmdline()):
                    return child.pid
        raise LookupError(f"no raylet found under {self.name} (pid {self.process.pid}, temp dir {self.temp_dir})")

    def process_tree(self) -> list[psutil.Process]:
        """The `ray start` process and every live descendant (gcs, raylet, agents, cell workers)."""
        with contextlib.suppress(psutil.NoSuchProcess):
            root = psutil.Process(self.process.pid)
            return [root, *root.children(recursive=True)]
        return []

    def owns(self, pid: int) -> bool:
        """Whether `pid` is this node's process or one of its descendants (a cell worker, say)."""
        return any(process.pid == pid for process in self.process_tree())


def _node_env(temp_dir: Path, extra: dict[str, str] | None) -> dict[str, str]:
    env = dict(os.environ)
    env.update(extra or {})  # the nodes' workers inherit it: AWS credentials for an S3 store, say
    env.update({"RAY_TMPDIR": str(temp_dir), "RAY_USAGE_STATS_ENABLED": "0", "PYTHONUNBUFFERED": "1"})
    env.update(HEALTH_CHECK)
    env.pop("RAY_ADDRESS", None)  # a node starts where we say, not where this shell points
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # under it a worker node refuses to start
    return env


def _start_node(name: str, root: Path, args: list[str], extra_env: dict[str, str] | None) -> RayNode:
    temp_dir = root / name
    temp_dir.mkdir()
    log_path = root / f"{name}.log"
    command = [RAY, "start", *args, "--node-ip-address", LOOPBACK, "--num-cpus", "1", "--temp-dir", str(temp_dir),
               "--disable-usage-stats", "--block", *_node_ports()]
    with open(log_path, "wb") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   env=_node_env(temp_dir, extra_env), start_new_session=True)
    return RayNode(name, temp_dir, process, log_path)


def _alive_raylet_sockets(address: str) -> set[str] | None:
    """The raylet socket paths of the nodes the GCS reports alive (each lies under its node's temp dir), asked
    from a short-lived subprocess so this process never joins the cluster; None if the GCS did not answer."""
    probe = (f"import ray, logging; ray.init(address={address!r}, logging_level=logging.ERROR, log_to_driver=False); "
             "[print(n['RayletSocketName']) for n in ray.nodes() if n['Alive']]")
    env = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
    try:
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, env=env)
    except subprocess.TimeoutExpired:
        return None
    return set(out.stdout.split()) if out.returncode == 0 else None


def _exactly_alive(address: str, nodes: list[RayNode]) -> bool:
    """Whether the nodes the GCS counts alive are exactly `nodes` (a killed node may still count for a while)."""
    sockets = _alive_raylet_sockets(address)
    if sockets is None:
        return False
    owners = [[node for node in nodes if path.startswith(f"{node.temp_dir}/")] for path in sockets]
    return all(len(owner) == 1 for owner in owners) and {owner[0].name for owner in owners} == {n.name for n in nodes}


def _wait_for(condition, what: str, deadline: float, nodes: list[RayNode]) -> None:
    while not condition():
        for node in nodes:
            if not node.alive():
                raise ClusterStartError(f"ray node {node.name} exited with {node.process.returncode} while waiting "
                                        f"for {what}; its log:\n{node.log_path.read_text(errors='replace')[-3000:]}")
        if time.monotonic() > deadline:
            raise ClusterStartError(f"timed out waiting for {what}")
        time.sleep(0.5)


def _answers(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex((LOOPBACK, port)) == 0


# -- stopping ------------------------------------------------------------------------------------------------
def _signal_node(node: RayNode, members: list[psutil.Process], signum: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(node.process.pid, signum)
    for member in members:  # some Ray processes start their own session and leave the group
        with contextlib.suppress(psutil.Error):
            member.send_signal(signum)


def stop_nodes(nodes: list[RayNode], grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERM every node's process group and descendants at once, then SIGKILL what is left after `grace_s`."""
    trees = [(node, node.process_tree()) for node in nodes]
    for node, members in trees:
        _signal_node(node, members, signal.SIGTERM)
    everyone = [member for _, members in trees for member in members]
    _, alive = psutil.wait_procs(everyone, timeout=grace_s)
    for node, members in trees:
        _signal_node(node, [member for member in members if member in alive], signal.SIGKILL)
    psutil.wait_procs(alive, timeout=STOP_TIMEOUT_S)
    for node in nodes:
        with contextlib.suppress(subprocess.TimeoutExpired):
            node.process.wait(timeout=STOP_TIMEOUT_S)


# -- the cluster ---------------------------------------------------------------------------------------------
@dataclass
class RayNodes:
    address: str  # "127.0.0.1:PORT", for ray.init / pgsim --address
    dashboard_url: str  # "http://127.0.0.1:DPORT", for the Jobs API
    client_address: str  # "ray://127.0.0.1:CPORT", for Ray Client
    head: RayNode
    root: Path
    env: dict[str, str] | None
    started: list[RayNode]  # every node ever started, the dead included: cleanup stops them all
    namespace: LoopbackNamespace | None = None  # the private network namespace, when isolated
    workers: list[RayNode] = field(default_factory=list)

    @property
    def nodes(self) -> list[RayNode]:
        return [self.head, *self.workers]

    def worker_raylet_pid(self, index: int = 0) -> int:
        return self.workers[index].raylet_pid()

    def add_worker(self, timeout_s: float = START_TIMEOUT_S) -> RayNode:
        """Start one more worker node and wait until the GCS counts it alive."""
        node = _start_node(f"w{len(self.started)}", self.root, ["--address", self.address], self.env)
        self.started.append(node)
        self.workers.append(node)
        _wait_for(lambda: _exactly_alive(self.address, self.nodes), f"{len(self.nodes)} alive nodes",
                  time.monotonic() + timeout_s, self.nodes)
        return node

    def replace_dead_workers(self) -> None:
        """Start a fresh worker node for each one that died (after a raylet was killed, say)."""
        dead = [node for node in self.workers if not node.alive()]
        if dead:
            stop_nodes(dead)  # whatever of them is left
            self.workers = [node for node in self.workers if node.alive()]
            for _ in dead:
                self.add_worker()

    def processes(self) -> list[psutil.Process]:
        return [process for node in self.nodes for process in node.process_tree()]

    def listening_sockets(self) -> list[tuple[str, int, str, int]]:
        """(ip, port, process name, pid) of every TCP socket in LISTEN state held by a process of the cluster."""
        found = []
        for process in self.processes():
            with contextlib.suppress(psutil.Error):
                for conn in process.net_connections(kind="inet"):
                    if conn.status == psutil.CONN_LISTEN:
                        found.append((conn.laddr.ip, conn.laddr.port, process.name(), process.pid))
        return found


def _start_cluster(root: Path, num_workers: int, env: dict[str, str] | None, started: list[RayNode],
                   start_timeout_s: float) -> RayNodes:
    """Start the head, then the workers once the head's GCS port answers; return when all are alive. Each node is
    appended to `started` as soon as it exists, so the caller stops it whatever fails next."""
    port, dashboard_port, client_port = free_port(), free_port(), free_port()
    head = _start_node("head", root, ["--head", "--port", str(port), "--include-dashboard=true",
                                      "--dashboard-host", LOOPBACK, "--dashboard-port", str(dashboard_port),
                                      "--ray-client-server-port", str(client_port)], env)
    started.append(head)
    deadline = time.monotonic() + start_timeout_s
    _wait_for(lambda: _answers(port), "the head's GCS port", deadline, started)
    address = f"{LOOPBACK}:{port}"
    for index in range(1, num_workers + 1):
        started.append(_start_node(f"w{index}", root, ["--address", address], env))
    _wait_for(lambda: _exactly_alive(address, started), f"{num_workers + 1} alive nodes", deadline, started)
    _wait_for(lambda: _answers(dashboard_port), "the dashboard", deadline, started)
    return RayNodes(address, f"http://{LOOPBACK}:{dashboard_port}", f"ray://{LOOPBACK}:{client_port}", head, root,
                    env, started, workers=started[1:])


@contextlib.contextmanager
def ray_nodes(num_workers: int = 1, env: dict[str, str] | None = None, isolate: bool = True,
              start_timeout_s: float = START_TIMEOUT_S) -> Iterator[RayNodes]:
    """Start a head and `num_workers` worker nodes (1 CPU each) on 127.0.0.1, in a loopback-only network namespace
    unless `isolate` is False (then Ray listens on every interface: see the module docstring); yield their
    addresses and processes; stop them all by PID on exit, whatever happened inside. `env` is added to the nodes'
    environment, so their workers inherit it."""
    root = Path(tempfile.mkdtemp(prefix="rn", dir="/tmp"))  # short: socket paths live under it
    started: list[RayNode] = []
    with contextlib.ExitStack() as stack:
        stack.callback(shutil.rmtree, root, True)
        namespace = stack.enter_context(loopback_namespace()) if isolate else None
        stack.callback(stop_nodes, started)  # registered after the namespace, so it runs before we leave it
        cluster = _start_cluster(root, num_workers, env, started, start_timeout_s)
        cluster.namespace = namespace
        yield cluster


@pytest.fixture(scope="module")
def ray_nodes_cluster():
    """One loopback head + worker node per test module (starting one costs ~15 s); dead workers are replaced."""
    with ray_nodes(num_workers=1) as cluster:
        yield cluster
