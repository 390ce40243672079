"""`pgsim validate / run / resume / status / prune` and the cluster commands `submit / jobs / logs`."""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import typer
from rich.table import Table
from rich.text import Text

from pgsim.analysis.settings import run_settings
from pgsim.arithmetic import environment_mix, mixed_runs, mixed_runs_text
from pgsim.orchestrator.cli_common import (
    ADDRESS_HELP,
    DASHBOARD_HELP,
    LEDGER_HELP,
    RESOURCE_HELP,
    STORE_HELP,
    app,
    console,
    default_spec_path,
    errors,
    fail,
    load,
    load_source,
    note_semantics,
    open_ledger,
    open_store,
    resume_command,
)
from pgsim.orchestrator.ledger import Ledger
from pgsim.orchestrator.progress import maybe_progress
from pgsim.orchestrator.service import Study, prune_store, recorded_spec, recorded_study, run_study
from pgsim.schema.cells import count_by_kind, expand_cells
from pgsim.store.files import Store


@contextmanager
def stopped_by_sigterm() -> Iterator[None]:
    """SIGTERM (`kill`, a batch scheduler's or a container's stop) stops a run as Ctrl-C does: KeyboardInterrupt
    in the main thread, so the driver releases its leases and shuts down the Ray cluster it started, and what was
    committed stays. The previous handler is put back after."""
    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def execute(study: Study, store: Store, ledger: Ledger, executor: str, address: str | None, num_cpus: int,
            show_progress: bool) -> None:
    """Run a study's cells (service.run_study) with a progress bar; print what ran; exit 1 when a cell failed,
    130 when it was stopped (Ctrl-C or SIGTERM), saying how to go on."""
    try:
        with stopped_by_sigterm(), maybe_progress(study.name, len(study.cells), show_progress,
                                                  console) as on_progress:
            summary = run_study(study, store, ledger, executor=executor, address=address, num_cpus=num_cpus,
                                on_progress=on_progress)
    except KeyboardInterrupt:
        errors.print(f"stopped: the cells committed so far stay in {store.paths.root}; the ones under way run again "
                     f"with `{resume_command(store, study.name)}`", markup=False, highlight=False)
        raise typer.Exit(130) from None
    others = f", {summary.by_others} finished by another driver" if summary.by_others else ""
    console.print(f"{study.name}: {summary.total} cells — {summary.skipped} already done, {summary.adopted} "
                  f"recovered from the store, {summary.done} ran{others}, {len(summary.failed)} failed, "
                  f"{summary.blocked} blocked by a failure ({summary.wall_s:.1f} s)", highlight=False)
    for failure in summary.failed[:10]:
        last = (failure["error"] or "").strip().splitlines()[-1:] or [""]
        console.print(f"  failed {failure['kind']} {failure['cell_id']}: {last[0]}", highlight=False, markup=False)
    console.print(f"store: {store.paths.root}", highlight=False)
    if not summary.ok:
        console.print("run `pgsim status --store ...` for the errors and `pgsim resume --store ...` to retry them")
        raise typer.Exit(1)


@app.command()
def validate(spec: Path = typer.Argument(None, help="Study spec (YAML); the packaged toy study if omitted.")
             ) -> None:
    """Check a spec and print its cell counts by kind; nothing runs."""
    spec_path = spec or default_spec_path()
    study = load(spec_path)
    cells = expand_cells(study)
    counts = count_by_kind(cells)
    detail = ", ".join(f"{count} {kind}" for kind, count in counts.items())
    console.print(f"{spec_path}: study {study.study!r} is valid: {len(cells)} cells ({detail})", highlight=False)


@app.command()
def run(spec: Path = typer.Argument(None, help="Study spec (YAML); the packaged toy study if omitted."),
        store: str = typer.Option(..., "--store", help=STORE_HELP),
        ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
        address: str | None = typer.Option(None, "--address", help=ADDRESS_HELP),
        num_cpus: int = typer.Option(2, "--num-cpus", help="CPUs of the local Ray cluster."),
        executor: str = typer.Option("ray", "--executor", help="ray, or inprocess to debug cells one by one."),
        resource: list[str] = typer.Option([], "--resource", help=RESOURCE_HELP),
        progress: bool = typer.Option(True, "--progress/--no-progress")) -> None:
    """Run every cell of SPEC that the store does not have yet."""
    study = load_source(spec or default_spec_path(), resource)
    the_store = open_store(store)
    execute(study, the_store, open_ledger(the_store, ledger), executor, address, num_cpus, progress)


