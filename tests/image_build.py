"""pgsim's CPU image built in the background while the rest of the suite runs.

On a fresh machine `scripts/image.py build` takes minutes (debootstrap, apt, a few GB of wheels unpacked and
written as layers), and little of it competes for the CPU the other tests use. conftest starts it when the
selection holds a container test (and moves those tests to the end); the `image` fixture of tests/test_image.py
waits for it. The build runs at nice 19 in its own session, so the tests before it (and their Ray workers, which
Ray starts at nice 15) keep the CPU, and whatever is left of it when pytest stops is killed by its process group.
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
BUILD = [sys.executable, str(ROOT / "scripts" / "image.py"), "build"]
NICENESS = 19  # below Ray's workers (nice 15), so the cluster tests beside it keep the CPU


@dataclass
class Build:
    process: subprocess.Popen
    log: Path

    def wait(self, timeout: float) -> tuple[int, str]:
        """The build's exit status and its whole output, once it has finished (TimeoutExpired past timeout)."""
        returncode = self.process.wait(timeout=timeout)
        return returncode, self.log.read_text(errors="replace")


KEY = pytest.StashKey[Build]()


def podman_problem() -> str | None:
    sys.path.insert(0, str(ROOT / "scripts"))
    import image as image_tool  # scripts/image.py

    return image_tool.podman_problem()


def start(config: pytest.Config) -> None:
    if KEY in config.stash or podman_problem():
        return
    log = Path(tempfile.mkstemp(prefix="pgsim-image-build-", suffix=".log")[1])
    with log.open("wb") as out:
        process = subprocess.Popen(BUILD, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   start_new_session=True, preexec_fn=lambda: os.nice(NICENESS))
    config.stash[KEY] = Build(process, log)


def started(config: pytest.Config) -> Build | None:
    return config.stash.get(KEY, None)


def stop(config: pytest.Config) -> None:
    build = started(config)
    if build is None:
        return
    if build.process.poll() is None:
        os.killpg(build.process.pid, signal.SIGTERM)
        try:
            build.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(build.process.pid, signal.SIGKILL)
            build.process.wait(timeout=60)
    build.log.unlink(missing_ok=True)
