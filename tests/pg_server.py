"""A throwaway PostgreSQL server on 127.0.0.1 for tests and benchmarks: `postgres_server()` and its fixture.

initdb refuses to run as root, so as root the server runs as user `nobody` (the temp folder is chowned to it);
as any other user it runs as that user. The server listens on 127.0.0.1 and a socket in the temp folder only,
with a password'd superuser, so tests can check that the password never reaches an error message. It is
stopped by its PID when the block ends, failing test or not: SIGINT (PostgreSQL's fast shutdown, which does not
wait for clients to hang up, unlike SIGTERM's smart shutdown), then SIGKILL of it and its children.

Benchmarks import it with tests/ on sys.path: `from pg_server import postgres_server`.
"""

from __future__ import annotations

import contextlib
import os
import pwd
import secrets
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from processes import free_port, stop_process
from sqlalchemy.engine import URL

PG_BIN = Path(os.environ.get("PGSIM_PG_BIN", "/usr/lib/postgresql/15/bin"))
USER = "pgsim"
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0


@dataclass
class PostgresServer:
    port: int
    password: str
    pid: int
    user: str = USER
    host: str = "127.0.0.1"
    _databases: int = field(default=0, repr=False)

    def url(self, dbname: str = "postgres") -> URL:
        return URL.create("postgresql+psycopg", username=self.user, password=self.password, host=self.host,
                          port=self.port, database=dbname)

    def new_database(self) -> URL:
        """A fresh, empty database on this server (so tests sharing the server never see each other's rows)."""
        import psycopg

        self._databases += 1
        name = f"db_{os.getpid()}_{self._databases}_{secrets.token_hex(3)}"
        with psycopg.connect(host=self.host, port=self.port, user=self.user, password=self.password,
                             dbname="postgres", autocommit=True, connect_timeout=5) as connection:
            connection.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)


def _run_as() -> dict:
    """Popen keywords that drop root to `nobody` (initdb refuses root); nothing for other users."""
    if os.geteuid() != 0:
        return {}
    return {"user": "nobody", "group": pwd.getpwnam("nobody").pw_gid, "extra_groups": []}


def _init_cluster(folder: Path, password: str) -> Path:
    data = folder / "data"
    password_file = folder / "password"
    password_file.write_text(password + "\n")
    if os.geteuid() == 0:
        nobody = pwd.getpwnam("nobody")
        for path in (folder, password_file):
            os.chown(path, nobody.pw_uid, nobody.pw_gid)
    subprocess.run([str(PG_BIN / "initdb"), "-D", str(data), "-U", USER, f"--pwfile={password_file}",
                    "--auth=scram-sha-256", "--encoding=UTF8", "--locale=C", "--no-sync"],
                   check=True, capture_output=True, timeout=120, cwd=folder, **_run_as())
    password_file.unlink()
    return data


def _accepts_connections(port: int, password: str) -> bool:
    import psycopg

    try:
        with psycopg.connect(host="127.0.0.1", port=port, user=USER, password=password, dbname="postgres",
                             connect_timeout=1):
            return True
    except psycopg.OperationalError:
        return False


def _children(pid: int) -> list[int]:
    found = []
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            found += [int(child) for child in (task / "children").read_text().split()]
    return found


def _stop(process: subprocess.Popen) -> None:
    """Fast shutdown by PID; SIGKILL for it and whatever children are left when that takes too long."""
    children = _children(process.pid)
    stop_process(process, STOP_TIMEOUT_S, first_signal=signal.SIGINT)
    for child in children:  # they exit on postmaster death by themselves; this is for when they do not
        with contextlib.suppress(ProcessLookupError):
            os.kill(child, signal.SIGKILL)


def _start(data: Path, sockets: Path, port: int, log: Path) -> subprocess.Popen:
    with log.open("ab") as log_file:
        return subprocess.Popen(
            [str(PG_BIN / "postgres"), "-D", str(data), "-k", str(sockets), "-h", "127.0.0.1", "-p", str(port),
             "-c", "fsync=off", "-c", "synchronous_commit=off", "-c", "full_page_writes=off",
             "-c", "max_connections=100", "-c", "shared_buffers=32MB"],
            stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=data.parent,
            start_new_session=True, **_run_as())


def _wait_until_ready(process: subprocess.Popen, port: int, password: str, log: Path) -> bool:
    """True once it accepts connections; False when it exited (e.g. the port was taken); raises on timeout."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            return False
        if _accepts_connections(port, password):
            return True
        time.sleep(0.1)
    raise RuntimeError(f"PostgreSQL did not accept connections within {START_TIMEOUT_S:.0f} s; its log:\n"
                       + log.read_text(errors="replace")[-2000:])


@contextlib.contextmanager
def postgres_server() -> Iterator[PostgresServer]:
    """Start a fresh PostgreSQL on 127.0.0.1 (free port), yield it, stop it by PID and delete its files."""
    folder = Path(tempfile.mkdtemp(prefix="pgsim-pg-"))
    process = None
    try:
        password = secrets.token_urlsafe(16)
        data = _init_cluster(folder, password)
        sockets, log = folder / "sockets", folder / "postgres.log"
        sockets.mkdir()
        log.touch()
        if os.geteuid() == 0:
            nobody = pwd.getpwnam("nobody")
            for path in (sockets, log):
                os.chown(path, nobody.pw_uid, nobody.pw_gid)
        for _ in range(3):  # the free port can be taken between probing it and postgres binding it
            port = free_port()
            process = _start(data, sockets, port, log)
            if _wait_until_ready(process, port, password, log):
                break
            _stop(process)
        else:
            raise RuntimeError("PostgreSQL exited at start three times; its log:\n"
                               + log.read_text(errors="replace")[-2000:])
        yield PostgresServer(port=port, password=password, pid=process.pid)
    finally:
        if process is not None:
            _stop(process)
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session", name="postgres_server")
def postgres_server_fixture() -> Iterator[PostgresServer]:
    """One server for the whole session; each test takes its own database with `new_database()`."""
    with postgres_server() as server:
        yield server