@app.command()
def resume(store: str = typer.Option(..., "--store", help=STORE_HELP),
           ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
           study: str | None = typer.Option(None, "--study", help="Study to resume (default: the store's only "
                                               "study)."),
           address: str | None = typer.Option(None, "--address", help=ADDRESS_HELP),
           num_cpus: int = typer.Option(2, "--num-cpus"),
           executor: str = typer.Option("ray", "--executor"),
           resource: list[str] = typer.Option([], "--resource", help=RESOURCE_HELP),
           progress: bool = typer.Option(True, "--progress/--no-progress")) -> None:
    """Rerun the failed and missing cells of the spec this store recorded."""
    the_store = open_store(store, must_exist=True, writable=True)
    the_ledger = open_ledger(the_store, ledger, must_exist=True)
    name = recorded_study(the_store, study)
    note_semantics(the_store, name)
    execute(recorded_spec(the_store, the_ledger, name, resource), the_store, the_ledger, executor, address,
            num_cpus, progress)


@app.command()
def status(store: str = typer.Option(..., "--store", help=STORE_HELP),
           ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
           study: str | None = typer.Option(None, "--study", help="Study to show (default: the store's only "
                                               "study).")) -> None:
    """Counts by state of the study's cells, and each failed cell with its error.

    running: a driver holds the cell under a live lease; stopped: marked running, but no live lease holds it (its
    driver was stopped or killed: `pgsim resume` runs it again); missing: not in the ledger yet."""
    the_store = open_store(store, must_exist=True)
    the_ledger = open_ledger(the_store, ledger, must_exist=True)
    name = recorded_study(the_store, study)
    note_semantics(the_store, name)
    cell_ids = the_store.study_cells(name)  # the study's expanded cells, recorded before any of them ran
    rows = the_ledger.rows(cell_ids)
    leased = the_ledger.leased()
    counts = {state: 0 for state in ("done", "failed", "running", "stopped", "pending")}
    for row in rows:
        state = "stopped" if row["status"] == "running" and row["cell_id"] not in leased else row["status"]
        counts[state] = counts.get(state, 0) + 1
    counts["missing"] = len(cell_ids) - len(rows)
    table = Table(title=f"study {name} ({len(cell_ids)} cells)")
    for state in counts:
        table.add_column(state, justify="right")
    table.add_row(*(str(count) for count in counts.values()))
    console.print(table)
    if counts["stopped"]:
        console.print(f"{counts['stopped']} cells were running when their driver stopped (no live lease holds them): "
                      f"`{resume_command(the_store, name)}` runs them again", highlight=False, markup=False)
    for row in rows:
        if row["status"] == "failed":
            console.print(f"[red]failed[/red] {row['kind']} {row['cell_id']} (attempts {row['attempts']}, "
                          f"worker {row['worker']}):", highlight=False)
            console.print("    " + (row["error"] or "").strip().replace("\n", "\n    "), highlight=False, markup=False)
    done = [row["cell_id"] for row in rows if row["status"] == "done" and row["kind"] == "train"]
    noted = {cell_id: manifest.notes for cell_id, manifest in the_ledger.manifests(done).items() if manifest.notes}
    # cells computed on machines whose arithmetic differs: their numbers are not one draw (docs/spec.md, "Numeric
    # environment")
    done_ids = (row["cell_id"] for row in rows if row["status"] == "done")
    manifests = the_ledger.manifests(done_ids)
    mix = environment_mix(manifest.numeric_env for manifest in manifests.values())
    if mix:
        console.print(Text.assemble(("note", "yellow"), " ", mix), highlight=False, soft_wrap=True)  # no markup
    if (mixed := mixed_runs(manifests.values())) and (text := mixed_runs_text(mixed, run_settings(the_store).names)):
        console.print(Text.assemble(("note", "yellow"), " ", text), highlight=False, soft_wrap=True)
    for cell_id, notes in sorted(noted.items()):  # e.g. a resume state that was corrupt and what was retrained
        console.print(f"[yellow]note[/yellow] train {cell_id}:", highlight=False)
        for note in notes:
            console.print(f"    {note}", highlight=False, markup=False)


