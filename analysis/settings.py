"""The settings a store's training runs differ in: what `pgsim claims` answers a claim under, one setting at a time.

A run's identity (schema/cells.py) is its task, method, seed and every PPO and env setting. Two runs of one task,
method and seed that differ elsewhere (the controller, a PPO preset, the cost scale) are the same experiment under
another of the choices the paper leaves open. `run_settings` expands every study the store records and finds, per
(task, method name), the identity fields whose values differ between its runs: those fields are the store's
setting axes, and each run's setting is its value on each axis (`controller pd_ee_delta_pos`). A store whose runs
differ only in task, method and seed has one setting, the empty one. A study that replays at other replay settings
(`replay.horizon: until_success`, `replay.policy: sample`) gives its success rates another meaning, so its replays
are a setting of their own too (`RunSettings.replays`), whatever runs they replay.

Nothing here reads rows: the identities come from the recorded specs alone (expanding the paper's seven studies
takes ~0.2 s). A run no recorded spec expands to (rows written by hand, a spec that no longer validates) is in the
empty setting, and the spec is named in `unexpanded`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pgsim.errors import SpecError
from pgsim.store.files import Store

AXIS_NAMES = {"env.control_mode": "controller", "method.cost_scale": "cost scale", "ppo.preset": "PPO",
              "method.visual.encoder": "encoder"}
"""identity paths as a reader says them; any other axis is named by its path (`ppo.gamma`)"""
IGNORED = ("budget", "seed", "kind")
"""identity fields that are not settings: a budget is a point along one run, a seed is the paired unit"""


@dataclass(frozen=True, order=True)
class Setting:
    """One point of the store's setting axes: ((axis path, value as JSON), ...) in axis order."""
    values: tuple[tuple[str, str], ...] = ()

    @property
    def label(self) -> str:
        """`controller pd_ee_delta_pos`, `controller pd_joint_delta_pos, ppo.gamma 0.9`; '' for the only one."""
        return ", ".join(f"{AXIS_NAMES.get(path, path)} {_plain(value)}" for path, value in self.values)

    def to_dict(self) -> dict[str, Any]:
        return {AXIS_NAMES.get(path, path): json.loads(value) for path, value in self.values}


DEFAULT = Setting()


def _plain(value: str) -> str:
    decoded = json.loads(value)
    return "default" if decoded is None else decoded if isinstance(decoded, str) else value


@dataclass(frozen=True)
class RunSettings:
    """run_id -> Setting of every run the store's recorded specs expand to, and each run's visual encoder."""
    settings: Mapping[str, Setting] = field(default_factory=dict)
    encoders: Mapping[str, str] = field(default_factory=dict)
    """run_id -> the encoder of a visual method's reward term (clip_reward), for the claims' encoder rule"""
    axes: tuple[str, ...] = ()
    unexpanded: tuple[str, ...] = ()
    """recorded studies whose spec no longer validates (their runs are in the empty setting)"""
    names: Mapping[str, tuple[str, int]] = field(default_factory=dict)
    """run_id -> ('TASK METHOD', seed): how a reader names a run (`pgsim status`, the report)"""
    replays: Mapping[str, str] = field(default_factory=dict)
    """study -> its replay settings where they are not the defaults (`replay horizon until_success`): a success
    rate replayed so means something else, so its studies' replays are evidence of a setting of their own"""

    def of(self, run_id: str | None) -> Setting:
        return self.settings.get(run_id or "", DEFAULT)

    def replay_groups(self, studies: Iterable[str]) -> dict[str, list[str] | None]:
        """Replay-settings label -> the studies whose replays it is ('' the defaults); {'': None} (no study
        filter) when every study replays at the defaults."""
        groups: dict[str, list[str]] = {}
        for study in sorted(studies):
            groups.setdefault(self.replays.get(study, ""), []).append(study)
        if set(groups) <= {""}:
            return {"": None}
        return dict(sorted(groups.items()))


def _flat(value: Any, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for key, item in value.items():
        if isinstance(item, dict) and item:
            out.update(_flat(item, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = json.dumps(item, sort_keys=True)
    return out


def settings_of(identities: Iterable[tuple[str, dict[str, Any]]]) -> RunSettings:
    """RunSettings of (run_id, a train cell's identity) pairs: the axes are the fields whose values differ between
    runs of one task and method name."""
    runs: dict[str, dict[str, str]] = {}
    groups: dict[tuple[str, str], list[str]] = {}
    encoders: dict[str, str] = {}
    for run_id, identity in identities:
        if run_id in runs:
            continue
        runs[run_id] = _flat({key: value for key, value in identity.items() if key not in IGNORED})
        method = identity.get("method") or {}
        groups.setdefault((str(identity.get("task")), str(method.get("name"))), []).append(run_id)
        visual = method.get("visual")
        if isinstance(visual, dict) and visual.get("encoder"):
            encoders[run_id] = str(visual["encoder"])
    axes: set[str] = set()
    for members in groups.values():
        paths = set().union(*(runs[run_id] for run_id in members))
        axes.update(path for path in paths if len({runs[run_id].get(path) for run_id in members}) > 1)
    ordered = tuple(sorted(axes, key=lambda path: (path not in AXIS_NAMES, path)))
    settings = {run_id: Setting(tuple((path, flat.get(path, "null")) for path in ordered))
                for run_id, flat in runs.items()}
    return RunSettings(settings, encoders, ordered)


def run_settings(store: Store) -> RunSettings:
    """The settings of every run the store's recorded studies expand to (see the module docstring)."""
    from pgsim.schema.cells import expand_cells
    from pgsim.schema.spec import parse_spec_text

    identities: list[tuple[str, dict[str, Any]]] = []
    unexpanded = []
    replays = {}
    for name in store.studies():
        recorded = store.study_spec(name)
        if recorded is None:
            continue
        try:
            spec = parse_spec_text(*recorded)
        except SpecError:
            unexpanded.append(name)
            continue
        identities.extend((cell.run_id, cell.identity) for cell in expand_cells(spec)
                          if cell.kind == "train" and cell.run_id)
        extras = spec.replay.identity_extras()
        if extras.get("policy") or extras.get("horizon"):
            replays[name] = ", ".join(f"replay {key} {extras[key]}" for key in ("policy", "horizon") if key in extras)
    found = settings_of(identities)
    names = {run_id: (f"{identity['task']} {identity['method']['name']}", int(identity["seed"]))
             for run_id, identity in identities}
    return RunSettings(found.settings, found.encoders, found.axes, tuple(unexpanded), names, replays)
