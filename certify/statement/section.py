"""The base of every certificate section: a frozen pydantic model with no undeclared field.

Apart from :mod:`certify.statement.certificate` so a lower-bound member
(:mod:`certify.statement.lower`) can declare its own section without importing the builder.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["OMIT_IF_NONE", "Interval", "Matrix", "Section", "Vector", "absent_if_none"]

Vector = list[float]
Matrix = list[list[float]]
Interval = Annotated[list[float], Field(min_length=2, max_length=2)]


def absent_if_none(value: object) -> bool:
    return value is None


#: An optional field that is left out of the certificate (not written as null) when absent.
OMIT_IF_NONE: Any = Field(None, exclude_if=absent_if_none)


class Section(BaseModel):
    """A part of the certificate: frozen, and no field beyond those declared."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON values, absent optional fields left out."""
        return self.model_dump(mode="json", by_alias=True)