@app.command()
def prune(store: str = typer.Option(..., "--store", help=STORE_HELP),
          ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
          dry_run: bool = typer.Option(False, "--dry-run", help="Say what would be removed; remove nothing."),
          checkpoints: bool = typer.Option(False, "--checkpoints", help="Also remove the checkpoints no committed "
                                           "replay loaded (a run's intermediate budgets)."),
          study: list[str] = typer.Option([], "--study", help="Prune only this recorded study's train cells "
                                          "(repeat for more); every cell of the store if omitted.")) -> None:
    """Remove the resume states of the store's committed train cells, for a store to publish or commit.

    Checkpoints, rows, manifests and the ledger stay, so every reading command reads the same numbers. A later
    budget of a pruned run retrains it from step 0 (the same bytes on the same arithmetic); what a recorded study
    that is not whole still continues from (or, with --checkpoints, loads) is kept, so a study stopped mid-way goes
    on without retraining. A run holding live leases is refused. With --checkpoints,
    only the checkpoints replays loaded stay; a replay added later retrains its checkpoint first, checked against
    the digest its train cell committed. With --study, only the named studies' train cells are pruned (a store
    pruned a few studies at a time, or one keeping the resume states of a study it will extend).
    """
    pruned = prune_store(store, ledger, dry_run=dry_run, checkpoints=checkpoints, studies=tuple(study))
    verb = "would remove" if dry_run else "removed"
    absent = f"; {pruned.absent} already absent" if pruned.absent else ""
    if checkpoints:
        kept = (f" and {pruned.checkpoints} checkpoints no replay loaded ({pruned.checkpoint_bytes / 1e6:.1f} MB); "
                "the loaded checkpoints, rows and manifests are kept, and a later segment or replay of these runs "
                "retrains first")
    else:
        kept = "; checkpoints, rows and manifests are kept, and a later segment of these runs retrains from step 0"
    of = f" of study {', '.join(pruned.studies)}" if pruned.studies else ""
    console.print(f"{pruned.root}: {verb} {pruned.states} resume states ({pruned.bytes / 1e6:.1f} MB) of "
                  f"{pruned.train_cells} train cells{of}{absent}{kept}", highlight=False)
    if pruned.kept_states or pruned.kept_checkpoints:
        also = f" and {pruned.kept_checkpoints} checkpoints" if checkpoints else ""
        console.print(f"kept {pruned.kept_states} resume states{also} that the store's unfinished studies still "
                      "continue from or load", highlight=False)
    for name in pruned.unexpanded:
        console.print(f"[yellow]note[/yellow] study {name}: its recorded spec does not expand with this pgsim, so "
                      "nothing it may still need was kept for it", highlight=False)


@app.command()
def submit(spec: Path = typer.Argument(None, help="Study spec (YAML); the packaged toy study if omitted."),
           address: str = typer.Option(..., "--address", help=DASHBOARD_HELP),
           store: str = typer.Option(..., "--store", help="Store every node reaches, e.g. s3://bucket/prefix."),
           ledger: str | None = typer.Option(None, "--ledger", help=LEDGER_HELP),
           resource: list[str] = typer.Option([], "--resource", help=RESOURCE_HELP)) -> None:
    """Submit the study's driver to a Ray cluster as a Ray Job; prints the job id. Resubmitting is idempotent:
    the job skips what the store already has."""
    from pgsim.orchestrator.jobs import submit_study

    spec_path = spec or default_spec_path()
    study = load(spec_path, resource)
    job = submit_study(address, study.study, spec_path.read_text(), store, ledger, resource)
    console.print(f"submitted {study.study} as Ray job {job.job_id}", highlight=False)
    console.print(f"  follow it:  pgsim logs {job.job_id} --address {address} --follow", highlight=False)
    console.print(f"  all jobs:   pgsim jobs --address {address}", highlight=False)
    console.print(f"  its cells:  pgsim status --store {store}" + (f" --ledger {ledger}" if ledger else ""),
                  highlight=False, markup=False)


@app.command()
def jobs(address: str = typer.Option(..., "--address", help=DASHBOARD_HELP),
         output_format: str = typer.Option("table", "--format", help="table or json")) -> None:
    """The cluster's Ray Jobs, newest first: id, status, study, start, end."""
    import time as clock

    from pgsim.orchestrator.jobs import list_jobs

    if output_format not in {"table", "json"}:
        fail(f"--format {output_format!r}: expected table or json")
    rows = list_jobs(address)
    if output_format == "json":
        sys.stdout.write(json.dumps(rows) + "\n")
        return
    table = Table(title=f"Ray jobs at {address}")
    longest = max((len(row["job_id"]) for row in rows), default=3)
    table.add_column("job", no_wrap=True, min_width=longest)  # ids are copied into `pgsim logs`: never cut
    for column in ("status", "study", "started", "ended"):
        table.add_column(column, overflow="fold")

    def when(epoch: float | None) -> str:
        return clock.strftime("%Y-%m-%d %H:%M:%S", clock.localtime(epoch)) if epoch else ""

    for row in rows:
        table.add_row(row["job_id"], row["status"], row["study"], when(row["start"]), when(row["end"]))
    console.print(table)


@app.command()
def logs(job_id: str = typer.Argument(..., help="The job id `pgsim submit` printed."),
         address: str = typer.Option(..., "--address", help=DASHBOARD_HELP),
         follow: bool = typer.Option(False, "--follow", "-f", help="Keep printing until the job ends.")) -> None:
    """A Ray Job's driver output; exit 0 if it succeeded or is still running, 1 if it failed or was stopped."""
    from pgsim.orchestrator.jobs import job_logs

    def write(text: str) -> None:
        sys.stdout.write(text)
        sys.stdout.flush()

    final = job_logs(address, job_id, follow, write)
    if final in ("FAILED", "STOPPED"):
        errors.print(f"job {job_id}: {final}", highlight=False, markup=False)
        raise typer.Exit(1)
