"""A throwaway S3 server (moto) on 127.0.0.1 for tests and benchmarks: `moto_server()` and its fixture.

moto runs as its own process (`python -m moto.server -H 127.0.0.1 -p PORT`), so a writer a test SIGKILLs mid-upload
cannot take the server down with it, and the server keeps its objects in memory until it is stopped by its PID when
the block ends, failing test or not (SIGTERM, then SIGKILL).

The server's `env` is the standard AWS environment a client on a real cluster node would have: access key,
a distinctive random secret key (so tests can check it lands nowhere), region and AWS_ENDPOINT_URL; instance
metadata lookups are off and the user's own ~/.aws files are not read. pgsim reads nothing else.

`enforce_auth=True` starts a server that checks credentials (moto's INITIAL_NO_AUTH_ACTION_COUNT=0): every request
with the `env` keys is then denied, which is what a bucket that denies access looks like to a client.

Benchmarks import it with tests/ on sys.path: `from s3_server import moto_server`.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from processes import free_port, stop_process

START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
REGION = "us-east-1"


@dataclass
class MotoServer:
    endpoint: str
    env: dict[str, str]
    pid: int

    @property
    def secret_key(self) -> str:
        return self.env["AWS_SECRET_ACCESS_KEY"]

    def client(self):
        """A boto3 S3 client with this server's credentials, for test set-up and inspection."""
        import boto3

        return boto3.client("s3", endpoint_url=self.endpoint, region_name=REGION,
                            aws_access_key_id=self.env["AWS_ACCESS_KEY_ID"],
                            aws_secret_access_key=self.env["AWS_SECRET_ACCESS_KEY"])

    def make_bucket(self, name: str) -> str:
        self.client().create_bucket(Bucket=name)
        return name

    def objects(self, bucket: str) -> dict[str, bytes]:
        """Every object of a bucket, key -> bytes (to search them for what must not be there)."""
        client, found = self.client(), {}
        for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket):
            for item in page.get("Contents", []):
                found[item["Key"]] = client.get_object(Bucket=bucket, Key=item["Key"])["Body"].read()
        return found


def client_env(endpoint: str) -> dict[str, str]:
    """The AWS environment of a client of this server: fresh keys, the endpoint, nothing read from ~/.aws."""
    return {
        "AWS_ACCESS_KEY_ID": "AKIAPGSIM" + secrets.token_hex(6).upper(),
        "AWS_SECRET_ACCESS_KEY": "pgsim-test-secret-" + secrets.token_urlsafe(24),
        "AWS_DEFAULT_REGION": REGION,
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_EC2_METADATA_DISABLED": "true",
        "AWS_CONFIG_FILE": os.devnull,
        "AWS_SHARED_CREDENTIALS_FILE": os.devnull,
    }


def _server_env(enforce_auth: bool) -> dict[str, str]:
    env = {key: value for key, value in os.environ.items() if not key.startswith("AWS_")}
    if enforce_auth:
        env["INITIAL_NO_AUTH_ACTION_COUNT"] = "0"
    else:
        env.pop("INITIAL_NO_AUTH_ACTION_COUNT", None)
    return env


def _start(port: int, log: Path, enforce_auth: bool) -> subprocess.Popen:
    with log.open("ab") as log_file:
        return subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                                stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=_server_env(enforce_auth), start_new_session=True)


def _answers(endpoint: str) -> bool:
    try:  # moto's own API, outside S3 and its authentication
        with urllib.request.urlopen(f"{endpoint}/moto-api/data.json", timeout=1) as response:
            return response.status == 200
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return False


def _wait_until_ready(process: subprocess.Popen, endpoint: str, log: Path) -> bool:
    """True once it answers; False when it exited (e.g. the port was taken); raises on timeout."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            return False
        if _answers(endpoint):
            return True
        time.sleep(0.1)
    raise RuntimeError(f"moto did not answer within {START_TIMEOUT_S:.0f} s; its log:\n"
                       + log.read_text(errors="replace")[-2000:])


@contextlib.contextmanager
def moto_server(enforce_auth: bool = False) -> Iterator[MotoServer]:
    """Start moto's S3 server on 127.0.0.1 (free port), yield it, stop it by PID."""
    folder = Path(tempfile.mkdtemp(prefix="pgsim-moto-"))
    log = folder / "moto.log"
    process = None
    try:
        for _ in range(3):  # the free port can be taken between probing it and moto binding it
            port = free_port()
            endpoint = f"http://127.0.0.1:{port}"
            process = _start(port, log, enforce_auth)
            if _wait_until_ready(process, endpoint, log):
                break
            stop_process(process, STOP_TIMEOUT_S)
        else:
            raise RuntimeError("moto exited at start three times; its log:\n" + log.read_text(errors="replace")[-2000:])
        yield MotoServer(endpoint=endpoint, env=client_env(endpoint), pid=process.pid)
    finally:
        if process is not None:
            stop_process(process, STOP_TIMEOUT_S)
        with contextlib.suppress(OSError):
            log.unlink()
            folder.rmdir()


@pytest.fixture(scope="session", name="s3_server")
def s3_server_fixture() -> Iterator[MotoServer]:
    """One server for the whole session; each test makes its own bucket."""
    with moto_server() as server:
        yield server
