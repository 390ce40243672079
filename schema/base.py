"""Building blocks every spec model shares: the strict base model and the cross-field error."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import BaseModel, ConfigDict, Field

from pgsim.errors import SpecError


class Strict(BaseModel):
    # strict: "3" is not an int and "0.05" not a float; ints are accepted where floats are expected.
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, populate_by_name=True)


PositiveInt = Annotated[int, Field(gt=0)]
NonNegativeInt = Annotated[int, Field(ge=0)]


class FieldError(ValueError):
    """A cross-field problem, reported against `field` rather than the whole spec."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(message)


def read_source(path: str | Path, what: str) -> str:
    """The text of a spec or claims file; SpecError `FILE: cannot read the WHAT (why)` when it cannot be read."""
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise SpecError([f"{path}: cannot read the {what} ({exc.strerror or exc})"]) from None


def yaml_document(text: str, source: str) -> Any:
    """One YAML document; SpecError `SOURCE: line L, column C: not valid YAML (problem)` when it is not one."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise SpecError([f"{source}: {where}not valid YAML ({problem})"]) from None
