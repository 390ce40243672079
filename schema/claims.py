"""A claims file: the sentences of a paper's results as checks a store either supports or not (`pgsim claims`).

    claims:
      - id: energy-beats-pg-pushcube          # unique, [a-z0-9-]
        text: Squared energy beats the PG action norm on PushCube shifted success
        where: Tables I and X                 # where in the paper the claim comes from
        paper: "+37.6 [+5.2, +68.6]"          # the paper's own figure for it, shown beside pgsim's
        metric: shift_avg                     # METRICS below, or family:<replay family>
        relation: greater                     # RELATIONS below
        tasks: [PushCube-v1]
        a: energy                             # the claim's subject: a method, or a list of them
        b: pg                                 # what it is compared with (or `value:` a number)
        budget: 131072                        # optional: default each task's largest budget with the evidence
        success: success_once                 # or stable_success (the goal held over the final 5 steps)
        evidence: ci                          # ci: the paired-seed CI decides; central: the mean delta does
        needs: dags/paper-131k.yaml           # the study that supplies the evidence, named when it is missing
        floor: 5                              # optional: below it (%) for every compared method, untestable
        encoder: clip                         # optional: the visual encoder the sentence is about
    floor: 5                                  # the file's floor for claims that set none (default 5%)

A claim names the conditions of its evidence (tasks, methods, budget, metric, families, encoder), never a study:
`pgsim claims` answers it on whichever cells of the store meet them, under each setting the store's runs differ in.

Validated before any query: every problem is one line naming the file, the claim and the field (SpecError).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pgsim.errors import SpecError
from pgsim.schema.base import read_source, yaml_document
from pgsim.schema.registry import CUSTOM_METHODS, ENCODERS, FAMILIES, METHODS, VISUAL_METHODS, task_info

METRICS = {
    "source": "nominal success (the source draws)",
    "shift_avg": "shifted success: the mean over the action_shift variants",
    "worst_shift": "worst-shift success: the lowest action_shift variant",
    "stable": "stable-final-state successes over every replay family (all_zero)",
    "strict": "each of `families`' rate, mean over seeds (wins; default the six strict families)",
    "audit_auc": "the visual scorer's exploit AUC (Table XX); `a` names encoders",
    "selector_regret": "checkpoint-selection regret per strict target (Table XVIII); `a`, `b` name selectors",
}
FAMILY_METRIC = "family:"
RELATIONS = {
    "greater": "a beats b (or `value`): the paired-seed CI of a - b above 0 holds, below 0 fails, else undecided",
    "at_least": "a is at least `value`: the CI's low end at or above it holds, its high end below it fails",
    "not_greater": "a does not beat b: holds unless the paired CI of a - b is above 0",
    "best": "a has the highest central value among a and b, per task",
    "wins": "metric strict: a wins at least `k` of `families` per task, a family won when a's mean is above "
            "every one of b's (Tables III, IX); metric selector_regret: a's regret is below b's in at least `k` of "
            "the strict targets over the tasks (Table XVIII)",
    "all_zero": "the metric is zero for every method of a (default: every method present) on every task",
    "same_top": "the top method among a by the metric is the same at both `budgets`, per task",
    "rank_agreement": "the Spearman rank correlation over the methods of a between the metric and `against` is at "
                      "least `value`, per task (Table XVI)",
    "oracle_pick": "the method of a with the top metric is also the top on each metric of `against` (regret 0, "
                   "within the tie tolerance), per task (Table XVII)",
    "rank_changes": "the rank among b of a's variants (e.g. one cost at several coefficients) is not the same for "
                    "every variant, per task (Table VIII)",
}
SELECTORS = ("source", "combined", "visual")  # analysis/selection.py SELECTORS (a test keeps them equal)
EVIDENCE = ("ci", "central")
SUCCESS = ("success_once", "stable_success")
FIELDS = ("id", "text", "where", "paper", "metric", "relation", "tasks", "a", "b", "value", "budget", "budgets",
          "families", "k", "success", "evidence", "needs", "floor", "encoder", "against")
DEFAULT_FLOOR = 5.0
"""percent: a comparison whose every method sits below it did not learn the task there (untestable)"""
RANKED = ("source", "shift_avg", "worst_shift")


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    where: str
    relation: str
    metric: str
    tasks: tuple[str, ...]
    a: tuple[str, ...]
    b: tuple[str, ...] = ()
    value: float | None = None
    budget: int | None = None
    budgets: tuple[int, ...] = ()
    families: tuple[str, ...] = ()
    k: int | None = None
    success: str = "success_once"
    evidence: str = "ci"
    paper: str | None = None
    needs: str | None = None
    floor: float = DEFAULT_FLOOR
    encoder: str | None = None
    """the encoder the sentence is about (the paper's CLIP): evidence from another is answered as a stand-in"""
    against: tuple[str, ...] = ()
    """rank_agreement, oracle_pick: the metric(s) the claim's metric is ranked against"""

    @property
    def family(self) -> str | None:
        return self.metric[len(FAMILY_METRIC):] if self.metric.startswith(FAMILY_METRIC) else None

    def to_dict(self) -> dict[str, Any]:
        return {name: (list(value) if isinstance(value, tuple) else value)
                for name in FIELDS if (value := getattr(self, name)) not in (None, ())}


@dataclass(frozen=True)
class ClaimsFile:
    source: str
    claims: tuple[Claim, ...]
    floor: float = DEFAULT_FLOOR

    @property
    def label(self) -> str:
        """The file as output names it: a packaged file by its name in the repository (claims/paper.yaml), so
        output does not carry the path of the machine that made it; any other as given."""
        path = Path(self.source)
        try:
            if path.resolve() == packaged_claims(path.name).resolve():
                return f"claims/{path.name}"
        except (OSError, ValueError, ModuleNotFoundError):
            pass
        return self.source


def known_method(name: str) -> bool:
    """A method name the registry knows, or a spec's named variant of one (`energy@0.1`, `dr(0.9-1.1)`): its base
    name before the first '@', '(' or ':' is a registry method."""
    base = re.split(r"[@(:]", name, maxsplit=1)[0]
    return base in METHODS or base in VISUAL_METHODS or base in CUSTOM_METHODS or name in METHODS


class _Problems:
    def __init__(self, source: str):
        self.source, self.lines = source, list[str]()

    def add(self, where: str, message: str) -> None:
        self.lines.append(f"{self.source}: {where}: {message}")


def _names(value: Any) -> tuple[str, ...] | None:
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list) and value and all(isinstance(item, str) for item in value):
        return tuple(value)
    return None


