"""Every manifest records its numeric environment; `pgsim status` and the report say when a store mixes them."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run_in_process, write_spec
from typer.testing import CliRunner

from pgsim.arithmetic import environment_label, environment_mix, numeric_environment
from pgsim.orchestrator.cli import app
from pgsim.orchestrator.ledger import CellResult, Ledger, sqlite_url
from pgsim.schema.cell_models import Manifest
from pgsim.schema.cells import expand_cells
from pgsim.schema.spec import load_spec
from pgsim.store.files import Store

pytestmark = [pytest.mark.slow]

HERE = {"machine": "x86_64", "cpu": "Intel(R) Xeon(R) Platinum 8480+", "cpu_flags": ["avx2", "fma", "avx512f"],
        "blas": "scipy-openblas 0.3.31", "blas_core": "Haswell", "torch_cpu_capability": "AVX2", "torch_mkl": True,
        "versions": {"numpy": "2.4.6", "torch": "2.14.1", "sapien": "3.0.3", "mani_skill": "3.0.1"}}
THERE = {**HERE, "cpu": "AMD EPYC 9654 96-Core Processor", "cpu_flags": ["avx2", "fma"]}


def test_this_process_records_its_cpu_kernels_and_library_versions():
    environment = numeric_environment()
    assert environment["machine"] and environment["cpu"]
    assert set(environment["cpu_flags"]) <= {line for line in open("/proc/cpuinfo").read().split()}
    assert environment["torch_cpu_capability"] == "AVX2"  # pgsim's pin (pgsim/arithmetic.py)
    assert environment["blas_core"] == "Haswell" and "openblas" in environment["blas"]
    assert environment["versions"]["numpy"] == np.__version__
    assert environment["versions"]["torch"].split("+")[0] in __import__("torch").__version__


def test_every_committed_manifest_records_the_environment(tmp_path):
    spec = load_spec(write_spec(tmp_path, methods="[vanilla]", seeds="[0]", budgets="[512]"))
    cells, manifests = run_in_process(spec, tmp_path / "store")
    store = Store(str(tmp_path / "store"))
    assert {cell.kind for cell in cells} == {"train", "replay"}
    for cell in cells:
        assert store.read_manifest(cell.cell_id).numeric_env == numeric_environment()
    # one machine: nothing to say
    assert environment_mix(manifest.numeric_env for manifest in manifests.values()) is None


def test_the_mix_line_lists_each_environment_with_its_cell_count():
    assert environment_mix([HERE] * 3) is None
    assert environment_mix([None] * 2) is None  # an old store records none: nothing to compare
    line = environment_mix([HERE] * 3 + [THERE] + [None])
    assert line.startswith("the store mixes 3 numeric environments")
    assert f"{environment_label(HERE)} (3 cells); " in line and f"{environment_label(THERE)} (1 cells)" in line
    assert "not recorded (1 cells)" in line and "\n" not in line
    assert "Platinum 8480+ [avx2,fma,avx512f]" in environment_label(HERE) and "torch AVX2" in environment_label(HERE)


def two_environment_store(tmp_path) -> tuple[Store, list]:
    """A toy study recorded in a store and its ledger, each cell committed with a hand-written manifest: the
    train cells from one machine, the replays from another."""
    spec_path = write_spec(tmp_path, methods="[vanilla]", seeds="[0, 1]", budgets="[512]")
    spec = load_spec(spec_path)
    cells = expand_cells(spec)
    store = Store(str(tmp_path / "store"))
    store.record_study(spec.study, spec_path.read_text(), str(spec_path), cells)
    ledger = Ledger(sqlite_url(store.paths.ledger_path))
    ledger.ensure_cells(cells)
    results = []
    for cell in cells:
        manifest = Manifest(cell_id=cell.cell_id, kind=cell.kind, worker="w:1",
                            numeric_env=HERE if cell.kind == "train" else THERE)
        store.write_manifest(manifest)
        results.append(CellResult.done(cell.cell_id, manifest, 1))
    ledger.mark_finished(results)
    return store, cells


def test_pgsim_status_and_the_report_say_the_store_mixes_environments(tmp_path):
    from pgsim.analysis.report import build_report

    store, cells = two_environment_store(tmp_path)
    trains, replays = (sum(cell.kind == kind for cell in cells) for kind in ("train", "replay"))
    result = CliRunner().invoke(app, ["status", "--store", store.paths.root])
    assert result.exit_code == 0, result.output
    expected = f"{environment_label(HERE)} ({trains} cells)", f"{environment_label(THERE)} ({replays} cells)"
    lines = [line for line in result.stdout.splitlines() if "numeric environments" in line]
    assert len(lines) == 1 and "mixes 2 numeric environments" in lines[0]
    assert all(text in lines[0] for text in expected), lines
    header = build_report(store, "tiny").html.split("</table>", 1)[0]
    assert "<td>Numeric environments</td>" in header and "mixes 2 numeric environments" in header


def test_runs_whose_segments_span_environments_are_named():
    """Issue 33: a run resumed on another machine is listed (status, report), one whose segments share an
    environment is not, and a replay's manifest is no segment."""
    from types import SimpleNamespace

    from pgsim.arithmetic import mixed_runs, mixed_runs_text

    amd = {"cpu": "AMD EPYC", "cpu_flags": ["avx2"]}
    intel = {"cpu": "Intel Xeon", "cpu_flags": ["avx512f"]}

    def segment(run_id, env, kind="train"):
        return SimpleNamespace(kind=kind, run_id=run_id, numeric_env=env)

    manifests = [segment("a", amd), segment("a", intel), segment("a", intel), segment("b", amd), segment("b", amd),
                 segment("c", None), segment("c", amd), segment("b", intel, kind="replay")]
    mixed = mixed_runs(manifests)
    assert set(mixed) == {"a", "c"}
    assert sorted(mixed["a"].values()) == [1, 2] and "not recorded" in mixed["c"]
    text = mixed_runs_text(mixed)
    assert text is not None and text.startswith("2 training runs have segments computed in more than one")
    assert text.endswith(": a; c")  # named by id without names
    named = mixed_runs_text(mixed, {"a": ("PushCube-v1 pg", 3), "c": ("PushCube-v1 pg", 1)})
    assert named is not None and named.endswith(": PushCube-v1 pg seeds 1, 3")
    assert mixed_runs_text(mixed_runs(manifests[3:5])) is None
