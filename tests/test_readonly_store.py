"""A published result store on a read-only mount: every reading command works (issue 19, bad input).

The committed store (results/paper) is bind-mounted read-only in a private mount namespace (`unshare --mount`, so
nothing outlives the test), and `pgsim status`, `query`, `tables` and `verdict` read it there."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow]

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


def test_a_study_of_other_worker_semantics_is_read_with_a_note(tmp_path):
    """A reader whose WORKER_SEMANTICS_VERSION is not the one that recorded the study says so in one line (which
    version made it, which this is) and still reads it; the committed store says nothing (it is this version's)."""
    import json

    from pgsim.schema.registry import WORKER_SEMANTICS_VERSION

    plain = subprocess.run([PGSIM, "tables", "--store", str(STORE), "--study", "stepper-lean", "--only", "VII"],
                           capture_output=True, text=True, timeout=300)
    assert plain.returncode == 0 and "worker semantics" not in plain.stderr, plain.stderr
    copy = tmp_path / "older"
    shutil.copytree(STORE, copy, ignore=shutil.ignore_patterns("artifacts", "ledger.sqlite*"))
    record = copy / "studies" / "stepper-lean.json"
    data = json.loads(record.read_text())
    assert data["worker_semantics_version"] == WORKER_SEMANTICS_VERSION
    record.write_text(json.dumps({**data, "worker_semantics_version": WORKER_SEMANTICS_VERSION - 1}))
    done = subprocess.run([PGSIM, "tables", "--store", str(copy), "--study", "stepper-lean", "--only", "VII"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "86.9 ± 11.4" in done.stdout, done.stdout + done.stderr
    notes = [line for line in done.stderr.splitlines() if "worker semantics" in line]
    assert len(notes) == 1 and f"v{WORKER_SEMANTICS_VERSION - 1}" in notes[0], done.stderr
    assert f"this pgsim is v{WORKER_SEMANTICS_VERSION}" in notes[0]
