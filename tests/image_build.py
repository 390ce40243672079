"""pgsim's CPU image built in the background while the rest of the suite runs.

On a fresh machine `scripts/image.py build` takes minutes (debootstrap, apt, a few GB of wheels unpacked and
written as layers), and little of it competes for the CPU the other tests use. conftest starts it when the
selection holds a container test (and moves those tests to the end); the `image` fixture of tests/test_image.py
waits for it. The build runs at nice 19 in its own session, so the tests before it (and their Ray workers, which
Ray starts at nice 15) keep the CPU. If pytest stops first (-x, ^C), the build is stopped by its process group
(SIGINT first) and the build-step containers it leaves behind are removed.
Where podman cannot run containers no build starts and the fixture says why, as before.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import image as image_tool  # noqa: E402  (scripts/image.py: podman's settings and whether it can run here)

BUILD = [sys.executable, str(ROOT / "scripts" / "image.py"), "build"]
NICENESS = 19  # below Ray's workers (nice 15), so the cluster tests beside it keep the CPU


@dataclass
class Build:
    process: subprocess.Popen
    log: Path
    containers_before: set[str]
    """podman's working containers (buildah's, one per build step) that existed before this build started."""

    def wait(self, timeout: float) -> tuple[int, str]:
        """The build's exit status and its whole output, once it has finished (TimeoutExpired past timeout)."""
        returncode = self.process.wait(timeout=timeout)
        return returncode, self.log.read_text(errors="replace")


KEY = pytest.StashKey[Build]()


def working_containers() -> set[str]:
    """Ids of the build-step containers podman holds (`podman ps --external`), of this build or any other."""
    out = subprocess.run(["podman", "ps", "--all", "--external", "--format", "{{.ID}} {{.Names}}"],
                         env=image_tool.podman_env(), capture_output=True, text=True, timeout=60)
    return {line.split()[0] for line in out.stdout.splitlines() if line.endswith("-working-container")}


def start(config: pytest.Config) -> None:
    if KEY in config.stash or image_tool.podman_problem():
        return
    before = working_containers()
    log = Path(tempfile.mkstemp(prefix="pgsim-image-build-", suffix=".log")[1])
    with log.open("wb") as out:
        process = subprocess.Popen(BUILD, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   start_new_session=True, preexec_fn=lambda: os.nice(NICENESS))
    config.stash[KEY] = Build(process, log, before)


def started(config: pytest.Config) -> Build | None:
    return config.stash.get(KEY, None)


def stop(config: pytest.Config) -> None:
    build = started(config)
    if build is None:
        return
    if build.process.poll() is None:  # pytest stopped first (-x, ^C): stop the build, and remove what it left
        for sig, wait_s in ((signal.SIGINT, 60), (signal.SIGTERM, 30), (signal.SIGKILL, 30)):
            if build.process.poll() is not None:
                break
            os.killpg(build.process.pid, sig)
            try:
                build.process.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                continue
        left = sorted(working_containers() - build.containers_before)  # an interrupted podman build keeps them
        if left:
            subprocess.run(["podman", "rm", "--force", *left], env=image_tool.podman_env(), capture_output=True,
                           timeout=120)
    build.log.unlink(missing_ok=True)
