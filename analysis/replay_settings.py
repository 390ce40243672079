"""Which replay settings (`replay.policy`, `replay.horizon`) a study's tables were computed under, from its stored
spec: the report's header names them, since sampled actions or episodes stopped at their first success change
every success rate it shows (docs/spec.md, "Replay settings"); and whether its cells were computed in more than one
numeric environment (docs/spec.md, "Numeric environment")."""

from __future__ import annotations

from pgsim.schema.spec import ReplayConfig
from pgsim.store.files import Store

POLICY_TEXT = {"mean": "mean (the policy's deterministic mean action)",
               "sample": "sample (actions drawn from the policy, noise seeded by each episode's seed)"}
HORIZON_TEXT = {"full": "full (every episode runs the whole horizon)",
                "until_success": "until_success (each episode ends at its first success)"}


def replay_settings(store: Store, study: str) -> tuple[str, str] | None:
    """(policy, horizon) of the study's stored spec (the defaults where it leaves them out); None without a
    readable stored spec."""
    data = store.study_spec_data(study)
    if data is None:
        return None
    stored = data.get("replay")
    replay = stored if isinstance(stored, dict) else {}
    defaults = ReplayConfig.model_fields
    return (str(replay.get("policy", defaults["policy"].default)),
            str(replay.get("horizon", defaults["horizon"].default)))


def replay_settings_text(store: Store, study: str | None) -> str:
    """The report header's line: every table and figure of the study used these replay settings."""
    settings = None if study is None else replay_settings(store, study)
    if settings is None:
        return "unknown (no stored spec for this study)"
    policy, horizon = settings
    return (f"policy {POLICY_TEXT.get(policy, policy)}; horizon {HORIZON_TEXT.get(horizon, horizon)}; "
            "every table and figure")


def study_environment_mix(store: Store, study: str | None) -> str | None:
    """pgsim.arithmetic.environment_mix over the committed manifests of the study's cells: the report's line
    when they were computed in more than one numeric environment."""
    from pgsim.arithmetic import environment_mix

    if study is None:
        return None
    manifests = (store.read_manifest(cell_id) for cell_id in store.study_cells(study))
    return environment_mix(manifest.numeric_env for manifest in manifests if manifest is not None)


def study_mixed_runs(store: Store, study: str | None) -> str | None:
    """pgsim.arithmetic.mixed_runs_text over the study's committed train cells: the report's line naming the runs
    whose segments were computed in more than one numeric environment."""
    from pgsim.analysis.settings import run_settings
    from pgsim.arithmetic import mixed_runs, mixed_runs_text

    if study is None:
        return None
    manifests = (store.read_manifest(cell_id) for cell_id, kind in store.study_cells(study).items() if kind == "train")
    mixed = mixed_runs(manifest for manifest in manifests if manifest is not None)
    return mixed_runs_text(mixed, run_settings(store).names) if mixed else None