def _claim(raw: Any, index: int, seen: set[str], problems: _Problems, floor: float = DEFAULT_FLOOR) -> Claim | None:
    where = f"claims[{index}]"
    if not isinstance(raw, dict):
        problems.add(where, f"expected a mapping of claim fields, got {type(raw).__name__}")
        return None
    if isinstance(raw.get("id"), str):
        where = f"claims[{index}] ({raw['id']})"
    before = len(problems.lines)
    for key in raw:
        if key not in FIELDS:
            problems.add(f"{where}.{key}", f"unknown field; expected one of {', '.join(FIELDS)}")
    claim_id = raw.get("id")
    if not isinstance(claim_id, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*", claim_id):
        problems.add(f"{where}.id", "expected a name of lower-case letters, digits and '-'")
    elif claim_id in seen:
        problems.add(f"{where}.id", "used by an earlier claim; ids are unique")
    else:
        seen.add(claim_id)
    for key in ("text", "where"):
        if not isinstance(raw.get(key), str) or not raw[key].strip():
            problems.add(f"{where}.{key}", "required: a non-empty string")
    relation = raw.get("relation")
    if relation not in RELATIONS:
        problems.add(f"{where}.relation", f"{relation!r} is not a relation; expected one of {', '.join(RELATIONS)}")
    metric = raw.get("metric")
    if not isinstance(metric, str) or not (metric in METRICS or metric.startswith(FAMILY_METRIC)):
        problems.add(f"{where}.metric", f"{metric!r} is not a metric; expected one of {', '.join(METRICS)} or "
                                        f"{FAMILY_METRIC}<family> ({', '.join(FAMILIES)})")
    elif metric.startswith(FAMILY_METRIC) and metric[len(FAMILY_METRIC):] not in FAMILIES:
        problems.add(f"{where}.metric", f"unknown replay family {metric[len(FAMILY_METRIC):]!r}; expected one of "
                                        f"{', '.join(FAMILIES)}")
    tasks = _names(raw.get("tasks"))
    if tasks is None:
        problems.add(f"{where}.tasks", "required: a task name or a list of them")
    else:
        for task in tasks:
            if task != "pooled" and task_info(task) is None:
                problems.add(f"{where}.tasks", f"unknown task {task!r} (the registry's tasks, gym:ID or "
                                               "maniskill:ID; `pooled` for an audit over every task)")
    a, b = _names(raw.get("a")), () if raw.get("b") in (None, []) else _names(raw["b"])
    if a is None:
        problems.add(f"{where}.a", "required: a method (or encoder, or selector) name or a list of them")
    if b is None:
        problems.add(f"{where}.b", "expected a name or a list of them")
    kind = {"audit_auc": "encoder", "selector_regret": "selector"}.get(str(metric), "method")
    for field, names in (("a", a or ()), ("b", b or ())):
        for name in names:
            if kind == "encoder" and name not in ENCODERS:
                problems.add(f"{where}.{field}", f"unknown encoder {name!r}; expected one of {', '.join(ENCODERS)}")
            elif kind == "selector" and name not in SELECTORS:
                problems.add(f"{where}.{field}", f"unknown selector {name!r}; expected one of {', '.join(SELECTORS)}")
            elif kind == "method" and not known_method(name):
                problems.add(f"{where}.{field}", f"unknown method {name!r}; the registry's methods are "
                                                 f"{', '.join([*METHODS, *VISUAL_METHODS, *CUSTOM_METHODS])}")
    value = raw.get("value")
    if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
        problems.add(f"{where}.value", f"expected a number, got {value!r}")
    for key in ("budget", "k"):
        if raw.get(key) is not None and (isinstance(raw[key], bool) or not isinstance(raw[key], int)
                                         or raw[key] < (0 if key == "k" else 1)):
            problems.add(f"{where}.{key}", f"expected a {'non-negative' if key == 'k' else 'positive'} integer, got "
                                           f"{raw[key]!r}")
    budgets = raw.get("budgets", [])
    if not isinstance(budgets, list) or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0
                                                for x in budgets):
        problems.add(f"{where}.budgets", "expected a list of positive integers")
        budgets = []
    families = _names(raw.get("families")) if "families" in raw else ()
    if families is None:
        problems.add(f"{where}.families", "expected a family name or a list of them")
    for family in families or ():
        if family not in FAMILIES and family != "stable":
            problems.add(f"{where}.families", f"unknown replay family {family!r}; expected one of "
                                              f"{', '.join(FAMILIES)}")
    for key, allowed in (("success", SUCCESS), ("evidence", EVIDENCE)):
        if key in raw and raw[key] not in allowed:
            problems.add(f"{where}.{key}", f"{raw[key]!r}: expected {' or '.join(allowed)}")
    for key in ("paper", "needs"):
        if key in raw and not isinstance(raw[key], str | int | float):
            problems.add(f"{where}.{key}", "expected a string")
    if "floor" in raw and not _percent(raw["floor"]):
        problems.add(f"{where}.floor", f"expected a percentage from 0 to 100, got {raw['floor']!r}")
    if "encoder" in raw and raw["encoder"] not in ENCODERS:
        problems.add(f"{where}.encoder", f"unknown encoder {raw['encoder']!r}; expected one of {', '.join(ENCODERS)}")
    against = _names(raw.get("against")) if "against" in raw else ()
    if against is None:
        problems.add(f"{where}.against", "expected a metric name or a list of them")
    for name in against or ():
        if name not in RANKED and not (name.startswith(FAMILY_METRIC) and name[len(FAMILY_METRIC):] in FAMILIES):
            problems.add(f"{where}.against", f"{name!r} is not a ranked metric; expected one of {', '.join(RANKED)} "
                                             f"or {FAMILY_METRIC}<family>")
    if len(problems.lines) > before or a is None or b is None or tasks is None or against is None:
        return None
    assert isinstance(claim_id, str) and isinstance(relation, str) and isinstance(metric, str)
    # What each relation needs, once the fields themselves are well-formed.
    if relation in ("greater", "at_least", "not_greater"):
        if bool(b) == (value is not None):
            problems.add(f"{where}.b", f"relation {relation} compares a with exactly one of b (methods) or value")
        if relation == "at_least" and value is None:
            problems.add(f"{where}.value", "relation at_least needs value: the number a must reach")
    if relation in ("best", "wins") and (len(a) != 1 or not b):
        problems.add(f"{where}.a", f"relation {relation} needs one method in a and the others in b")
    if relation == "wins" and raw.get("k") is None:
        problems.add(f"{where}.k", "relation wins needs k: how many families (or targets) a must win")
    if relation == "wins" and metric not in ("strict", "selector_regret"):
        problems.add(f"{where}.metric", "relation wins counts families (metric strict) or selector targets "
                                        "(metric selector_regret)")
    if metric == "strict" and relation != "wins":
        problems.add(f"{where}.relation", "metric strict is read by relation wins")
    if relation == "same_top" and len(budgets) != 2:
        problems.add(f"{where}.budgets", "relation same_top needs two budgets, e.g. [131072, 262144]")
    if relation == "all_zero" and metric != "stable":
        problems.add(f"{where}.metric", "relation all_zero reads the stable-final-state evaluator: metric stable")
    if metric == "stable" and relation != "all_zero":
        problems.add(f"{where}.relation", "metric stable is only read by relation all_zero")
    if metric == "audit_auc" and (relation not in ("greater", "at_least") or b):
        problems.add(f"{where}.relation", "metric audit_auc compares an encoder's AUC with a value: relation "
                                          "greater or at_least, with value")
    if metric == "selector_regret" and relation != "wins":
        problems.add(f"{where}.relation", "metric selector_regret is read by relation wins (a's regret below b's)")
    if relation in ("rank_agreement", "oracle_pick"):
        if len(a) < 3 or b:
            problems.add(f"{where}.a", f"relation {relation} ranks the methods of a (at least three), with no b")
        if not against:
            problems.add(f"{where}.against", f"relation {relation} needs against: the metric(s) a's ranking by "
                                             "`metric` is compared with")
        if metric not in RANKED and not metric.startswith(FAMILY_METRIC):
            problems.add(f"{where}.metric", f"relation {relation} ranks by one of {', '.join(RANKED)} or "
                                            f"{FAMILY_METRIC}<family>")
    elif against:
        problems.add(f"{where}.against", "only relations rank_agreement and oracle_pick read against")
    if relation == "rank_agreement" and (value is None or not -1 <= value <= 1):
        problems.add(f"{where}.value", "relation rank_agreement needs value: the least rank correlation, -1 to 1")
    if relation == "rank_changes" and (len(a) < 2 or not b):
        problems.add(f"{where}.a", "relation rank_changes needs two or more variants in a and the methods they "
                                   "are ranked among in b")
    if len(problems.lines) > before:
        return None
    return Claim(id=claim_id, text=raw["text"].strip(), where=raw["where"].strip(), relation=relation,
                 metric=metric, tasks=tasks, a=a, b=b or (), value=None if value is None else float(value),
                 budget=raw.get("budget"), budgets=tuple(budgets), families=families or (), k=raw.get("k"),
                 success=raw.get("success", "success_once"), evidence=raw.get("evidence", "ci"),
                 paper=None if raw.get("paper") is None else str(raw["paper"]), needs=raw.get("needs"),
                 floor=float(raw.get("floor", floor)), encoder=raw.get("encoder"), against=against)


