"""Named exceptions of the library.

Every failure a user can cause or meet has its own class here. The CLI maps them to exit codes
and the service maps them to HTTP status codes, each in exactly one place; the library itself
never knows about either.
"""

from __future__ import annotations

from dataclasses import dataclass


class CertifyError(Exception):
    """Base class of every error the library raises on purpose."""


@dataclass(frozen=True)
class FieldProblem:
    """One rejected field of a spec: where it is (dotted path) and what to do about it."""

    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message}"


class SpecError(CertifyError, ValueError):
    """The spec (or a file it names) is invalid. Raised before any computation starts."""

    def __init__(self, problems: list[FieldProblem] | FieldProblem | str, field: str = "spec"):
        if isinstance(problems, str):
            problems = [FieldProblem(field, problems)]
        elif isinstance(problems, FieldProblem):
            problems = [problems]
        self.problems: tuple[FieldProblem, ...] = tuple(problems)
        super().__init__("; ".join(str(p) for p in self.problems))


class ModelError(CertifyError, ArithmeticError):
    """The GP cannot be built reliably from this data (e.g. the kernel matrix is singular)."""


class InfeasibleError(CertifyError, ValueError):
    """The reach-avoid task admits no funnel controller with the given parameters."""


class CanceledError(CertifyError):
    """The computation was canceled between two batches."""


class SignatureError(CertifyError):
    """A certificate's envelope or signature is not valid."""


class KeyLoadError(CertifyError, ValueError):
    """A signing or verification key cannot be loaded."""
