"""Named exceptions of the library.

Every failure a user can cause or meet has its own class here. The CLI maps them to exit codes
and the service maps them to HTTP status codes, each in exactly one place; the library itself
never knows about either.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ArgumentError",
    "CanceledError",
    "CertifyError",
    "ConvergenceWarning",
    "DuplicateKeyError",
    "ExportTooLargeError",
    "FieldProblem",
    "InfeasibleError",
    "InvalidStatementError",
    "JSONDepthError",
    "JSONInputError",
    "JSONSizeError",
    "KeyFileExistsError",
    "KeyLoadError",
    "MalformedEnvelopeError",
    "MalformedJSONError",
    "MalformedSignatureError",
    "MissingSignatureError",
    "ModelError",
    "PayloadTypeError",
    "RevokedKeyError",
    "SignatureError",
    "SignatureMismatchError",
    "SimulationError",
    "SpecError",
    "SpecMismatchError",
    "StageError",
    "TimedOutError",
    "UnsignableValueError",
    "UnsupportedKeyError",
]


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


class SpecMismatchError(SpecError):
    """A spec given to replay a certificate is not the one it was computed from: its digest
    (SHA-256 of its RFC 8785 JSON) differs from the certificate's ``spec_digest``."""


class ArgumentError(CertifyError, ValueError):
    """A library function was called with an invalid argument: a programming error of the
    caller, never a spec problem (it names no spec field; :class:`SpecError` does)."""


class SimulationError(CertifyError, RuntimeError):
    """The closed-loop integration failed (the ODE solver gave up); carries its message."""


class ConvergenceWarning(UserWarning):
    """An optimiser stopped without converging, or at the bound of its search range: the
    result is still usable, but may not be the optimum it stands for."""


class ModelError(CertifyError, ArithmeticError):
    """The GP cannot be built reliably from this data (e.g. the kernel matrix is singular)."""


class BoxBoundError(ModelError):
    """The Kac–Rice box lower end cannot be computed for this model (its normalized error has a
    degenerate gradient on a face of X); ``montecarlo.domain = "grid"`` still works."""


class BoxBoundUnresolvedError(BoxBoundError):
    """The box lower end would need a finer x-quadrature (or more precision) than the limits
    allow: the message names the narrowest feature, where it is, and the fixes. Refused rather
    than signed from a rule that cannot see it (docs/box_bound.md §5)."""


class StageError(CertifyError, RuntimeError):
    """A stage of :func:`certify.pipeline.certify` failed on a spec that passed validation.

    ``stage`` is one of ``pipeline.STAGES``; ``reason`` says why in words (the unexpected
    exception's class is kept as ``__cause__`` for the logs, never shown as the error itself).
    """

    def __init__(self, stage: str, reason: str) -> None:
        self.stage, self.reason = stage, reason
        super().__init__(f"stage '{stage}' failed: {reason}")


class InfeasibleError(CertifyError, ValueError):
    """The reach-avoid task admits no funnel controller with the given parameters."""


class ExportTooLargeError(CertifyError, ValueError):
    """A certificate's model is too large to embed in an exported controller (certify export)."""


class CanceledError(CertifyError):
    """The computation was canceled (asked to stop) at a checkpoint of ``stage`` (if known)."""

    stage: str | None = None

    def __init__(self, message: str = "canceled", stage: str | None = None) -> None:
        self.stage = stage
        super().__init__(message)

    def __reduce__(self) -> tuple[type, tuple[str, str | None]]:  # pickled by joblib, Dask
        return type(self), (str(self), self.stage)


class TimedOutError(CertifyError, TimeoutError):
    """The computation ran past its wall-clock limit of ``limit_s`` seconds in ``stage``."""

    def __init__(self, stage: str, limit_s: float | None) -> None:
        self.stage, self.limit_s = stage, limit_s
        limit = "its time limit" if limit_s is None else f"its time limit of {limit_s:g} s"
        super().__init__(
            f"timed out in stage {stage}: the computation ran past {limit}; raise the limit "
            "(CERTIFY_JOB_TIMEOUT, or `certify run --timeout`) or make the spec smaller "
            "(fewer data points, realizations or grid points)"
        )

    def __reduce__(self) -> tuple[type, tuple[str, float | None]]:
        return type(self), (self.stage, self.limit_s)


class SignatureError(CertifyError):
    """A certificate's envelope or signature is not valid."""


class KeyLoadError(CertifyError, ValueError):
    """A signing or verification key cannot be loaded."""


# --- Certificate (DSSE envelope) errors: each rejection of `certify.statement.attest` has its own
# class. ---


class MalformedEnvelopeError(SignatureError, ValueError):
    """The envelope is not a DSSE envelope: not JSON, a field missing, or a field of wrong type."""


class PayloadTypeError(SignatureError):
    """The envelope's `payloadType` is not the in-toto JSON type this project signs."""


class InvalidStatementError(SignatureError, ValueError):
    """The payload is not an in-toto Statement v1 of the funnel-certify reachability predicate."""


class MissingSignatureError(SignatureError):
    """The envelope carries no signature at all."""


class MalformedSignatureError(SignatureError):
    """A signature is not base64 or not a DER-encoded ECDSA signature."""


class SignatureMismatchError(SignatureError):
    """No signature of the envelope verifies with any of the given public keys."""


class RevokedKeyError(SignatureError):
    """The only signature that verifies is by a revoked key: the certificate is not trusted."""


class UnsignableValueError(SignatureError, ValueError):
    """A value cannot be put in canonical JSON (RFC 8785), so it cannot be signed (e.g. NaN)."""


# --- Strict JSON/YAML input (certify.base.jsonio): every reader of JSON text raises these. ---


class JSONInputError(CertifyError, ValueError):
    """Text is not acceptable JSON (or YAML): the base of the strict parser's rejections."""


class MalformedJSONError(JSONInputError):
    """Not JSON at all, not UTF-8, a NaN/Infinity literal, or a number float64 cannot hold."""


class JSONDepthError(JSONInputError):
    """Arrays/objects nested deeper than the parser's ``max_depth``."""

    def __init__(self, depth: int, limit: int) -> None:
        self.depth, self.limit = depth, limit
        super().__init__(f"nested {depth} levels deep; at most {limit} are accepted")


class JSONSizeError(JSONInputError):
    """The text is longer than the parser's ``max_bytes`` (or, for YAML, expands to more
    nodes than ``max_nodes``)."""

    def __init__(self, size: int, limit: int, unit: str = "bytes") -> None:
        self.size, self.limit = size, limit
        super().__init__(f"{size} {unit} exceed the limit of {limit} {unit}")


class DuplicateKeyError(JSONInputError):
    """An object has the same key twice. ``path`` is the key's JSON path (``a.b[0].key``);
    ``problems`` names it like a spec field, so every shell reports it the same way."""

    def __init__(self, path: str, line: int | None = None) -> None:
        self.path = path
        where = f" (line {line})" if line is not None else ""
        message = f"duplicate key{where}: give each key once (a repeated key is never merged)"
        self.problems: tuple[FieldProblem, ...] = (FieldProblem(path, message),)
        super().__init__(f"{path}: {message}")


# --- Key errors. ---


class UnsupportedKeyError(KeyLoadError):
    """The key is readable but is not an ECDSA P-256 key."""


class KeyUseError(KeyLoadError):
    """A JWK is not a signature-verification key: its ``use`` is not ``sig`` or its ``key_ops``
    lack ``verify`` (e.g. an encryption key), so it never verifies a certificate."""


class KeyFileExistsError(KeyLoadError, FileExistsError):
    """A key file would be overwritten; refusing unless asked to."""