def _percent(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and 0 <= value <= 100


def parse_claims(data: Any, source: str) -> ClaimsFile:
    problems = _Problems(source)
    if not isinstance(data, dict) or not isinstance(data.get("claims"), list) or not data["claims"]:
        raise SpecError([f"{source}: claims: expected a mapping with a non-empty list `claims:`"])
    for key in data:
        if key not in ("claims", "floor"):
            problems.add(str(key), "unknown top-level field; a claims file has `claims:` and optionally `floor:`")
    floor = data.get("floor", DEFAULT_FLOOR)
    if not _percent(floor):
        problems.add("floor", f"expected a percentage from 0 to 100, got {floor!r}")
        floor = DEFAULT_FLOOR
    seen: set[str] = set()
    claims = [_claim(raw, index, seen, problems, float(floor)) for index, raw in enumerate(data["claims"])]
    if problems.lines:
        raise SpecError(problems.lines)
    return ClaimsFile(source, tuple(claim for claim in claims if claim is not None), float(floor))


def packaged_claims(name: str = "paper.yaml") -> Path:
    """A claims file shipped with pgsim (claims/): the seed paper's (`paper.yaml`) or the toy's (`toy.yaml`)."""
    from importlib import resources

    return Path(str(resources.files("pgsim.claims") / name))


def load_claims(path: str | Path) -> ClaimsFile:
    return parse_claims(yaml_document(read_source(path, "claims file"), str(path)), str(path))
