"""Building blocks every spec model shares: the strict base model and the cross-field error."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field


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
