"""`pgsim run` against clusters as a user meets them: the private local cluster, wrong addresses, requests no node
can hold. Real Ray, real subprocesses."""

import ipaddress
import subprocess
import sys
import time

import psutil
import pytest
from conftest import write_spec
from processes import free_port

pytestmark = [pytest.mark.cluster]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]


def pgsim(*args, timeout=300, env=None):
    return subprocess.run(PGSIM + [str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=env)


def is_loopback(host: str) -> bool:
    address = ipaddress.ip_address(host.split("%")[0])
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def listening_sockets(root_pid: int) -> list[tuple[str, int, str]]:
    """(host, port, process name) of every TCP socket listening in the process tree under root_pid."""
    try:
        root = psutil.Process(root_pid)
        tree = {root.pid: root, **{child.pid: child for child in root.children(recursive=True)}}
    except psutil.NoSuchProcess:
        return []
    found = []
    for connection in psutil.net_connections(kind="tcp"):
        if connection.status == psutil.CONN_LISTEN and connection.pid in tree:
            try:
                name = tree[connection.pid].name()
            except psutil.NoSuchProcess:
                continue
            found.append((connection.laddr.ip, connection.laddr.port, name))
    return found


@pytest.mark.timeout(240)
def test_local_mode_listens_on_loopback_only(tmp_path):
    spec = write_spec(tmp_path, methods="[vanilla, pg]", seeds="[0]", budgets="[8192]")
    driver = subprocess.Popen(PGSIM + ["run", str(spec), "--store", str(tmp_path / "store"), "--no-progress"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    seen: dict[tuple[str, int], str] = {}
    try:
        while driver.poll() is None:
            for host, port, name in listening_sockets(driver.pid):
                seen[(host, port)] = name
            time.sleep(0.2)
        output = driver.stdout.read()
    finally:
        if driver.poll() is None:
            driver.kill()
    assert driver.returncode == 0, output
    names = set(seen.values())
    # the cluster's own servers were seen, so the check below covered them
    assert {"gcs_server", "raylet"} <= names, names
    outside = {address: name for address, name in seen.items() if not is_loopback(address[0])}
    assert not outside, f"listening beyond 127.0.0.1: {outside}"


def test_is_loopback_tells_the_addresses_apart():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("::ffff:127.0.0.1")
    assert not is_loopback("0.0.0.0") and not is_loopback("::") and not is_loopback("192.0.2.2")


@pytest.mark.parametrize("address, expected", [
    (f"127.0.0.1:{free_port()}", "no Ray cluster answers there"),
    (f"ray://127.0.0.1:{free_port()}", "no Ray cluster answers there"),
    ("http://127.0.0.1:8265", "that is a dashboard (Jobs API) address"),
    ("not-an-address", "expected auto, HOST:PORT"),
])
def test_a_wrong_address_is_one_line_and_exit_2_before_anything_runs(tmp_path, address, expected):
    spec = write_spec(tmp_path)
    started = time.time()
    out = pgsim("run", spec, "--store", tmp_path / "store", "--address", address, "--no-progress", timeout=60)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert expected in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert time.time() - started < 30
    assert not list((tmp_path / "store").glob("manifests/*.json"))


def test_a_wrong_address_is_refused_even_when_every_cell_is_done(tmp_path):
    """A run with nothing left to do starts or joins no cluster, but the address it names is still checked."""
    spec = write_spec(tmp_path, methods="[vanilla]", seeds="[0]", budgets="[512]")
    store = tmp_path / "store"
    assert pgsim("run", spec, "--store", store, "--executor", "inprocess", "--no-progress").returncode == 0
    out = pgsim("run", spec, "--store", store, "--address", f"127.0.0.1:{free_port()}", "--no-progress", timeout=60)
    assert out.returncode == 2 and "no Ray cluster answers there" in out.stderr, (out.stdout, out.stderr)
    assert len(out.stderr.strip().splitlines()) == 1


def test_a_request_no_node_can_hold_is_refused_before_any_cell(tmp_path):
    spec = write_spec(tmp_path)
    out = pgsim("run", spec, "--store", tmp_path / "store", "--resource", "train.num_gpus=1", "--no-progress",
                timeout=120)
    assert out.returncode == 2, (out.stdout, out.stderr)
    line = out.stderr.strip()
    assert "resources.train: num_cpus=1, num_gpus=1 fits no node of the local Ray cluster" in line, line
    assert len(line.splitlines()) == 1
    assert not list((tmp_path / "store").glob("manifests/*.json"))
    assert not list((tmp_path / "store").glob("attempts/*"))
    bad = pgsim("run", spec, "--store", tmp_path / "store", "--resource", "replay.gpus=1", timeout=60)
    assert bad.returncode == 2 and "--resource: resources.replay.gpus: unknown key 'gpus'" in bad.stderr, bad.stderr


def _attempt_windows(store, cells) -> list[tuple[float, float]]:
    """(start, end) of each cell's one attempt, from the attempt records and the manifests' finish times."""
    windows = []
    for cell in cells:
        (attempt,) = store.attempts(cell.cell_id)
        windows.append((attempt["started_at"], attempt["started_at"] + cell.identity["sleep_s"]))
    return sorted(windows)


@pytest.mark.parametrize("num_cpus, overlap", [(1.0, True), (2.0, False)])
def test_declared_cpus_reach_ray(ray_cluster, tmp_path, num_cpus, overlap):
    """On the 2-CPU session cluster, two 3 s cells declaring 1 CPU each run side by side; declaring 2 CPUs
    each, one waits for the other."""
    from pgsim.orchestrator.driver import run_cells
    from pgsim.orchestrator.executors import RayExecutor
    from pgsim.orchestrator.ledger import Ledger, sqlite_url
    from pgsim.schema.cells import noop_cell
    from pgsim.schema.spec import Resources
    from pgsim.store.files import Store

    # Two idle workers first (two short cells side by side), so what is measured is Ray's scheduling, not how fast a
    # busy machine starts a worker process.
    warm = [noop_cell(i, sleep_s=1.0, study=f"warm{num_cpus}") for i in range(2)]
    assert run_cells(warm, Store(str(tmp_path / "warm")), Ledger(sqlite_url(tmp_path / "warm.sqlite")),
                     RayExecutor(str(tmp_path / "warm")), Resources(num_cpus=1.0).by_kind()).ok
    store = Store(str(tmp_path))
    cells = [noop_cell(i, sleep_s=3.0, study=f"cpus{num_cpus}") for i in range(2)]
    resources = Resources(num_cpus=num_cpus).by_kind()
    summary = run_cells(cells, store, Ledger(sqlite_url(tmp_path / "ledger.sqlite")), RayExecutor(str(tmp_path)),
                        resources)
    assert summary.ok
    (first_start, first_end), (second_start, _) = _attempt_windows(store, cells)
    assert (second_start < first_end) is overlap, (first_start, first_end, second_start)
