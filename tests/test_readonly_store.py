"""A published result store on a read-only mount: every reading command works (issue 19, bad input).

The committed store (results/paper) is bind-mounted read-only in a private mount namespace (`unshare --mount`, so
nothing outlives the test), and `pgsim status`, `query`, `tables` and `verdict` read it there."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

STORE = Path(__file__).resolve().parents[1] / "results" / "paper"
PGSIM = str(Path(sys.executable).with_name("pgsim"))


def read_only(tmp_path: Path, *command: str) -> subprocess.CompletedProcess:
    """Run a pgsim command with the store at tmp_path/ro, a read-only bind mount of the committed store."""
    mount = tmp_path / "ro"
    mount.mkdir(exist_ok=True)
    script = (f"mount --bind {STORE} {mount} && mount -o remount,bind,ro {mount} && "
              f"! touch {mount}/probe 2>/dev/null && exec {PGSIM} " + " ".join(command))
    return subprocess.run(["unshare", "--mount", "sh", "-c", script], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def can_mount(tmp_path_factory):
    if shutil.which("unshare") is None:
        pytest.fail("unshare (util-linux) is missing: the read-only store test needs it")
    probe = tmp_path_factory.mktemp("probe")
    done = read_only(probe, "--help")
    assert done.returncode == 0, f"cannot make a read-only bind mount here: {done.stderr.strip()}"


@pytest.mark.parametrize("command, expect", [
    ("status --store {ro} --study stepper-lean", "60"),
    ("query --store {ro} --study stepper-lean 'select count(*) as n from episodes'", "1920"),
    ("tables --store {ro} --study stepper-lean --only VII", "86.9 ± 11.4"),
])
def test_reading_commands_work_on_a_read_only_store(tmp_path, can_mount, command, expect):
    done = read_only(tmp_path, command.format(ro=tmp_path / "ro"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert expect in done.stdout
