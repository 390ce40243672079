"""The shared cell pool on the paper's five studies: distinct env steps (and cells) of the five together over the
sum over the five run separately (goal <= 0.65), side by side per study: what each adds after the ones before it.
Pure arithmetic over the expanded cells (no store, nothing runs)."""

from __future__ import annotations

from pathlib import Path

from pgsim.orchestrator.estimate import estimate_studies
from pgsim.schema.spec import load_spec

DAGS = Path(__file__).resolve().parents[1] / "dags"
STUDIES = ("paper-131k", "budget-262k", "selection-65k", "energy-sweep", "dr-tuning")
GOAL = 0.65


def main() -> None:
    result = estimate_studies([load_spec(DAGS / f"{name}.yaml") for name in STUDIES], committed=set())
    print(f"{'study':<15}{'env steps alone':>18}{'cells alone':>13}{'cells new after the ones above':>33}")
    for study in result.studies:
        print(f"{study.study:<15}{study.cost.train_steps:>18,}{study.cost.total:>13,}{study.new:>33,}")
    distinct, summed = result.distinct, result.separately
    hours_saved = (summed.core_seconds - distinct.core_seconds) / 3600
    print(f"env steps: distinct {distinct.train_steps:,} / summed {summed.train_steps:,} = {result.steps_ratio:.3f} "
          f"(goal <= {GOAL}: {'met' if result.steps_ratio <= GOAL else 'NOT met'})")
    print(f"cells: distinct {distinct.total:,} / summed {summed.total:,} = {result.cells_ratio:.3f} "
          f"(goal <= {GOAL}: {'met' if result.cells_ratio <= GOAL else 'NOT met'})")
    print(f"core-hours at the default rates (pgsim plan's): distinct {distinct.core_seconds / 3600:,.1f} vs summed "
          f"{summed.core_seconds / 3600:,.1f}, {hours_saved:,.1f} core-hours not spent")


if __name__ == "__main__":
    main()
