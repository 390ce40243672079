"""An id must mean its results: the golden cells of every task (tests/golden.py) give the recorded digests."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from conftest import write_spec
from golden import GOLDEN_FILE, GOLDEN_SPECS, task_digests

from pgsim.schema.registry import WORKER_SEMANTICS_VERSION

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from arith_fingerprint import fingerprint  # noqa: E402

pytestmark = [pytest.mark.sim]

RECORDED = json.loads(GOLDEN_FILE.read_text())


def test_golden_file_is_for_this_worker_version():
    assert RECORDED["worker_semantics_version"] == WORKER_SEMANTICS_VERSION, (
        f"WORKER_SEMANTICS_VERSION is {WORKER_SEMANTICS_VERSION} but {GOLDEN_FILE.name} was written at "
        f"{RECORDED['worker_semantics_version']}: after bumping the version, rewrite it with "
        "`.venv/bin/python tests/golden.py --write`")
    assert set(RECORDED["digests"]) == set(GOLDEN_SPECS)


@pytest.mark.parametrize("task", sorted(GOLDEN_SPECS))
def test_golden_cell_gives_recorded_digests(task):
    got, want = task_digests(task), RECORDED["digests"][task]
    assert got["cell_ids"] == want["cell_ids"], (
        f"{task}: the golden cells' ids changed: the identity of a cell changed (its spec, its defaults or the "
        "canonical form); if that was meant, bump WORKER_SEMANTICS_VERSION and rewrite the goldens")
    mine, theirs = fingerprint(), RECORDED["arithmetic_fingerprint"]
    where = ("" if mine == theirs else
             f" (this machine's arithmetic fingerprint {mine} differs from the one the goldens were written "
             f"under, {theirs}: see docs/architecture.md, Determinism)")
    changed = [key for key in ("checkpoint", "resume", "train_log", "episodes") if got[key] != want[key]]
    assert not changed, (
        f"{task}: same cell ids, different {', '.join(changed)}{where}: a change altered results without a "
        "worker-semantics bump. Bump WORKER_SEMANTICS_VERSION in schema/registry.py and rewrite the goldens "
        "(`.venv/bin/python tests/golden.py --write`), or undo what changed the arithmetic")


def test_kernel_pins_are_in_effect_here_and_in_ray_workers(ray_cluster):
    """The pins must be set before numpy/torch load, in the driver and in every worker (docs/architecture.md,
    Determinism)."""
    from pgsim.arithmetic import applicable_pins, in_effect, kernel_problem, openblas_core

    pins = applicable_pins()
    assert pins, "this x86-64 machine with AVX2/FMA takes the pins"
    assert in_effect() == pins and openblas_core() == "Haswell" and kernel_problem() is None

    @ray_cluster.remote
    def worker_view():
        from pgsim.arithmetic import in_effect, kernel_problem, openblas_core

        return in_effect(), openblas_core(), kernel_problem()

    assert ray_cluster.get(worker_view.remote(), timeout=120) == (pins, "Haswell", None)


def test_a_cell_refuses_to_run_on_unpinned_kernels(tmp_path):
    """numpy loaded before pgsim (OpenBLAS picked its own kernel): the cell says so in one line and runs nothing."""
    import subprocess

    script = (
        "import numpy\n"  # before pgsim: OpenBLAS chooses the CPU's own kernel
        "from pgsim.schema.cells import expand_cells\n"
        "from pgsim.schema.spec import load_spec\n"
        "from pgsim.workers.run import CellError, run_cell\n"
        f"cell = expand_cells(load_spec({str(write_spec(tmp_path))!r}))[0]\n"
        "try:\n"
        f"    run_cell(cell.payload(), {str(tmp_path / 'store')!r})\n"
        "except CellError as exc:\n"
        "    print(exc)\n")
    from pgsim.arithmetic import PINS

    unpinned = {key: value for key, value in os.environ.items() if key not in PINS}
    probe = "import numpy, pgsim.arithmetic as a; print(a.openblas_core())"
    own_core = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                              env=unpinned).stdout.strip()
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=unpinned)
    if own_core == "Haswell":  # this CPU's own choice is the pinned kernel: nothing to refuse
        assert out.returncode == 0 and not out.stdout, out.stdout + out.stderr
        return
    assert (f"numpy's OpenBLAS runs {own_core} kernels: numpy was loaded before pgsim set OPENBLAS_CORETYPE"
            in out.stdout), out.stdout + out.stderr
    assert not (tmp_path / "store").exists()



def test_the_maniskill_goldens_run_on_the_lean_stepper():
    """So test_golden_cell_gives_recorded_digests checks that the lean stepper gives the bytes recorded under
    ManiSkill's own env.step() (tests/golden_digests.json predates the lean stepper)."""
    from golden import golden_spec

    from pgsim.schema.cells import expand_cells

    for task in ("PushCube-v1", "PullCube-v1", "PokeCube-v1"):
        assert {cell.payload().runtime.stepper for cell in expand_cells(golden_spec(task))} == {"lean"}


def test_the_end_effector_goldens_are_the_same_on_either_stepper(monkeypatch):
    """The golden PushCube cells under pd_ee_delta_pos: ManiSkill's own env.step() and the lean stepper commit the
    same checkpoint, resume state, train_log and episodes rows; a step counter shows each run stepped its own way."""
    from pgsim.workers.envs.lean import LeanManiSkillBatchEnv
    from pgsim.workers.envs.maniskill import ManiSkillBatchEnv

    steps = {"lean": 0, "maniskill": 0}
    lean_step, maniskill_step = LeanManiSkillBatchEnv.step, ManiSkillBatchEnv.step

    def counted(kind, step):
        def wrapper(self, actions):
            steps[kind] += 1
            return step(self, actions)
        return wrapper

    monkeypatch.setattr(LeanManiSkillBatchEnv, "step", counted("lean", lean_step))
    monkeypatch.setattr(ManiSkillBatchEnv, "step", counted("maniskill", maniskill_step))
    lean = task_digests("PushCube-v1", {"control_mode": "pd_ee_delta_pos", "stepper": "lean"})
    assert steps["lean"] > 0 and steps["maniskill"] == 0, steps
    maniskill = task_digests("PushCube-v1", {"control_mode": "pd_ee_delta_pos", "stepper": "maniskill"})
    assert steps["maniskill"] > 0, steps
    assert lean == maniskill
    assert lean["cell_ids"] != RECORDED["digests"]["PushCube-v1"]["cell_ids"]  # the controller is in the ids
