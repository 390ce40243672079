"""`pgsim submit / jobs / logs`: the driver as a Ray Job, through the Jobs API that Ray's dashboard serves.

The job's entrypoint is `pgsim run SPEC --address auto --store URI ...` in a `runtime_env` whose working_dir holds
the spec file, so the cluster needs pgsim installed (see docker/) but not this machine's files. The driver then runs
on the head node: the store must be a location the head and every worker reach (an object store such as
s3://bucket/prefix, or a shared volume), and the ledger a database they all reach (or SQLite inside a local store on
the head). Credentials come from each node's own environment; a ledger URL with a password in it is refused, because
an entrypoint is shown to everyone who can list the cluster's jobs.
"""

from __future__ import annotations

import asyncio
import shlex
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError

from pgsim.errors import ClusterError

if TYPE_CHECKING:  # imported where a client is made: the Jobs SDK is slow to load
    from ray.job_submission import JobSubmissionClient

SPEC_NAME = "study.yaml"  # the spec's name inside the job's working_dir


class JobsError(ClusterError):
    """A Jobs API call that cannot go ahead, as one line."""


@dataclass
class SubmittedJob:
    job_id: str
    entrypoint: str


def dashboard_client(address: str) -> JobSubmissionClient:
    """A JobSubmissionClient for http(s)://HEAD:8265, or JobsError naming the address."""
    if not address.startswith(("http://", "https://")):
        raise JobsError(f"--address {address!r}: expected the dashboard's URL, e.g. http://HEAD:8265 (the Jobs API "
                        "is served there; `pgsim run --address HOST:6379` joins a cluster directly)")
    import logging

    from ray.job_submission import JobSubmissionClient

    # The SDK's modules set their own loggers to INFO and log each package upload and websocket close on stderr.
    for name in ("ray.dashboard.modules.dashboard_sdk", "ray.dashboard.modules.job.sdk",
                 "ray._private.runtime_env.packaging"):
        logging.getLogger(name).setLevel(logging.WARNING)
    try:
        return JobSubmissionClient(address)
    except Exception as exc:  # noqa: BLE001 - ConnectionError, requests' errors, version mismatches
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise JobsError(f"--address {address}: cannot reach the Ray Jobs API ({first}); is the head's dashboard "
                        "running (`ray start --head --include-dashboard=true`, ray[default] installed)?") from None


def refuse_password_in_url(ledger: str | None) -> None:
    if not ledger:
        return
    try:
        url = make_url(ledger)
    except ArgumentError:
        raise JobsError(f"--ledger {ledger!r} is not a database URL (expected e.g. "
                        "postgresql://user@host/db)") from None
    if url.password:
        raise JobsError(f"--ledger {url.render_as_string(hide_password=True)}: the URL carries a password, and a "
                        "job's entrypoint is visible to everyone who lists the cluster's jobs; give the nodes "
                        "PGPASSWORD or a ~/.pgpass instead")


def job_entrypoint(store: str, ledger: str | None, resources: list[str]) -> str:
    words = ["pgsim", "run", SPEC_NAME, "--address", "auto", "--store", store, "--no-progress"]
    if ledger:
        words += ["--ledger", ledger]
    for resource in resources:
        words += ["--resource", resource]
    return shlex.join(words)


def submit_study(address: str, study: str, spec_text: str, store: str, ledger: str | None,
                 resources: list[str]) -> SubmittedJob:
    """Submit the driver of one study as a Ray Job; returns its id."""
    refuse_password_in_url(ledger)
    client = dashboard_client(address)
    entrypoint = job_entrypoint(store, ledger, resources)
    job_id = f"pgsim-{study}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
    with tempfile.TemporaryDirectory(prefix="pgsim-job-") as folder:
        Path(folder, SPEC_NAME).write_text(spec_text)
        try:
            client.submit_job(entrypoint=entrypoint, submission_id=job_id, runtime_env={"working_dir": folder},
                              metadata={"pgsim_study": study})
        except Exception as exc:  # noqa: BLE001 - the API's own errors, as one line
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise JobsError(f"--address {address}: the Jobs API refused the submission ({first})") from None
    return SubmittedJob(job_id, entrypoint)


def list_jobs(address: str) -> list[dict[str, Any]]:
    """Every job of the cluster, newest first: id, status, study, start and end (epoch s), entrypoint."""
    client = dashboard_client(address)
    rows = []
    for job in client.list_jobs():
        rows.append({"job_id": job.submission_id or job.job_id, "status": str(job.status.value),
                     "study": (job.metadata or {}).get("pgsim_study", ""),
                     "start": (job.start_time or 0) / 1000, "end": (job.end_time or 0) / 1000 or None,
                     "entrypoint": job.entrypoint})
    return sorted(rows, key=lambda row: row["start"], reverse=True)


def job_logs(address: str, job_id: str, follow: bool, write: Callable[[str], object]) -> str:
    """Write the job's logs through `write`; with `follow`, until the job ends. Returns the job's final status."""
    client = dashboard_client(address)
    try:
        status = client.get_job_status(job_id)
    except Exception:  # noqa: BLE001 - the SDK raises RuntimeError with an HTTP body for unknown ids
        raise JobsError(f"no job {job_id!r} on {address} (`pgsim jobs --address {address}` lists them)") from None
    if not follow:
        write(client.get_job_logs(job_id))
        return str(status.value)

    async def tail() -> None:
        async for lines in client.tail_job_logs(job_id):
            write(lines)

    asyncio.run(tail())
    return str(client.get_job_status(job_id).value)
