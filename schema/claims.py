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

from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, field_validator, model_validator

from pgsim.errors import SpecError
from pgsim.schema.base import FieldError, read_source, yaml_document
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
REQUIRED_TEXT = "required: a non-empty string"


class _FieldErrors(ValueError):
    """The cross-field problems of one claim, each against its field (one output line each)."""

    def __init__(self, errors: list[FieldError]):
        self.errors = errors
        super().__init__("; ".join(str(error) for error in errors))


def _names(value: Any) -> tuple[str, ...] | None:
    if isinstance(value, str):
        return (value,)
    if isinstance(value, list | tuple) and value and all(isinstance(item, str) for item in value):
        return tuple(value)
    return None


def _is_int(value: Any, least: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


class Claim(BaseModel):
    """One claim of a claims file (the module docstring shows every field). Fields are checked one by one; what
    each relation needs of the others is checked once they are well-formed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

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

    @field_validator("id", mode="before")
    @classmethod
    def _id(cls, value: Any) -> str:
        if not isinstance(value, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*", value):
            raise ValueError("expected a name of lower-case letters, digits and '-'")
        return value

    @field_validator("text", "where", mode="before")
    @classmethod
    def _prose(cls, value: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            raise ValueError(REQUIRED_TEXT)
        return value.strip()

    @field_validator("relation", mode="before")
    @classmethod
    def _relation(cls, value: Any) -> str:
        if value not in RELATIONS:
            raise ValueError(f"{value!r} is not a relation; expected one of {', '.join(RELATIONS)}")
        return str(value)

    @field_validator("metric", mode="before")
    @classmethod
    def _metric(cls, value: Any) -> str:
        if not isinstance(value, str) or not (value in METRICS or value.startswith(FAMILY_METRIC)):
            raise ValueError(f"{value!r} is not a metric; expected one of {', '.join(METRICS)} or "
                             f"{FAMILY_METRIC}<family> ({', '.join(FAMILIES)})")
        if value.startswith(FAMILY_METRIC) and value[len(FAMILY_METRIC):] not in FAMILIES:
            raise ValueError(f"unknown replay family {value[len(FAMILY_METRIC):]!r}; expected one of "
                             f"{', '.join(FAMILIES)}")
        return value

    @field_validator("tasks", mode="before")
    @classmethod
    def _tasks(cls, value: Any) -> tuple[str, ...]:
        tasks = _names(value)
        if tasks is None:
            raise ValueError("required: a task name or a list of them")
        for task in tasks:
            if task != "pooled" and task_info(task) is None:
                raise ValueError(f"unknown task {task!r} (the registry's tasks, gym:ID or maniskill:ID; `pooled` "
                                 "for an audit over every task)")
        return tasks

    @field_validator("a", mode="before")
    @classmethod
    def _subject(cls, value: Any) -> tuple[str, ...]:
        names = _names(value)
        if names is None:
            raise ValueError("required: a method (or encoder, or selector) name or a list of them")
        return names

    @field_validator("b", mode="before")
    @classmethod
    def _others(cls, value: Any) -> tuple[str, ...]:
        names = () if value in (None, []) else _names(value)
        if names is None:
            raise ValueError("expected a name or a list of them")
        return names

    @field_validator("value", mode="before")
    @classmethod
    def _value(cls, value: Any) -> float | None:
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise ValueError(f"expected a number, got {value!r}")
        return None if value is None else float(value)

    @field_validator("budget", "k", mode="before")
    @classmethod
    def _count(cls, value: Any, info: ValidationInfo) -> int | None:
        """budget: a positive integer; k: a non-negative one."""
        least, what = (1, "positive") if info.field_name == "budget" else (0, "non-negative")
        if value is not None and not _is_int(value, least):
            raise ValueError(f"expected a {what} integer, got {value!r}")
        return None if value is None else int(value)

    @field_validator("budgets", mode="before")
    @classmethod
    def _budgets(cls, value: Any) -> tuple[int, ...]:
        if not isinstance(value, list | tuple) or not all(_is_int(x, 1) for x in value):
            raise ValueError("expected a list of positive integers")
        return tuple(value)

    @field_validator("families", mode="before")
    @classmethod
    def _families(cls, value: Any) -> tuple[str, ...]:
        families = _names(value)
        if families is None:
            raise ValueError("expected a family name or a list of them")
        for family in families:
            if family not in FAMILIES and family != "stable":
                raise ValueError(f"unknown replay family {family!r}; expected one of {', '.join(FAMILIES)}")
        return families

    @field_validator("success", "evidence", mode="before")
    @classmethod
    def _choice(cls, value: Any, info: ValidationInfo) -> str:
        allowed = SUCCESS if info.field_name == "success" else EVIDENCE
        if value not in allowed:
            raise ValueError(f"{value!r}: expected {' or '.join(allowed)}")
        return str(value)

    @field_validator("paper", "needs", mode="before")
    @classmethod
    def _note(cls, value: Any) -> str | None:
        if value is not None and (isinstance(value, bool) or not isinstance(value, str | int | float)):
            raise ValueError("expected a string")
        return None if value is None else str(value)

    @field_validator("floor", mode="before")
    @classmethod
    def _floor(cls, value: Any) -> float:
        if not _percent(value):
            raise ValueError(f"expected a percentage from 0 to 100, got {value!r}")
        return float(value)

    @field_validator("encoder", mode="before")
    @classmethod
    def _encoder(cls, value: Any) -> str | None:
        if value is not None and value not in ENCODERS:
            raise ValueError(f"unknown encoder {value!r}; expected one of {', '.join(ENCODERS)}")
        return None if value is None else str(value)

    @field_validator("against", mode="before")
    @classmethod
    def _against(cls, value: Any) -> tuple[str, ...]:
        names = _names(value)
        if names is None:
            raise ValueError("expected a metric name or a list of them")
        for name in names:
            if name not in RANKED and not (name.startswith(FAMILY_METRIC) and name[len(FAMILY_METRIC):] in FAMILIES):
                raise ValueError(f"{name!r} is not a ranked metric; expected one of {', '.join(RANKED)} or "
                                 f"{FAMILY_METRIC}<family>")
        return names

    @model_validator(mode="after")
    def _names_known(self) -> Claim:
        """a and b name encoders, selectors or methods, as the metric reads them."""
        kind = {"audit_auc": "encoder", "selector_regret": "selector"}.get(self.metric, "method")
        problems: list[FieldError] = []
        for field, names in (("a", self.a), ("b", self.b)):
            for name in names:
                if kind == "encoder" and name not in ENCODERS:
                    problems.append(FieldError(field, f"unknown encoder {name!r}; expected one of "
                                                      f"{', '.join(ENCODERS)}"))
                elif kind == "selector" and name not in SELECTORS:
                    problems.append(FieldError(field, f"unknown selector {name!r}; expected one of "
                                                      f"{', '.join(SELECTORS)}"))
                elif kind == "method" and not known_method(name):
                    problems.append(FieldError(field, f"unknown method {name!r}; the registry's methods are "
                                                      f"{', '.join([*METHODS, *VISUAL_METHODS, *CUSTOM_METHODS])}"))
        if problems:
            raise _FieldErrors(problems)
        needs = self._relation_problems()
        if needs:
            raise _FieldErrors([FieldError(field, message) for field, message in needs])
        return self

    def _relation_problems(self) -> list[tuple[str, str]]:
        """What each relation needs of the other fields, once those are well-formed: (field, message)."""
        a, b, relation, metric, value = self.a, self.b, self.relation, self.metric, self.value
        problems = []
        if relation in ("greater", "at_least", "not_greater"):
            if bool(b) == (value is not None):
                problems.append(("b", f"relation {relation} compares a with exactly one of b (methods) or value"))
            if relation == "at_least" and value is None:
                problems.append(("value", "relation at_least needs value: the number a must reach"))
        if relation in ("best", "wins") and (len(a) != 1 or not b):
            problems.append(("a", f"relation {relation} needs one method in a and the others in b"))
        if relation == "wins" and self.k is None:
            problems.append(("k", "relation wins needs k: how many families (or targets) a must win"))
        if relation == "wins" and metric not in ("strict", "selector_regret"):
            problems.append(("metric", "relation wins counts families (metric strict) or selector targets "
                                       "(metric selector_regret)"))
        if metric == "strict" and relation != "wins":
            problems.append(("relation", "metric strict is read by relation wins"))
        if relation == "same_top" and len(self.budgets) != 2:
            problems.append(("budgets", "relation same_top needs two budgets, e.g. [131072, 262144]"))
        if relation == "all_zero" and metric != "stable":
            problems.append(("metric", "relation all_zero reads the stable-final-state evaluator: metric stable"))
        if metric == "stable" and relation != "all_zero":
            problems.append(("relation", "metric stable is only read by relation all_zero"))
        if metric == "audit_auc" and (relation not in ("greater", "at_least") or b):
            problems.append(("relation", "metric audit_auc compares an encoder's AUC with a value: relation "
                                         "greater or at_least, with value"))
        if metric == "selector_regret" and relation != "wins":
            problems.append(("relation", "metric selector_regret is read by relation wins (a's regret below b's)"))
        if relation in ("rank_agreement", "oracle_pick"):
            if len(a) < 3 or b:
                problems.append(("a", f"relation {relation} ranks the methods of a (at least three), with no b"))
            if not self.against:
                problems.append(("against", f"relation {relation} needs against: the metric(s) a's ranking by "
                                            "`metric` is compared with"))
            if metric not in RANKED and not metric.startswith(FAMILY_METRIC):
                problems.append(("metric", f"relation {relation} ranks by one of {', '.join(RANKED)} or "
                                           f"{FAMILY_METRIC}<family>"))
        elif self.against:
            problems.append(("against", "only relations rank_agreement and oracle_pick read against"))
        if relation == "rank_agreement" and (value is None or not -1 <= value <= 1):
            problems.append(("value", "relation rank_agreement needs value: the least rank correlation, -1 to 1"))
        if relation == "rank_changes" and (len(a) < 2 or not b):
            problems.append(("a", "relation rank_changes needs two or more variants in a and the methods they are "
                                  "ranked among in b"))
        return problems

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


def _percent(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float) and 0 <= value <= 100


def _missing(field: str) -> str:
    """The message a required field's own before-validator gives when the field is absent (pydantic runs no
    validator on a missing field)."""
    check = {"id": Claim._id, "text": Claim._prose, "where": Claim._prose, "relation": Claim._relation,
             "metric": Claim._metric, "tasks": Claim._tasks, "a": Claim._subject}.get(field)
    try:
        if check is not None:
            check(None)
    except ValueError as exc:
        return str(exc)
    return "required field is missing"


def _claim_lines(where: str, exc: ValidationError) -> list[str]:
    """One `where.field: message` line per problem of one claim."""
    lines: list[str] = []
    for error in exc.errors():
        found = (error.get("ctx") or {}).get("error")
        if isinstance(found, _FieldErrors):
            lines.extend(f"{where}.{problem.field}: {problem}" for problem in found.errors)
            continue
        field = ".".join(str(part) for part in error["loc"][:1]) or "(claim)"
        if error["type"] == "extra_forbidden":
            message = f"unknown field; expected one of {', '.join(FIELDS)}"
        elif error["type"] == "missing":  # what the field's own check says of nothing
            message = _missing(field)
        else:
            message = str(error["msg"]).removeprefix("Value error, ")
        lines.append(f"{where}.{field}: {message}")
    return lines


def parse_claims(data: Any, source: str) -> ClaimsFile:
    if not isinstance(data, dict) or not isinstance(data.get("claims"), list) or not data["claims"]:
        raise SpecError([f"{source}: claims: expected a mapping with a non-empty list `claims:`"])
    lines = [f"{source}: {key}: unknown top-level field; a claims file has `claims:` and optionally `floor:`"
             for key in data if key not in ("claims", "floor")]
    floor = data.get("floor", DEFAULT_FLOOR)
    if not _percent(floor):
        lines.append(f"{source}: floor: expected a percentage from 0 to 100, got {floor!r}")
        floor = DEFAULT_FLOOR
    claims, seen = [], set()
    for index, raw in enumerate(data["claims"]):
        where = f"{source}: claims[{index}]"
        if not isinstance(raw, dict):
            lines.append(f"{where}: expected a mapping of claim fields, got {type(raw).__name__}")
            continue
        if isinstance(raw.get("id"), str):
            where = f"{where} ({raw['id']})"
        if raw.get("id") in seen:
            lines.append(f"{where}.id: used by an earlier claim; ids are unique")
        elif isinstance(raw.get("id"), str):
            seen.add(raw["id"])
        try:
            claims.append(Claim.model_validate({"floor": floor, **raw}))
        except ValidationError as exc:
            lines.extend(_claim_lines(where, exc))
    if lines:
        raise SpecError(lines)
    return ClaimsFile(source, tuple(claims), float(floor))


def packaged_claims(name: str = "paper.yaml") -> Path:
    """A claims file shipped with pgsim (claims/): the seed paper's (`paper.yaml`) or the toy's (`toy.yaml`)."""
    from importlib import resources

    return Path(str(resources.files("pgsim.claims") / name))


def load_claims(path: str | Path) -> ClaimsFile:
    return parse_claims(yaml_document(read_source(path, "claims file"), str(path)), str(path))
