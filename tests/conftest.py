"""Shared fixtures: one real Ray local cluster per session, tiny real studies, awkward store paths."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pgsim  # noqa: F401 - first: it pins numpy's and torch's CPU kernels before they load (pgsim/arithmetic.py)

# isort: split

import image_build
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from pgsim.schema.tables import TIMING_COLUMNS, digest_columns

# Server fixtures that live in their own modules (each also usable as a plain context manager by benchmarks).
pytest_plugins: list[str] = ["pg_server", "ray_nodes", "s3_server"]

TINY_SPEC = """\
study: {study}
tasks: [PointMass1D-v0]
methods: {methods}
seeds: {seeds}
budgets: {budgets}
replay:
  families: [nominal, action_shift]
  episodes: 4
ppo:
  num_envs: 8
  num_steps: 32
  update_epochs: 2
  checkpoint_every: 512
"""


def tiny_spec(study: str = "tiny", **fields) -> str:
    """The tiny toy study as YAML text, with `fields` over TINY_SPEC's: top-level fields replace, `replay:` and
    `ppo:` mappings merge key by key (so a module states only what its test needs differently)."""
    base = yaml.safe_load(TINY_SPEC.format(study=study, methods="[vanilla, pg]", seeds="[0, 1]",
                                           budgets="[512, 1024]"))
    for key, value in fields.items():
        base[key] = {**base[key], **value} if key in ("replay", "ppo") else value
    return yaml.safe_dump(base, sort_keys=False)


def write_spec(folder: Path, study: str = "tiny", methods: str = "[vanilla, pg]", seeds: str = "[0, 1]",
               budgets: str = "[512, 1024]", extra: str = "") -> Path:
    path = folder / f"{study}.yaml"
    path.write_text(TINY_SPEC.format(study=study, methods=methods, seeds=seeds, budgets=budgets)
                    + textwrap.dedent(extra))
    return path


def read_part(source) -> pa.Table:
    """One Parquet part (a path or a file object), read on the calling thread. pyarrow's I/O pool threads keep the
    network namespace they were started in: a pool started while a test runs inside tests/ray_nodes.py's
    loopback namespace would make every later S3 request of this process fail with "could not connect"."""
    return pq.read_table(source, partitioning=None, use_threads=False, pre_buffer=False)


def rows_without_timing(parts, table: str, *, as_recorded: bool = False) -> list[tuple]:
    """The rows of Parquet parts of `table`, timing columns dropped, sorted: for exact comparisons of runs.
    `as_recorded`: the columns of a recorded digest only (schema.tables.digest_columns: no column added since)."""
    rows = []
    for data in parts:
        keep = (digest_columns(table, data.column_names) if as_recorded
                else [name for name in data.column_names if name not in TIMING_COLUMNS[table]])
        rows.extend(tuple(sorted(row.items())) for row in data.select(keep).to_pylist())
    return sorted(rows, key=repr)


def result_rows(store_root: str | Path, table: str) -> list[tuple]:
    """Every row of a table in a local store, timing columns dropped, sorted."""
    return rows_without_timing((read_part(file) for file in sorted(Path(store_root, table).rglob("*.parquet"))),
                               table)


def run_in_process(spec, store_root) -> tuple[list, dict[str, dict]]:
    """Every cell of a resolved spec, run in this process in plan order (each replay after its train cell):
    returns the cells and their manifests by cell id."""
    from pgsim.schema.cells import expand_cells
    from pgsim.workers.run import run_cell

    cells, manifests = expand_cells(spec), {}
    for cell in cells:
        manifests[cell.cell_id] = run_cell(cell.payload(), str(store_root), {d: manifests[d] for d in cell.deps})
    return cells, manifests


# A test that uses one of these fixtures needs what the marker names, whatever its module says.
FIXTURE_MARKS = {"ray_cluster": "cluster", "ray_nodes_cluster": "cluster",
                 "postgres_server": "server", "s3_server": "server"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        for fixture in set(item.fixturenames) & set(FIXTURE_MARKS):
            item.add_marker(FIXTURE_MARKS[fixture])


@pytest.hookimpl(trylast=True)  # after -m and -k have deselected
def pytest_collection_finish(session):
    # The image build (minutes on a fresh machine, mostly unpacking wheels and writing layers) starts now, niced,
    # beside the rest of the suite, and the container tests run last: tests/image_build.py.
    config, items = session.config, session.items
    container_tests = [item for item in items if item.get_closest_marker("container")]
    if container_tests and not config.option.collectonly:
        items[:] = [item for item in items if not item.get_closest_marker("container")] + container_tests
        image_build.start(config)


def pytest_unconfigure(config):
    image_build.stop(config)


@pytest.fixture(scope="session")
def ray_cluster():
    import ray

    from pgsim.orchestrator.executors import start_local_ray

    start_local_ray(num_cpus=2)  # the same private loopback-only cluster `pgsim run` starts
    yield ray
    ray.shutdown()


@pytest.fixture
def awkward_dir(tmp_path: Path) -> Path:
    """A directory whose name has spaces and both kinds of quotes."""
    folder = tmp_path / "my store's \"results\" dir"
    folder.mkdir()
    return folder
