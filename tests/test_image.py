"""pgsim's CPU image, built here with podman (scripts/image.py) and run: its pins and Vulkan device checked inside,
a study run in a container giving the host's rows, and a Ray cluster of two of its containers running a study
that `pgsim submit` sends from the host, into an S3 store (moto) with a PostgreSQL ledger.

Marker `container`: `make test` runs these where podman can run containers (scripts/image.py check) and prints
why not otherwise. The build is scripts/image.py's own, so the layers it caches make a second run take seconds
unless the Dockerfile, pyproject.toml or pgsim's sources changed; the first build on a fresh machine takes minutes
(docker/README.md gives the figures), so conftest starts it when the suite is collected and runs these tests last
(tests/image_build.py): from nothing, base included, it took 611 s beside the first 40 minutes of the suite.

Every container runs in a private network namespace with only `lo` (tests/ray_nodes.py), with the host network of
that namespace: Ray's ports, moto and PostgreSQL are on its 127.0.0.1 and nowhere else, and every container is
removed by name whatever happens.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import secrets
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import image_build
import pytest
from conftest import read_part, result_rows, rows_without_timing, run_in_process, write_spec
from pg_server import postgres_server
from ray_nodes import _node_ports, free_port, loopback_namespace
from s3_server import moto_server

from pgsim.schema.spec import load_spec

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import image as image_tool  # noqa: E402  (scripts/image.py)

pytestmark = [pytest.mark.container]

PGSIM = [sys.executable, "-m", "pgsim.orchestrator"]
TABLES = ("episodes", "train_log")
GRID = {"methods": "[vanilla, pg]", "seeds": "[0, 1]", "budgets": "[512, 1024]"}  # 4 runs x 2 segments + 16 replays
BUILD_TIMEOUT_S = 3000
RUN_TIMEOUT_S = 420


def podman(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(["podman", *args], env=image_tool.podman_env(), capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="session")
def image(request) -> str:
    problem = image_tool.podman_problem()
    if problem:  # make test does not select this marker here; a direct pytest run says why it cannot
        pytest.fail(problem)
    build = image_build.started(request.config)  # begun when the suite was collected (tests/image_build.py)
    assert build is not None, "conftest starts the image build for every selection with a container test"
    returncode, output = build.wait(timeout=BUILD_TIMEOUT_S)
    assert returncode == 0, output[-6000:]
    assert re.search(r"built localhost/pgsim/cpu:\S+ in \d+ s: [\d.]+ GB", output), output[-3000:]
    return image_tool.CPU_TAG


@contextlib.contextmanager
def containers() -> Iterator[list[str]]:
    """Names of the containers a test starts; each is removed (stopped first) on the way out."""
    names: list[str] = []
    try:
        yield names
    finally:
        for name in names:
            podman("rm", "--force", "--time", "5", name, timeout=60)
        assert not [name for name in names if podman("container", "exists", name).returncode == 0]


def container_name(role: str) -> str:
    return f"pgsim-test-{role}-{secrets.token_hex(3)}"


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    folder = tmp_path_factory.mktemp("grid")
    spec_path = write_spec(folder, study="image", **GRID)
    run_in_process(load_spec(spec_path), folder / "host")
    return spec_path, {table: result_rows(folder / "host", table) for table in TABLES}


def test_the_image_has_every_pin_and_a_vulkan_device(image):
    out = podman("run", "--rm", image, "python", "docker/verify_image.py", "--vulkan")
    assert out.returncode == 0, out.stderr
    assert "every pinned dependency is installed at its pinned version" in out.stdout
    versions = podman("run", "--rm", image, "python", "-c", "import sys, torch, ray, pgsim; "
                      "print(sys.version.split()[0], torch.__version__, ray.__version__)")
    python, torch, ray = versions.stdout.split()
    assert python.startswith("3.11.") and torch.startswith("2.14.1") and ray == "2.61.0", versions
    default = podman("run", "--rm", image)  # the image's CMD: validate the paper grid's spec
    assert default.returncode == 0 and "paper-131k" in default.stdout, (default.stdout, default.stderr)


@pytest.mark.timeout(600)
def test_a_study_run_in_a_container_gives_the_hosts_rows(image, grid, tmp_path):
    spec_path, host_rows = grid
    work = tmp_path / "work"
    work.mkdir()
    (work / "spec.yaml").write_text(spec_path.read_text())
    with loopback_namespace(), containers() as names:
        names.append(container_name("run"))
        out = podman("run", "--name", names[0], "--volume", f"{work}:/work", image,
                     "pgsim", "run", "/work/spec.yaml", "--store", "/work/store", "--no-progress",
                     timeout=RUN_TIMEOUT_S)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "24 ran, 0 failed" in out.stdout, out.stdout[-2000:]
    for table in TABLES:
        assert result_rows(work / "store", table) == host_rows[table], table


def ray_start(image: str, name: str, head_args: list[str], env: dict[str, str]) -> list[str]:
    environment = [f"--env={key}={value}" for key, value in env.items()]
    return ["run", "--detach", "--name", name, *environment, image,
            "ray", "start", "--block", "--node-ip-address=127.0.0.1", "--num-cpus=1", *head_args, *_node_ports()]


def wait_for_nodes(head: str, count: int, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    script = ("import ray; ray.init(address='auto', logging_level='ERROR'); "
              "print(len([n for n in ray.nodes() if n['Alive']]))")
    while time.monotonic() < deadline:
        out = podman("exec", head, "python", "-c", script, timeout=60)
        if out.returncode == 0 and out.stdout.strip().splitlines()[-1:] == [str(count)]:
            return
        time.sleep(2)
    logs = podman("logs", head).stdout[-2000:]
    pytest.fail(f"the cluster did not reach {count} live nodes in {timeout_s:.0f} s; head's log:\n{logs}")


@pytest.mark.timeout(900)
def test_a_cluster_of_two_containers_runs_a_submitted_study_into_s3_and_postgres(image, grid, tmp_path):
    spec_path, host_rows = grid
    with loopback_namespace(), moto_server() as s3, postgres_server() as pg, containers() as names:
        # Ray 2.61 authenticates every connection by a token: `ray start --head` refuses to start without one, and
        # the Jobs API refuses a client without it. One per test, for both containers and the host's pgsim.
        # The ledger's password reaches the nodes as PGPASSWORD (pgsim submit refuses a URL carrying one: a job's
        # entrypoint is visible to everyone who lists the cluster's jobs).
        token = {"RAY_AUTH_TOKEN": secrets.token_hex(32), "PGPASSWORD": pg.password}
        bucket = s3.make_bucket("image-cluster")
        database = pg.new_database().database
        ledger = f"postgresql+psycopg://{pg.user}@{pg.host}:{pg.port}/{database}"
        gcs, dashboard = free_port(), free_port()
        head, worker = container_name("head"), container_name("worker")
        names += [head, worker]
        started = podman(*ray_start(image, head, ["--head", f"--port={gcs}", "--dashboard-host=127.0.0.1",
                                                  f"--dashboard-port={dashboard}", "--include-dashboard=true"],
                                    {**s3.env, **token}))
        assert started.returncode == 0, started.stderr
        wait_for_nodes(head, 1)
        started = podman(*ray_start(image, worker, [f"--address=127.0.0.1:{gcs}"], {**s3.env, **token}))
        assert started.returncode == 0, started.stderr
        wait_for_nodes(head, 2)

        env = {**{key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}, **token}
        address = f"http://127.0.0.1:{dashboard}"
        submitted = subprocess.run(PGSIM + ["submit", str(spec_path), "--address", address, "--store",
                                            f"s3://{bucket}/study", "--ledger", ledger],
                                   capture_output=True, text=True, timeout=120, env=env)
        assert submitted.returncode == 0, (submitted.stdout, submitted.stderr)
        job = re.search(r"as Ray job (\S+)", submitted.stdout).group(1)
        followed = subprocess.run(PGSIM + ["logs", job, "--address", address, "--follow"], capture_output=True,
                                  text=True, timeout=RUN_TIMEOUT_S, env=env)
        assert followed.returncode == 0, followed.stdout[-3000:] + followed.stderr[-3000:]
        assert "24 ran, 0 failed" in followed.stdout, followed.stdout[-2000:]

        objects = s3.objects(bucket)
        for table in TABLES:
            parts = [data for key, data in objects.items()
                     if key.startswith(f"study/{table}/") and key.endswith(".parquet")]
            assert rows_without_timing((read_part(io.BytesIO(blob)) for blob in parts), table) == host_rows[table]
        hosts = podman("exec", head, "python", "-c", "import ray; ray.init(address='auto', logging_level='ERROR'); "
                       "print(sorted({n['NodeManagerAddress'] for n in ray.nodes()}))").stdout
        assert "['127.0.0.1']" in hosts  # both nodes on loopback
        assert not [key for key, data in objects.items() if s3.secret_key.encode() in data]


def test_a_failed_build_names_its_step_and_last_lines_and_tags_nothing(image, tmp_path):
    """A Dockerfile whose second step fails, on the base the image was built on: exit 1, the failing step and the
    command's last output lines, and no image under the tag."""
    base = image_tool.make_base(log=lambda line: None)
    dockerfile = tmp_path / "broken.Dockerfile"
    dockerfile.write_text("ARG BASE\nFROM ${BASE}\nRUN echo pgsim-about-to-fail && false\n")
    (tmp_path / "broken.Dockerfile.dockerignore").write_text("*\n")
    tag = f"localhost/pgsim-test/broken:{secrets.token_hex(3)}"
    with pytest.raises(image_tool.ImageError) as error:
        image_tool.build(dockerfile, tag, base, log=lambda line: None, context=tmp_path)
    message = str(error.value)
    assert error.value.code == 1
    assert message.startswith(f"podman build of {tag} failed at STEP 2/2: RUN echo pgsim-about-to-fail && false")
    assert "pgsim-about-to-fail" in message.split("its last lines:", 1)[1]
    assert not image_tool.image_exists(tag)


def test_without_podman_the_image_commands_say_what_is_missing_in_one_line(tmp_path):
    bare = tmp_path / "bin"
    bare.mkdir()
    for tool in ("python3", "sh"):
        (bare / tool).symlink_to(shutil.which(tool))
    env = {"PATH": str(bare), "HOME": str(tmp_path)}
    for command in ("check", "build", "base"):
        out = subprocess.run([sys.executable, str(ROOT / "scripts" / "image.py"), command], capture_output=True,
                             text=True, timeout=60, env=env)
        assert out.returncode == 2, (command, out.stdout, out.stderr)
        assert out.stderr.strip().splitlines() == [
            "error: podman is not installed: run scripts/ensure_podman.sh as root (Debian's podman, runc and "
            "debootstrap)"], out.stderr
